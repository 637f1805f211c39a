"""Admin requests parsed and validated off the control loop (pure: no socket, no clock).

:func:`parse_request` turns a decoded JSON object into a frozen :class:`Request` or raises
:class:`RequestError` with a message that names the field, the value and what was
expected. A ``set`` becomes a patch of (joint index, value) pairs per gain vector, checked
against the joint count and the bounds, so that the control thread only swaps values in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

COMMANDS = ("status", "trace", "set", "estop", "reset", "start", "stop")
VECTORS = ("kp", "kd", "ki", "friction_comp_kf")
GAIN_MAX = 1e5            # bound on kp, kd, ki, kf (N m/rad and friends)
SMITH_MAX_S = 10.0
MAX_CAUSE_CHARS = 200


class RequestError(ValueError):
    """The request cannot be used; the message says why and what to send instead."""


@dataclass(frozen=True)
class Request:
    cmd: str
    cause: str | None = None
    #: set: per vector key, ((joint index 0-based, value), ...)
    patch: dict = field(default_factory=dict)
    smith_delay_s: float | None = None
    since: int = 0

    def as_dict(self) -> dict:
        """The request as JSON (no token), as recorded and as :func:`parse_request` reads it."""
        out: dict = {"cmd": self.cmd}
        for key, pairs in self.patch.items():
            out[key] = {str(j + 1): v for j, v in pairs}
        if self.smith_delay_s is not None:
            out["smith_delay_s"] = self.smith_delay_s
        if self.cmd == "trace":
            out["since"] = self.since
        if self.cause is not None:
            out["cause"] = self.cause
        return out


def _cause(v: Any) -> str | None:
    if v is None:
        return None
    text = v if isinstance(v, str) else repr(v)
    # lone surrogates and the like would fail later, in the log or the recording
    return text[:MAX_CAUSE_CHARS].encode("utf-8", "replace").decode("utf-8")


def parse_request(raw: Any, n: int, period_s: float) -> Request:
    if not isinstance(raw, dict) or not isinstance(raw.get("cmd"), str):
        raise RequestError('request must be a JSON object with a "cmd" string, one of '
                           + ", ".join(COMMANDS))
    cmd = raw["cmd"]
    if cmd not in COMMANDS:
        raise RequestError(f"unknown cmd {cmd[:40]!r}; expected one of " + ", ".join(COMMANDS))
    if cmd == "set":
        return parse_set(raw, n)
    if cmd == "trace":
        since = raw.get("since", 0)
        if not isinstance(since, int) or isinstance(since, bool) or since < 0:
            raise RequestError(f"trace: since = {str(since)[:40]!r}: expected a sample index >= 0 "
                               "(the \"next\" of the previous reply)")
        return Request(cmd, since=since)
    return Request(cmd, cause=_cause(raw.get("cause")))


def parse_set(raw: dict, n: int) -> Request:
    unknown = [k for k in raw if k not in ("cmd", "cause", "token", "smith_delay_s") + VECTORS]
    if unknown:
        raise RequestError(f"unknown setting(s) {', '.join(repr(k[:40]) for k in unknown)}; "
                           "expected kp, kd, ki, friction_comp_kf, smith_delay_s")
    patch = {key: vector_patch(key, raw[key], n) for key in VECTORS if key in raw}
    smith = None
    if "smith_delay_s" in raw:
        v = raw["smith_delay_s"]
        if not isinstance(v, (int, float)) or isinstance(v, bool) or \
                (isinstance(v, int) and abs(v) > SMITH_MAX_S) or not math.isfinite(v) \
                or not 0 <= v <= SMITH_MAX_S:
            raise RequestError(f"smith_delay_s = {str(v)[:40]!r}: expected seconds in "
                               f"[0, {SMITH_MAX_S:g}] (0 turns the predictor off)")
        smith = float(v)
    if not patch and smith is None:
        raise RequestError("set needs at least one of kp, kd, ki, friction_comp_kf, smith_delay_s")
    return Request("set", cause=_cause(raw.get("cause")), patch=patch, smith_delay_s=smith)


def vector_patch(key: str, value: Any, n: int) -> tuple[tuple[int, float], ...]:
    """``{"2": 120}`` / ``[..n values..]`` / ``120`` -> ((joint index, value), ...)."""
    if isinstance(value, dict):
        items = list(value.items())
    elif isinstance(value, list):
        if len(value) != n:
            raise RequestError(f"{key} has {len(value)} values, expected {n} (one per joint) "
                               "or a single number for all joints")
        items = [(str(j + 1), v) for j, v in enumerate(value)]
    else:
        items = [(str(j + 1), value) for j in range(n)]
    out = []
    for joint, v in items:
        try:
            j = int(joint)
        except (TypeError, ValueError):
            raise RequestError(f"{key}: joint {str(joint)[:20]!r} is not a joint number; joints "
                               f"are 1..{n}") from None
        if not 1 <= j <= n:
            raise RequestError(f"{key}: joint {j} is out of range; joints are 1..{n}")
        if not isinstance(v, (int, float)) or isinstance(v, bool) or \
                (isinstance(v, int) and abs(v) > GAIN_MAX) or not math.isfinite(v):
            raise RequestError(f"{key}[{j}] = {str(v)[:40]!r}: expected a finite number in "
                               f"[0, {GAIN_MAX:g}]")
        if not 0 <= v <= GAIN_MAX:
            raise RequestError(f"{key}[{j}] = {v!r}: expected a value in [0, {GAIN_MAX:g}]")
        out.append((j - 1, float(v)))
    return tuple(out)
