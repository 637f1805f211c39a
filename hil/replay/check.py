"""``hil replay --check``: re-drive this build's firmware with a recording and compare."""

from __future__ import annotations

import time

import numpy as np

import hil_recording as REC
from hil_recording.reader import SessionRecording

from hil.errors import UserError
from hil.replay.common import need_controller


def check(rec: SessionRecording, *, overrides: dict | None = None,
          inject: list[tuple[int, dict]] | None = None) -> dict:
    """Re-drive this build's firmware with the recording; ``ok`` if it commands the same.

    Lockstep: through a fresh :class:`LockstepController` (the transport delay lines too),
    fed the received state frames decoded from their recorded bytes; the command frames
    it returns, encoded, must equal the recorded ones byte for byte. Realtime: the firmware
    is given exactly what it was given (k, t_s, the frame after the delay lines) and its
    duty and enable must equal the recorded ones bit for bit.
    """
    from controller_target.firmware import Firmware
    from controller_target.lockstep import LockstepController
    from controller_target.program import nominal_model
    from protocol import Decoder, FrameKind, encode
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
    core = LockstepController(cfg, fw) if mode == "lockstep" else None
    if core is not None:
        rx_at, tx_at = _by_ordinal(rx, ordinal), _by_ordinal(tx, ordinal)
    duty_rec = ticks["duty"]
    divergence = None
    for i in range(N):
        for req in pending.get(i, ()):
            _apply(fw, core, req)
        k = int(k_all[i])
        if core is not None:
            frames = rx_at.get(i)
            sent = tx_at.get(i)
            if not frames or not sent:
                if rec.cut_short:   # a killed writer's last batch may be half written
                    N = i
                    break
                raise UserError(f"{rec.paths[0]}: lockstep tick {k} has no received state frame or "
                                "no sent command in the recording; cannot check it")
            cmd = core.step(k, decode(state_dec, frames[-1]))
            got, want = encode(cmd, wire), sent[0]
            if got != want:
                divergence = _divergence(i, k, float(ticks["t_s"][i]), decode(cmd_dec, want).duty,
                                         decode(cmd_dec, got).duty, want, got)
                break
        else:
            row = int(ticks["frame_row"][i])
            if row >= len(rx.frames) and rec.cut_short:
                N = i
                break
            frame = decode(state_dec, rx.frames[row]) if row >= 0 else None
            duty, enable = fw.tick(k, float(ticks["t_s"][i]), frame)
            if not np.array_equal(duty, duty_rec[i]) or bool(enable) != bool(ticks["enable"][i]):
                divergence = _divergence(i, k, float(ticks["t_s"][i]), duty_rec[i], duty,
                                         bool(ticks["enable"][i]), bool(enable))
                break
    elapsed = time.perf_counter() - t0
    done = divergence["index"] if divergence else N
    result = {"ok": divergence is None, "ticks": N, "ticks_checked": done, "mode": mode,
              "wire": wire, "elapsed_s": round(elapsed, 3),
              "ticks_per_s": round(done / elapsed, 1) if elapsed > 0 else None,
              "divergence": divergence}
    what = ("command frames identical byte for byte" if core is not None else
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


def _apply(fw, core, event: tuple) -> None:
    kind, data = event
    if kind == "admin":
        fw.apply_admin(data["request"])
    elif data["code"] == "link_up":
        fw.link_event("link_up", data["cause"])
        if core is not None:
            core.link_reset()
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
