"""Merging a session's part files into one ``.rrd`` (``hil up`` does it at the end)."""

from __future__ import annotations

import json
import os
import shutil
import warnings
from pathlib import Path

from hil_recording.layout import APP_ID, HIL, ROLES, blueprint, existing_parts, part_path, session_entity
from hil_recording.writer import (FLUSH_TIMEOUT_S, MERGE_SPARE_BYTES, WRITE_ERRORS, RecordError,
                                  _json_default, describe_write_error)


def merge_parts(session_path: str | Path, *, n: int, recording_id: str,
                extra: dict | None = None, delete_parts: bool = True) -> Path:
    """Merge the session's part files into ``session_path`` (with the blueprint); delete
    the parts once the merged file is written (``delete_parts``). ``extra``: a static
    ``session/hil/end`` entry (what ``hil up`` knows: scenario label, exit reason).

    Raises :class:`RecordError` when there is no part to merge, or when writing the merged
    file fails (the message names the cause and the parts, which are kept; no
    ``.merging`` file is left behind).
    """
    import rerun as rr
    from rerun.chunk import LazyChunkStream, RrdReader

    session_path = Path(session_path)
    parts = existing_parts(session_path)
    if not parts:
        raise RecordError(f"no recording parts for {session_path} (expected "
                          f"{', '.join(str(part_path(session_path, r)) for r in ROLES[:2])})")
    tmp = session_path.with_name(session_path.name + ".merging")
    # the merged file is about the parts' size: on a disk without that much room rerun's
    # file writer dies mid-merge (and can block), so refuse up front and keep the parts
    need = sum(p.stat().st_size for p in parts)
    free = shutil.disk_usage(session_path.parent).free
    if free < need + MERGE_SPARE_BYTES:
        raise RecordError(f"merging the parts into {session_path} needs about "
                          f"{need / 1e6:.1f} MB, {free / 1e6:.1f} MB free on that disk; the parts "
                          f"are kept: {', '.join(map(str, parts))} (hil replay {session_path} reads "
                          "them); free space and merge later, or record to another disk")


    try:
        rec = rr.RecordingStream(APP_ID, recording_id=recording_id, send_properties=False)
        rec.save(str(tmp))
        rec.send_blueprint(blueprint(n), make_active=False, make_default=True)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")   # a killed part has no footer: it still streams
            rec.send_chunks(LazyChunkStream.merge(*(RrdReader(p).stream() for p in parts)))
        if extra is not None:
            rec.log(session_entity(HIL, "end"),
                    rr.AnyValues(json=json.dumps(extra, default=_json_default)), static=True)
        rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        rec.disconnect()
        os.replace(tmp, session_path)
    except WRITE_ERRORS as exc:
        tmp.unlink(missing_ok=True)   # no half-written (or 0-byte) merged file is left behind
        cause, todo = describe_write_error(exc, tmp)
        raise RecordError(f"merging the parts into {session_path} failed: {cause}; the parts are "
                          f"kept: "
                          f"{', '.join(map(str, parts))} (hil replay {session_path} reads them); "
                          f"{todo}") from None
    if delete_parts:
        for p in parts:
            p.unlink(missing_ok=True)
    return session_path
