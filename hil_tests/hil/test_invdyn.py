"""``hil invdyn`` through ``hil.cli.main``: the torque table, inputs, plot, one-line errors."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from hil.cli import main
from robot_model import RobotModel
from robot_model.trajectory import jtraj

from hil_tests.robot_model.conftest import ARM7_URDF


def test_jtraj_to_csv_matches_rne_batch(tmp_path, capsys):
    out, png = tmp_path / "tau.csv", tmp_path / "tau.png"
    assert main(["invdyn", "--q0", "qz", "--qf", "qr", "--duration", "5", "--dt", "0.001",
                 "--out", str(out), "--plot", str(png)]) == 0
    header = out.read_text().splitlines()[0]
    assert header == "t,tau1,tau2,tau3,tau4,tau5,tau6"
    table = np.loadtxt(out, delimiter=",", skiprows=1)
    assert table.shape == (5001, 7)
    m = RobotModel.puma560()
    tr = jtraj(m.pose("qz"), m.pose("qr"), np.linspace(0, 5, 5001))
    assert_allclose(table[:, 0], tr.t, atol=1e-12)
    assert_allclose(table[:, 1:], m.rne_batch(tr.q, tr.qd, tr.qdd), rtol=1e-10, atol=1e-10)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20000
    text = capsys.readouterr().out
    assert "5001 samples" in text and "peak |tau|" in text
    # q5 = 0 throughout (a wrist singularity): one line that says so, with the joints and pose
    line = next(ln for ln in text.splitlines() if ln.startswith("near a singularity"))
    assert line.startswith("near a singularity (sigma_min < 0.01): every sample, t = 0 .. 5 s; ")
    assert "there joint(s) 4, 6 can turn without moving the tool (q = [0, " in line
    assert line.endswith(", 0, 0, 0] rad)")
    assert "above the joint peak torque: none" in text


def test_input_csv_and_npz_with_friction_and_payload(tmp_path, capsys):
    m = RobotModel.puma560().with_payload(1.0)
    tr = jtraj(m.pose("qs"), np.array([0.3, 0.2, -1.2, 0.4, 0.5, 0.6]), np.linspace(0, 1, 101))
    cols = ([f"q{j}" for j in range(1, 7)] + [f"qd{j}" for j in range(1, 7)]
            + [f"qdd{j}" for j in range(1, 7)])
    src = tmp_path / "traj.csv"
    np.savetxt(src, np.hstack([tr.q, tr.qd, tr.qdd]), delimiter=",", header=",".join(cols),
               comments="", fmt="%.17g")
    out = tmp_path / "tau.npz"
    assert main(["invdyn", "--input", str(src), "--dt", "0.01", "--payload-kg", "1",
                 "--friction", "--out", str(out)]) == 0
    with np.load(out) as z:
        assert_allclose(z["t"], tr.t, atol=1e-12)
        assert_allclose(z["tau"], m.rne_batch(tr.q, tr.qd, tr.qdd) - m.drive.friction(tr.qd),
                        rtol=1e-12, atol=1e-12)
    npz = tmp_path / "traj.npz"
    np.savez(npz, q=tr.q, qd=tr.qd, qdd=tr.qdd, t=tr.t + 2.0)
    out2 = tmp_path / "tau2.csv"
    assert main(["invdyn", "--input", str(npz), "--no-armature", "--out", str(out2)]) == 0
    table = np.loadtxt(out2, delimiter=",", skiprows=1)
    assert_allclose(table[:, 0], tr.t + 2.0)
    assert_allclose(table[:, 1:], RobotModel.puma560(armature=False).rne_batch(
        tr.q, tr.qd, tr.qdd), rtol=1e-10, atol=1e-10)
    assert "armature off" in capsys.readouterr().out


def test_urdf_robot_and_joint_vectors(tmp_path, capsys):
    out = tmp_path / "tau.csv"
    assert main(["invdyn", "--robot", str(ARM7_URDF), "--q0", "qz", "--qf",
                 "0.1,0.2,0.3,0.4,0.5,0.6,0.7", "--duration", "0.5", "--dt", "0.01",
                 "--out", str(out)]) == 0
    assert np.loadtxt(out, delimiter=",", skiprows=1).shape == (51, 8)


def test_config_robot_model(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text(f'[robot]\nmodel = "{ARM7_URDF}"\npayload_kg = 0.5\n')
    out = tmp_path / "tau.csv"
    assert main(["invdyn", "--config", str(cfg), "--q0", "qz", "--qf", "qz", "--duration", "0.1",
                 "--dt", "0.05", "--out", str(out)]) == 0
    assert out.read_text().splitlines()[0].endswith("tau7")


def _bad(tmp_path):
    wrong = tmp_path / "wrong.csv"
    wrong.write_text("t,q1,q2\n0,1,2\n")
    text = tmp_path / "text.csv"
    cols = ",".join([f"{p}{j}" for p in ("q", "qd", "qdd") for j in range(1, 7)])
    text.write_text(cols + "\n" + ",".join(["0"] * 17 + ["x"]) + "\n")
    return {"wrong": str(wrong), "text": str(text), "missing": str(tmp_path / "none.csv")}


@pytest.mark.parametrize("argv, match", [
    (["--q0", "qx", "--qf", "qr"], r"--q0 'qx' is neither a known pose \(qz, qr, qs, qn\)"),
    (["--q0", "qz", "--qf", "1,2,3"], r"--qf '1,2,3': expected .* 6 finite .*got 3 value"),
    (["--q0", "qz", "--qf", "qr", "--dt", "0"], r"--dt must be > 0 s, got 0.0"),
    (["--q0", "qz", "--qf", "qr", "--dt", "-1"], r"--dt must be > 0 s"),
    (["--q0", "qz", "--qf", "qr", "--duration", "1.0005"], r"not a whole number of --dt"),
    (["--q0", "qz"], r"give a trajectory: --q0 POSE --qf POSE"),
    (["--input", "{missing}"], r"cannot read input file '.*none.csv': No such file"),
    (["--input", "{wrong}"], r"wrong.csv: missing column\(s\) q3, q4, .*expected a header"),
    (["--input", "{text}"], r"text.csv line 2, column qdd6: 'x' is not a number"),
    (["--input", "{wrong}", "--q0", "qz"], r"either --input FILE or --q0/--qf, not both"),
    (["--robot", "/nonexistent.urdf", "--q0", "qz", "--qf", "qz"], r"does not exist"),
    (["--q0", "qz", "--qf", "qr", "--payload-kg", "-2"], r"--payload-kg must be >= 0"),
])
def test_bad_input_is_one_line(tmp_path, capsys, argv, match):
    paths = _bad(tmp_path)
    argv = [a.format(**paths) for a in argv]
    assert main(["invdyn"] + argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("hil invdyn: error: ") and err.count("\n") == 1
    assert "Traceback" not in err
    import re
    assert re.search(match, err), err


def test_fast_move_is_flagged_above_peak_torque(capsys):
    assert main(["invdyn", "--q0", "qz", "--qf", "qn", "--duration", "0.2", "--dt", "0.001"]) == 0
    text = capsys.readouterr().out
    assert "above the joint peak torque: " in text and "joint(s) 2" in text
