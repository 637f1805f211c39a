"""Merging a session's parts into one ``.rrd`` (``hil up`` does it at the end): the raw
logs are converted to rerun on the way (:mod:`hil_recording.convert`), rerun parts (of an
older build) are copied chunk by chunk."""

from __future__ import annotations

import json
import os
import shutil
import warnings
from pathlib import Path
from typing import Callable

from hil_recording import rawlog as RAW
from hil_recording.layout import (APP_ID, HIL, ROLES, blueprint, existing_parts, part_path,
                                   session_entity)
from hil_recording.writer import (FLUSH_TIMEOUT_S, MERGE_SPARE_BYTES, WRITE_ERRORS, RecordError,
                                  describe_write_error)


def merge_parts(session_path: str | Path, *, n: int, recording_id: str,
                extra: dict | None = None, delete_parts: bool = True,
                on_note: Callable[[str], None] | None = None) -> Path:
    """Merge the session's part files into ``session_path`` (with the blueprint); delete
    the parts once the merged file is written (``delete_parts``). ``extra``: a static
    ``session/hil/end`` entry (what ``hil up`` knows: scenario label, exit reason).
    ``on_note(line)`` hears one line per raw part that was cut short (killed).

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
    # the merged file is at most about the parts' size: on a disk without that much room
    # rerun's file writer dies mid-merge (and can block), so refuse up front, keep the parts
    need = sum(p.stat().st_size for p in parts)
    free = shutil.disk_usage(session_path.parent).free
    if free < need + MERGE_SPARE_BYTES:
        raise RecordError(f"merging the parts into {session_path} needs about "
                          f"{need / 1e6:.1f} MB, {free / 1e6:.1f} MB free on that disk; the parts "
                          f"are kept: {', '.join(map(str, parts))} (hil replay {session_path} reads "
                          "them); free space and merge later, or record to another disk")
    raws, rrds = [], []
    for p in parts:
        if not RAW.is_raw_log(p):
            rrds.append(p)
            continue
        try:
            raws.append((p, RAW.open_raw(p)))
        except RAW.RawLogError as exc:   # killed before its header was written: nothing in it
            if on_note is not None:
                on_note(f"{exc}; skipped")
    if not raws and not rrds:
        raise RecordError(f"no readable recording parts for {session_path}: "
                          f"{', '.join(map(str, parts))}")
    try:
        rec = rr.RecordingStream(APP_ID, recording_id=recording_id, send_properties=False)
        rec.save(str(tmp))
        rec.send_blueprint(blueprint(n), make_active=False, make_default=True)
        from hil_recording.convert import convert_raw

        for p, log in raws:
            info = convert_raw(log, rec)
            if on_note is not None and (info["end"] is None or info["truncated_records"]):
                on_note(cut_short_note(p, info))
        if rrds:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")   # a killed part has no footer: it still streams
                rec.send_chunks(LazyChunkStream.merge(*(RrdReader(p).stream() for p in rrds)))
        if extra is not None:
            rec.log(session_entity(HIL, "end"),
                    rr.AnyValues(json=json.dumps(extra, default=RAW.json_default)), static=True)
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


def cut_short_note(path: Path, info: dict) -> str:
    """One line about a raw part without its end record (its program was killed)."""
    t = info["last_t_s"]
    where = f"t = {t:.3f} s simulated" if t is not None else "its start"
    cut = (f"; {info['truncated_records']} record cut off at the end ignored"
           if info["truncated_records"] else "")
    what = ("has no end record (the program was killed?)" if info["end"] is None
            else "was cut off at its end")
    return f"the {info['role']}'s raw log {path} {what}: converted up to {where}{cut}"


def convert_session(session_path: str | Path, on_note: Callable[[str], None] | None = None) -> Path:
    """A session whose raw parts were never merged (its ``hil up`` was killed, or the
    programs were started by hand): merge them into ``session_path``, keeping the raw
    parts (n and the recording id from their headers)."""
    session_path = Path(session_path)
    raws = [p for p in existing_parts(session_path) if RAW.is_raw_log(p)]
    if not raws:
        raise RecordError(f"{session_path}: no raw parts to convert")
    try:
        head = RAW.open_raw(raws[0]).header
    except RAW.RawLogError as exc:
        raise RecordError(str(exc)) from None
    return merge_parts(session_path, n=int(head["n"]), recording_id=head["recording_id"],
                       delete_parts=False, on_note=on_note)
