"""The closed loop of the default, gravity-comp and payload scenarios equals the committed
reference traces (hil_tests/fixtures/reference_traces, made by
``python -m hil_tests.fixtures.make_reference_traces``; README.md there says from which commit).

Every variant is rerun in full, in-process lockstep, and compared tick by tick:

* bit for bit: the duty in timer counts, the command frame's float32 duties, the drives-enable
  flag and the firmware's safety state;
* the firmware's float64 values (the duty before the wire, the torque command):
  ``|now - ref| <= 1e-12 x max |ref|`` of that joint over the run. Each tick's law is
  computed afresh from that tick's terms, so its round-off is the size of that joint's
  values. A joint whose values stay below 1e-4 of the largest joint's is round-off residue
  (tau_cmd of joint 4 in the friction-on holds peaks at 6.6e-18 N m; joint 6 is exactly 0):
  it is held to 1e-12 of that 1e-4 instead, ~1e-16 of the quantity, about one ulp of it;
* the plant's float64 state (q, qd, tau): ``|now - ref| <= 1e-12 x max |ref|`` of the
  quantity (all joints, all ticks). The plant integrates its round-off: the quantised loop
  (float32 wire, encoder counts, timer counts) does not correct anything below one count,
  and the ABA mixes every joint's torque into every acceleration, so a joint held near
  zero (q4 of the gravity-comp holds stays below 4e-9 rad) carries the round-off of the
  large joints, not of its own size.

A refactor that changes nothing passes bit for bit (it does on the reference commit); a
failure names scenario, variant, column, the first tick and both values, earliest first.
One more check sends the default scenario's first second through the two real programs over
TCP (``hil up --mode lockstep --record``): the command frames on the wire are the reference's,
byte for byte, and so are the plant states it recorded.
"""

from __future__ import annotations

import difflib
import json
import subprocess
import sys

import numpy as np
import pytest

from hil.runners.inprocess import run_lockstep
from hil_tests.fixtures.make_reference_traces import (PLANT_COLUMNS, SCENARIOS, TICK_COLUMNS,
                                                      reference_path, trace, variants)
from hil_tests.programs import REPO
from hil_config import schema as C
import hil_recording as R
from hil_recording.reader import read_session

REL_TOL = 1e-12
RESIDUE = 1e-4    # a firmware joint below this fraction of the largest joint is residue
EXACT = ("duty_counts", "duty_wire", "enable", "state")
PER_JOINT = ("duty", "tau_cmd")    # the firmware's float64 values: scale per joint
CLOSE = PER_JOINT + PLANT_COLUMNS
assert set(EXACT + CLOSE) == set(TICK_COLUMNS + PLANT_COLUMNS)
REGENERATE = ("if the change is intended, regenerate the references on a clean commit: "
              "python -m hil_tests.fixtures.make_reference_traces (and say why in its message)")


def _reference(scenario: str, i: int | None = None) -> dict[str, np.ndarray]:
    """The scenario's metadata, and variant ``i``'s columns (without the ``v<i>/`` prefix)."""
    with np.load(reference_path(scenario)) as z:
        out = {k: z[k] for k in ("variant_names", "state_names", "period_s")}
        if i is not None:
            prefix = f"v{i}/"
            out.update({k[len(prefix):]: z[k] for k in z.files if k.startswith(prefix)})
    return out


CASES = [pytest.param(s, i, id=f"{s}-{i + 1}")
         for s in SCENARIOS for i in range(len(_reference(s)["variant_names"]))]


def _fmt(col: str, value, state_names) -> str:
    if col == "state":
        return f"{int(value)} ({state_names[int(value)]})"
    if col == "duty_wire":
        return f"{float(value)!r} (0x{np.float32(value).view(np.uint32):08x})"
    return repr(value.item())


def _scale(col: str, ref: np.ndarray) -> np.ndarray:
    """What REL_TOL is relative to, per joint (module docstring)."""
    top = max(float(np.abs(ref).max()), 1e-300)
    if col in PER_JOINT:
        return np.maximum(np.abs(ref).max(axis=0), RESIDUE * top)
    return np.full(ref.shape[1:], top)


def _differences(col: str, ref: np.ndarray, new: np.ndarray) -> np.ndarray:
    """Bool mask (rows x joints) of the values that differ under the column's rule."""
    if col in EXACT:
        if ref.dtype == np.float32:   # bit patterns: -0.0 != 0.0, NaN == NaN
            return ref.view(np.uint32) != new.view(np.uint32)
        return ref != new
    # not (err <= tol): a NaN now counts as a difference
    return ~(np.abs(new - ref) <= REL_TOL * _scale(col, ref))


def _rule(col: str, ref: np.ndarray, j: int) -> str:
    if col in EXACT:
        return "bit for bit" if ref.dtype == np.float32 else "exact"
    scale = float(_scale(col, ref)[j])
    if col not in PER_JOINT:
        of = "max |ref| of all joints"
    elif scale > RESIDUE * np.abs(ref).max():
        of = "max |ref| of this joint"
    else:
        of = "1e-4 x max |ref| of the largest joint (this one is residue)"
    return f"tolerance {REL_TOL * scale:.3g} = 1e-12 x {scale:.6g}, {of}"


def compare(label: str, ref: dict, new: dict, period_s: float, state_names,
            columns: tuple[str, ...] = EXACT + CLOSE) -> list[tuple[int, str]]:
    """(first tick, message) of each column that differs from the reference, earliest first."""
    problems = []
    for col in columns:
        a, b = ref[col], new[col]
        rows = min(len(a), len(b))
        if len(a) != len(b):
            problems.append((rows, f"{label}: {col} has {len(b)} rows, the reference {len(a)} "
                                   f"(the run ended at another tick)"))
        bad = _differences(col, a[:rows], b[:rows])
        if not bad.any():
            continue
        where = np.argwhere(bad.reshape(rows, -1))
        k, j = (int(x) for x in where[0])
        rule = _rule(col, a[:rows], j)
        joint = f", joint {j + 1}" if a.ndim == 2 else ""
        va, vb = (x[k, j] if x.ndim == 2 else x[k] for x in (a, b))
        text = (f"{label}: {col}[tick {k}{joint}] (t = {k * period_s:.3f} s) differs ({rule}): "
                f"reference {_fmt(col, va, state_names)}, now {_fmt(col, vb, state_names)}; "
                f"{len(where)} value(s) differ")
        if col in CLOSE:
            err = np.abs(b[:rows] - a[:rows]) / _scale(col, a[:rows])
            text += f", largest |diff| / scale {np.nanmax(err):.3g}"
        problems.append((k, text))
    return sorted(problems)


def _config_hint(ref_config: str, cfg: C.Config) -> str:
    now = C.dumps(cfg)
    if now == ref_config:
        return "the effective config is the reference's"
    diff = [ln for ln in difflib.unified_diff(ref_config.splitlines(), now.splitlines(),
                                               "reference", "now", n=0, lineterm="")
            if ln[:1] in "+-" and not ln.startswith(("---", "+++"))]
    return "the effective config differs from the reference's:\n  " + "\n  ".join(diff[:12])


@pytest.mark.parametrize("scenario, i", CASES)
def test_the_closed_loop_equals_the_reference(scenario, i):
    ref = _reference(scenario, i)
    runs = variants(scenario)
    names = [str(n) for n in ref["variant_names"]]
    assert [n for n, _ in runs] == names, (
        f"hil/scenarios/{scenario}.toml now has the variants {[n for n, _ in runs]}, the "
        f"references {names}; {REGENERATE}")
    name, cfg = runs[i]
    label = f"{scenario} / variant {i + 1} {name!r}"
    problems = compare(label, ref, trace(cfg), float(ref["period_s"]), ref["state_names"])
    if problems:
        pytest.fail("\n".join([t for _, t in problems]
                              + [_config_hint(str(ref["config"]), cfg), REGENERATE]), pytrace=False)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_without_recorders_the_command_frames_are_the_same(scenario):
    """run_lockstep without recorders (sweeps, bench) takes its own path through the
    controller: its decoded commands, back in float32, are the reference's bit for bit
    (first variant of each scenario)."""
    ref = _reference(scenario, 0)
    rows = []
    run_lockstep(variants(scenario)[0][1], on_step=lambda k, f, c: rows.append(c.duty))
    new = {"duty_wire": np.array(rows).astype(np.float32)}
    problems = compare(f"{scenario} / variant 1 {str(ref['variant_names'][0])!r}, no recorders",
                       ref, new, float(ref["period_s"]), ref["state_names"], ("duty_wire",))
    if problems:
        pytest.fail("\n".join(t for _, t in problems), pytrace=False)


def test_the_tcp_lockstep_session_sends_the_reference_command_frames(tmp_path):
    """``hil up --mode lockstep`` (plant_server and controller_target as two processes over
    TCP) for the default scenario's first second: every command frame on the wire is the
    reference's byte for byte, and the plant's recorded states are the reference's."""
    ticks = 1000
    path = tmp_path / "s.rrd"
    r = subprocess.run([sys.executable, "-m", "hil", "up", "--mode", "lockstep", "--scenario",
                        "default", "--duration", str(ticks / 1000), "--port", "0",
                        "--admin-port", "0", "--record", str(path), "--json"],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["exit"] == "ok"
    ref = _reference("default", 0)
    assert float(ref["period_s"]) == 1e-3
    rec = read_session(path)
    sent = rec.wire[R.WIRE_COMMAND_SENT]
    # the session's commands, then the drives-off one its shutdown sends
    assert len(sent.frames) == ticks + 1 and list(sent.tick[:ticks]) == list(range(ticks))
    wire = np.array([np.frombuffer(f, "<f4") for f in sent.frames[:ticks]])
    new = {"duty_wire": wire}
    cut = {"duty_wire": ref["duty_wire"][:ticks]}
    for col in PLANT_COLUMNS:   # states 0..ticks: before each command, and after the last
        s = rec.series[f"plant/{col}"]
        keep = s.tick <= ticks
        new[col], cut[col] = s.values[keep], ref[col][s.tick[keep]]
        assert s.tick[keep][-1] == ticks
    problems = compare("default over TCP (hil up --mode lockstep)", cut, new,
                       float(ref["period_s"]), ref["state_names"], ("duty_wire",) + PLANT_COLUMNS)
    if problems:
        pytest.fail("\n".join(t for _, t in problems), pytrace=False)
