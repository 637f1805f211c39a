"""``hil replay --check``: re-drive this build's firmware with a recording and compare."""

from __future__ import annotations

import math
import time

import numpy as np

import hil_recording as REC
from hil_recording.reader import SessionRecording

from hil.errors import UserError
from hil.replay.common import need_controller
from hil.replay.recorded_link import RecordedLockstepLink


def check(rec: SessionRecording, *, overrides: dict | None = None,
          inject: list[tuple[int, dict]] | None = None) -> dict:
    """Re-drive this build's firmware with the recording; ``ok`` if it commands the same.

    Lockstep: the controller's own loop body (``Executive.run_lockstep``: the lockstep
    driver's delay lines, the reconnect path) over :class:`RecordedLockstepLink`, whose
    plant is the recording: the received state frames decoded from their recorded bytes,
    the recorded admin requests and link events replayed before their tick row; the
    command frames the loop sends, encoded, must equal the recorded ones byte for byte.
    Realtime: not a loop but a check of the firmware's output: the firmware is given
    exactly what it was given (k, t_s, the frame after the delay lines) and its duty and
    enable must equal the recorded ones bit for bit (a realtime loop's releases, overruns
    and delays on the wall clock are not reproducible).
    """
    from controller_target.firmware import Firmware
    from controller_target.program import nominal_model
    from protocol import Decoder, FrameKind
    from hil_config.schema import ConfigError

    need_controller(rec, "--check")
    cfg = rec.config
    if overrides:
        from hil.scenarios.assemble import robot_joint_defaults
        from hil_config.schema import with_overrides

        defaults = robot_joint_defaults(cfg)
        try:
            cfg = with_overrides(cfg, overrides, len(defaults["controller.kp"]), defaults)
        except ConfigError as exc:
            raise UserError(f"--set: {exc}") from None
    wire, mode = cfg.link.wire, cfg.link.mode
    fw = Firmware(cfg, nominal_model(cfg))
    n = fw.n
    ticks = rec.ticks
    N = len(ticks)
    rx = rec.wire.get(REC.WIRE_STATE_RECEIVED)
    tx = rec.wire.get(REC.WIRE_COMMAND_SENT)
    if rx is None or tx is None:
        raise UserError(f"{rec.paths[0]}: the controller's wire frames are missing; cannot check")
    k_all = ticks.tick
    ordinal = {int(k): i for i, k in enumerate(k_all)}
    pending = _replayed_events(rec, inject, ordinal, N)
    state_dec = Decoder(FrameKind.STATE, n, wire)
    cmd_dec = Decoder(FrameKind.COMMAND, n, wire)

    def decode(dec, data: bytes):
        dec.feed(data)
        return dec.next_frame()

    t0 = time.perf_counter()
    if mode == "lockstep":
        N, divergence = _check_lockstep(rec, cfg, fw, ordinal, pending, rx, tx, decode, cmd_dec)
    else:
        N, divergence = _check_realtime(rec, fw, pending, rx, decode, state_dec)
    elapsed = time.perf_counter() - t0
    done = divergence["index"] if divergence else N
    result = {"ok": divergence is None, "ticks": N, "ticks_checked": done, "mode": mode,
              "wire": wire, "elapsed_s": round(elapsed, 3),
              "ticks_per_s": round(done / elapsed, 1) if elapsed > 0 else None,
              "divergence": divergence}
    what = ("command frames identical byte for byte" if mode == "lockstep" else
            "firmware duties and enables identical bit for bit (realtime recording: checked "
            "at the firmware's output)")
    if divergence is None:
        short = (f" (the recording is cut short: checked up to where it ends, tick "
                 f"{int(k_all[N - 1])})" if rec.cut_short and N else "")
        result["message"] = (f"check passed: {N} ticks, {what}{short} ({elapsed:.2f} s, "
                             f"{result['ticks_per_s']:g} ticks/s)")
    else:
        d = divergence
        if d["joint"] is not None:
            result["message"] = (f"first divergence at tick {d['tick']} (t = {d['t_s']:.3f} s), "
                                 f"joint {d['joint']}: recorded duty {d['recorded']:+.9g}, "
                                 f"replayed duty {d['replayed']:+.9g}")
        else:
            result["message"] = (f"first divergence at tick {d['tick']} (t = {d['t_s']:.3f} s): "
                                 f"the duties agree but the frames differ ({d['detail']})")
    return result


def _check_lockstep(rec: SessionRecording, cfg, fw, ordinal: dict, pending: dict, rx, tx,
                    decode, cmd_dec) -> tuple[int, dict | None]:
    """The loop over the recording (:func:`check`): (rows checked or to check, divergence)."""
    from controller_target.executive import Executive

    ticks = rec.ticks
    k_all = ticks.tick
    rx_at, tx_at = _by_ordinal(rx, ordinal), _by_ordinal(tx, ordinal)
    N = len(k_all)
    for i in range(N):
        if i not in rx_at or i not in tx_at:
            if rec.cut_short:   # a killed writer's last batch may be half written
                N = i
                break
            raise UserError(f"{rec.paths[0]}: lockstep tick {int(k_all[i])} has no received state "
                            "frame or no sent command in the recording; cannot check it")
    if not np.array_equal(k_all[:N], np.arange(N)):   # the loop counts its ticks from 0
        raise UserError(f"{rec.paths[0]}: the lockstep ticks are not 0, 1, 2, ... in the "
                        "recording; cannot check it")
    if N == 0:
        return 0, None

    def diverged(i: int, want: bytes, got: bytes) -> dict:
        return _divergence(i, int(k_all[i]), float(ticks["t_s"][i]), decode(cmd_dec, want).duty,
                           decode(cmd_dec, got).duty, want, got)

    link = RecordedLockstepLink(fw, fw.n, cfg.link.wire, N, rx_at, tx_at, pending,
                                source=str(rec.paths[0]), on_divergence=diverged,
                                stop=lambda: loop.request_stop("divergence"))
    loop = Executive(cfg, fw, link, timing=False, max_ticks=N, quiet=True)
    why = loop.run_lockstep(math.inf)   # no duration: the recording's rows end it
    if link.divergence is None and link.row < N:
        raise UserError(f"{rec.paths[0]}: the controller loop stopped at tick {link.row} "
                        f"({why}), before the recording ends; cannot check the rest")
    if link.divergence is not None:
        return len(k_all), link.divergence   # (as it was: all the rows, cut short or not)
    return N, None


def _check_realtime(rec: SessionRecording, fw, pending: dict, rx, decode,
                    state_dec) -> tuple[int, dict | None]:
    """The firmware given its recorded inputs (:func:`check`): (rows checked, divergence)."""
    ticks = rec.ticks
    k_all = ticks.tick
    duty_rec = ticks["duty"]
    N = len(k_all)
    for i in range(N):
        for req in pending.get(i, ()):
            _apply(fw, req)
        k = int(k_all[i])
        row = int(ticks["frame_row"][i])
        if row >= len(rx.frames) and rec.cut_short:
            return i, None
        frame = decode(state_dec, rx.frames[row]) if row >= 0 else None
        duty, enable = fw.tick(k, float(ticks["t_s"][i]), frame)
        if not np.array_equal(duty, duty_rec[i]) or bool(enable) != bool(ticks["enable"][i]):
            return N, _divergence(i, k, float(ticks["t_s"][i]), duty_rec[i], duty,
                                  bool(ticks["enable"][i]), bool(enable))
    return N, None


def _by_ordinal(cols, ordinal: dict) -> dict:
    out: dict[int, list] = {}
    for k, data in zip(cols.tick, cols.frames):
        i = ordinal.get(int(k))
        if i is not None:
            out.setdefault(i, []).append(data)
    return out


def _replayed_events(rec: SessionRecording, inject, ordinal: dict, N: int) -> dict:
    """tick row -> admin requests / link events to apply before it, in recorded order."""
    out: dict[int, list] = {}
    for e in rec.role_events(REC.CONTROLLER):
        if e.kind in REC.REPLAYED_EVENTS and e.data is not None and 0 <= e.at < N:
            out.setdefault(e.at, []).append((e.kind, e.data))
    for k, req in inject or ():
        i = ordinal.get(k)
        if i is None:
            raise UserError(f"--inject at tick {k}: the recording has ticks "
                            f"{min(ordinal)}..{max(ordinal)}")
        out.setdefault(i, []).append(("admin", {"request": req}))
    return out


def _apply(fw, event: tuple) -> None:
    """Realtime: a recorded admin request or link event, to the firmware."""
    kind, data = event
    if kind == "admin":
        fw.apply_admin(data["request"])
    else:
        fw.link_event(data["code"], data["cause"])


def _divergence(i: int, k: int, t_s: float, recorded, replayed, want, got) -> dict:
    recorded = np.asarray(recorded, dtype=np.float64)
    replayed = np.asarray(replayed, dtype=np.float64)
    diff = np.flatnonzero(recorded != replayed)
    d = {"tick": k, "t_s": t_s, "index": i, "joint": None, "recorded": None, "replayed": None,
         "detail": ""}
    if diff.size:
        j = int(diff[0])
        d.update(joint=j + 1, recorded=float(recorded[j]), replayed=float(replayed[j]))
    elif isinstance(want, bytes):
        d["detail"] = f"recorded {want.hex()}, replayed {got.hex()}"
    else:
        d["detail"] = f"drives enable recorded {want}, replayed {got}"
    return d
