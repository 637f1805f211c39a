"""The session record: every stream read back equals what was logged; wire frames are
byte-exact (against the bytes on a real socket); decimation is counted; damaged and foreign
files give one clear error."""

import errno
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil_tests.conftest import BlockClient, run_lockstep
from hil_tests.programs import REPO, plant
from protocol import CommandFrame, StateFrame, encode
import hil_recording as R
from hil_recording import writer as W
from hil_config.schema import Config, ConfigError, dumps, with_overrides
from hil_recording.reader import read_session
from robot_model import RobotModel

TICKS = 400
GAIN_AT = 250   # an admin gain change is applied before this tick


class Capture:
    """What the recorders were handed, kept independently (the oracle of the round trip)."""

    def __init__(self):
        self.plant = []     # (tick, PlantState)
        self.ticks = []     # (k, t_s, frame or None, duty, enable, counts, q, qd, q_ref, ...)
        self.rx, self.tx, self.sent, self.got = [], [], [], []


def recorded_session(tmp_path: Path, ticks: int = TICKS):
    """An in-process lockstep session recorded through the programs' hooks, with a gain
    change, plus an independent capture of everything handed to the recorders."""
    cfg = Config()
    session_path = tmp_path / "s.rrd"
    model = RobotModel.from_config(cfg.robot)
    kw = dict(recording_id="test-session", n=model.n, config_text=dumps(cfg), wire="raw",
              period_s=cfg.controller.period_s, flush_interval_s=0.02)
    prec = R.PlantRecorder(path=R.part_path(session_path, "plant"), urdf=model.to_urdf(),
                           kinematics=RobotModel.from_config(cfg.robot).fkine_all, **kw)
    crec = R.ControllerRecorder(path=R.part_path(session_path, "controller"), **kw)
    cap = Capture()
    # wrap the hooks to capture what they are given
    p_state, p_wire = prec.plant_state, prec.wire_frame
    c_tick, c_wire = crec.tick, crec.wire_frame

    def plant_state(tick, state):
        cap.plant.append((tick, state))
        p_state(tick, state)

    def plant_wire(direction, frame, t_s, data=None, tick=None, **kw):
        (cap.sent if direction == "downstream" else cap.got).append(
            data if data is not None else encode(frame))
        p_wire(direction, frame, t_s, data, tick, **kw)

    def ctrl_tick(out, lat, comp, rtt):
        fw = crec.fw   # the firmware itself: the row must hold what it had after the tick
        cap.ticks.append(dict(k=out.k, t_s=out.t_s, frame=out.frame, duty=out.duty.copy(),
                              enable=out.enable, counts=fw.counts.copy(), q=fw.q.copy(),
                              qd=fw.qd.copy(), q_ref=fw.q_ref.copy(), qd_ref=fw.qd_ref.copy(),
                              tau_cmd=fw.tau_cmd.copy(), q_fb=fw.q_fb.copy()))
        c_tick(out, lat, comp, rtt)

    def ctrl_wire(direction, frame, data=None):
        (cap.rx if direction == "downstream" else cap.tx).append(
            data if data is not None else encode(frame))
        c_wire(direction, frame, data)

    prec.plant_state, prec.wire_frame = plant_state, plant_wire
    crec.tick, crec.wire_frame = ctrl_tick, ctrl_wire
    request = {"cmd": "set", "kp": {"2": 140}}

    def on_step(k, frame, received):
        if k == GAIN_AT - 1:   # after tick k, before tick k + 1, as the executive does
            crec.admin(request, crec.fw.apply_admin(request))

    s = run_lockstep(cfg, 0, max_steps=ticks, on_step=on_step, recorders=(prec, crec))
    prec.event("connect", "in-process controller")
    crec.link_event("shutdown", "test ends")
    s.firmware.link_event("shutdown", "test ends")
    crec.close(end={"report": {"exit": "ok"}})
    prec.close(end={"stats": {"steps": ticks}})
    return cfg, session_path, cap, s, request


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("record")
    cfg, path, cap, s, request = recorded_session(tmp)
    return cfg, path, cap, s, request, read_session(path)


def test_every_plant_stream_round_trips(recorded):
    cfg, path, cap, s, _, rec = recorded
    assert rec.roles == ["plant", "controller"] and not rec.cut_short
    ticks = np.array([t for t, _ in cap.plant])
    for block, attr in zip(R.PLANT_BLOCKS, R.PLANT_ATTRS):
        series = rec.series[block.name]
        np.testing.assert_array_equal(series.tick, ticks)
        np.testing.assert_array_equal(series.values, np.array([getattr(st, attr) for _, st in cap.plant]))
    np.testing.assert_array_equal(rec.series["plant/drives"].values,
                                  [[st.drives_enabled, st.braked] for _, st in cap.plant])
    np.testing.assert_allclose(rec.series["plant/q"].sim_time_s, [st.t_s for _, st in cap.plant],
                               atol=1e-9)
    states = rec.columns[R.PLANT_DRIVE_STATE]["state"]
    assert states[0] == "braked" and "enabled" in states
    # the 3D view: joint origins of the true model at arm_rate_hz of simulated time
    arm = rec.columns[R.ARM_JOINTS]
    assert 0.35 * 50 <= len(arm) <= 0.41 * 50 + 1      # 0.4 s at 50 Hz
    model = RobotModel.from_config(cfg.robot)
    i = int(np.searchsorted(ticks, arm.tick[-1]))
    np.testing.assert_allclose(arm["positions"][-1], model.fkine_all(cap.plant[i][1].q_rad)[:, :3, 3],
                               atol=1e-6)   # Points3D positions are float32


def test_every_controller_stream_round_trips(recorded):
    _, _, cap, s, _, rec = recorded
    t = rec.ticks
    assert len(t) == TICKS
    np.testing.assert_array_equal(t.tick, [c["k"] for c in cap.ticks])
    np.testing.assert_array_equal(t["t_s"], [c["t_s"] for c in cap.ticks])  # exact
    np.testing.assert_array_equal(t["duty"], [c["duty"] for c in cap.ticks])
    np.testing.assert_array_equal(t["enable"], [c["enable"] for c in cap.ticks])
    np.testing.assert_array_equal(t["frame_row"], np.arange(TICKS))   # no delay: tick k gets frame k
    assert np.isnan(t["lateness"]).all()
    for name in ("counts", "q", "qd", "q_ref", "qd_ref", "tau_cmd", "q_fb"):
        np.testing.assert_array_equal(rec.series[f"controller/{name}"].values,
                                      [c[name] for c in cap.ticks], err_msg=name)
    np.testing.assert_array_equal(rec.series["controller/error"].values,
                                  [c["q_ref"] - c["q"] for c in cap.ticks])
    # the firmware's own metrics record = the ticks flagged "sampled"
    data = s.firmware.record.data
    sampled = np.flatnonzero(t["sampled"])
    np.testing.assert_array_equal(data[:, 0], t["t_s"][sampled])
    np.testing.assert_array_equal(data[:, 1:7], rec.series["controller/q_ref"].values[sampled])


def test_wire_frames_are_the_bytes_handed_over(recorded):
    _, _, cap, _, _, rec = recorded
    assert rec.wire[R.WIRE_STATE_SENT].frames == cap.sent
    assert rec.wire[R.WIRE_STATE_RECEIVED].frames == cap.rx
    assert rec.wire[R.WIRE_COMMAND_SENT].frames == cap.tx
    assert rec.wire[R.WIRE_COMMAND_RECEIVED].frames == cap.got
    assert cap.rx == cap.sent[:TICKS]      # in process nothing changes on the way
    np.testing.assert_array_equal(rec.wire[R.WIRE_COMMAND_SENT].tick[:TICKS], np.arange(TICKS))


def test_state_frames_are_stamped_on_arrival_and_kept_in_order_to_the_end(tmp_path):
    """The controller notes a state frame as it arrives and packs it at the next command,
    tick or event (off the lockstep critical path): the records keep the arrival's wall
    time and tick ordinal, the tick names the frame it was given, the file keeps the order
    things happened in, and a frame received after the last tick is still in the part
    when it closes."""
    from hil_recording import rawlog as RAW

    s = run_lockstep(Config(), 0, max_steps=3)   # a firmware in a running state
    fw = s.firmware
    crec = R.ControllerRecorder(path=tmp_path / "c.raw", recording_id="t", n=6,
                                config_text="", flush_interval_s=3600.0)
    frames = [StateFrame(np.full(6, 0.1 * i), np.full(6, -1.0 * i), seq=i, ack=i,
                         sim_time_s=1e-3 * i) for i in range(4)]
    cmd = CommandFrame(np.full(6, 0.25))
    arrived = []

    def receive(i):
        arrived.append(time.time())
        crec.wire_frame("downstream", frames[i])
        time.sleep(0.025)   # packed later, stamped now

    receive(0)
    crec.wire_frame("upstream", cmd, encode(cmd))   # a command: frame 0 is packed first
    receive(1)
    out = fw.tick(fw.tick_k + 1, fw.t_s + fw.T, frames[1])
    crec.tick(out)                                  # a tick with no command (realtime)
    receive(2)
    crec.link_event("shutdown", "test")             # an event after frame 2 came
    receive(3)                                      # after the last tick and command
    crec.close()
    log = RAW.open_raw(tmp_path / "c.raw")
    chunk = next(RAW.read_chunks(log))
    rx = chunk.fixed[RAW.STATE_RECEIVED]
    assert rx["seq"].tolist() == [0, 1, 2, 3]
    np.testing.assert_array_equal(rx["q_rad"], [f.q_rad for f in frames])
    np.testing.assert_array_equal(rx["tau_nm"], [f.tau_nm for f in frames])
    assert rx["at"].tolist() == [0, 0, 1, 1]        # the tick ordinal when each came
    for wall, t in zip(rx["wall_s"], arrived):
        assert t <= wall < t + 0.02, (wall, t)
    tick = chunk.fixed[RAW.TICK]
    assert tick["frame_row"].tolist() == [1]        # the tick names the frame it was given
    # the order of the records is the order things happened
    rx_at, tx_at = chunk.order[RAW.STATE_RECEIVED], chunk.order[RAW.COMMAND_SENT]
    tick_at, ev_at = chunk.order[RAW.TICK], chunk.order[RAW.EVENT]
    assert rx_at[0] < tx_at[0] < rx_at[1] < tick_at[0] < rx_at[2] < ev_at[-1] < rx_at[3]


def test_events_static_and_end_markers_round_trip(recorded):
    cfg, _, _, s, request, rec = recorded
    states = [e.data for e in rec.role_events("controller", "state")]
    assert states == s.firmware.events            # structured, in order, shutdown included
    gains = [e.data for e in rec.role_events("controller", "gain")]
    assert gains == s.firmware.gain_changes and gains[0]["tick"] == GAIN_AT - 1
    admin = rec.role_events("controller", "admin")
    assert [(e.at, e.data["request"]) for e in admin] == [(GAIN_AT, request)]
    links = [(e.at, e.data["code"]) for e in rec.role_events("controller", "link")]
    assert links == [(0, "link_up"), (TICKS, "shutdown")]
    assert [e.kind for e in rec.role_events("plant")] == ["connect"]
    timeline = rec.columns[R.CONTROLLER_STATE]
    assert timeline["state"] == [e["state"] for e in s.firmware.events]
    assert rec.config == cfg
    assert rec.urdf["plant"] == RobotModel.from_config(cfg.robot).to_urdf()
    assert rec.info["controller"]["recording_id"] == "test-session" == rec.recording_id
    assert rec.end["plant"]["stats"] == {"steps": TICKS}
    assert rec.end["controller"]["telemetry_dropped"] == 0


def test_the_raw_path_reads_back_what_the_rerun_writer_did(tmp_path):
    """The same in-process lockstep session (300 ticks, a gain change), recorded through the
    raw log, reads back bit for bit as it did through the rerun writer the raw log replaced
    (commit 818be75): every series (float64 values, ticks, simulated times), wire frame,
    event and static entry, read from the raw parts and from the merged file (digests in
    hil_tests/fixtures/recording_old_path.json; wall times, pids and versions left out)."""
    import json
    from hil_tests.fixtures.make_recording_digests import TICKS as N, digests
    want = json.loads((Path(__file__).parents[1] / "fixtures" / "recording_old_path.json")
                      .read_text())
    keys = want.pop("config keys")   # the config is compared over the keys 818be75 had
    _, path, _, _, _ = recorded_session(tmp_path, ticks=N)
    for source in ("raw parts", "merged"):
        if source == "merged":
            R.merge_parts(path, n=6, recording_id="test-session")
        got = digests(read_session(path), keys)
        assert sorted(got) == sorted(want), source
        assert [k for k in sorted(want) if got[k] != want[k]] == [], source


def test_raw_batch_encoding_equals_the_codec():
    """Received frames are recorded by their fields and encoded by the conversion: the
    batch encoding is the codec's, frame for frame (raw and framed)."""
    from hil_recording.convert import encoded_frames
    rng = np.random.default_rng(1)
    frames = [StateFrame(rng.normal(size=6), rng.normal(size=6) * 1e-39) for _ in range(20)]
    frames += [StateFrame(rng.normal(size=6), rng.normal(size=6), seq=7, ack=3,
                          sim_time_s=0.25, flags=1)]
    values = np.array([np.hstack((f.q_rad, f.tau_nm)) for f in frames])
    hdr = np.array([(f.seq, f.ack, f.sim_time_s, f.flags) for f in frames],
                   dtype=[("seq", "<i8"), ("ack", "<i8"), ("sim_time_s", "<f8"), ("flags", "<i8")])
    assert encoded_frames("state", values, hdr, "raw") == [encode(f) for f in frames]
    assert encoded_frames("state", values, hdr, "framed") == [encode(f, "framed") for f in frames]
    cmds = [CommandFrame(rng.uniform(-1, 1, 6), seq=i, ack=i, sim_time_s=i * 1e-3) for i in range(5)]
    hdr = np.array([(c.seq, c.ack, c.sim_time_s, c.flags) for c in cmds], dtype=hdr.dtype)
    duty = np.array([c.duty for c in cmds])
    assert encoded_frames("command", duty, hdr, "framed") == [encode(c, "framed") for c in cmds]
    assert encoded_frames("command", duty, hdr, "raw") == [encode(c) for c in cmds]


def test_a_writer_that_falls_behind_drops_telemetry_only(tmp_path, monkeypatch):
    """A writer that cannot write (here: never before close) and has a backlog of
    MAX_PENDING_BLOCKS blocks: the ticks' telemetry is dropped, counted and recorded as a
    drops event; the tick rows (duty, enable, frame) are all kept."""
    from hil_recording import rawlog as RAW
    monkeypatch.setattr(RAW, "BLOCK_BYTES", 4096)
    monkeypatch.setattr(RAW, "MAX_PENDING_BLOCKS", 2)
    s = run_lockstep(Config(), 0, max_steps=3)
    fw = s.firmware
    crec = R.ControllerRecorder(path=tmp_path / "c.raw", recording_id="d", n=6,
                                flush_interval_s=3600.0)   # nothing written until close
    crec.attach(fw)
    out = fw.tick(3, 3e-3, None)        # one tick's output, recorded as 1000 rows
    duties = []
    for k in range(1000):
        out.k, out.t_s = k, k * 1e-3
        out.duty = out.duty + 1e-4
        duties.append(out.duty)
        crec.tick(out, 0.0, 0.0, 0.0)
    crec.close()
    rec = read_session([tmp_path / "c.raw"])
    assert len(rec.ticks) == 1000                       # kept: every tick
    np.testing.assert_array_equal(rec.ticks.tick, np.arange(1000))
    np.testing.assert_array_equal(rec.ticks["duty"], duties)
    kept = len(rec.series["controller/q"].tick)
    assert 0 < kept < 1000                              # dropped
    assert rec.end["controller"]["telemetry_overflow"] == 1000 - kept
    drops = rec.role_events("controller", "drops")
    assert drops and drops[-1].data["overflow"] == 1000 - kept


@pytest.mark.parametrize("kind", ["raw", "rrd"])
def test_a_file_cut_mid_message_reads_up_to_its_last_complete_message(recorded, tmp_path, kind):
    """A part cut off by a kill: a raw log in the middle of a record (the record is ignored
    and counted), a rerun part (of an older build) in the middle of a message."""
    from hil_recording.convert import convert_to_rrd
    _, path, _, _, _, _ = recorded
    part = R.part_path(path, "controller")
    if kind == "rrd":
        part = convert_to_rrd(part, tmp_path / "whole.controller.rrd") and (
            tmp_path / "whole.controller.rrd")
    data = part.read_bytes()
    cut = tmp_path / f"cut.controller.{kind}"
    cut.write_bytes(data[: (len(data) * 2 // 3) // 8 * 8 + 5])   # records are 8-byte aligned
    rec = read_session([cut])
    assert rec.cut_short and cut in rec.no_footer and rec.cut_short_roles == ["controller"]
    assert cut in rec.truncated
    if kind == "raw":
        assert rec.truncated_records == {cut: 1}
    assert 0 < len(rec.ticks) <= TICKS               # a prefix of the session
    np.testing.assert_array_equal(rec.ticks.tick, np.arange(len(rec.ticks)))
    assert rec.last_time_s("controller") >= rec.ticks["t_s"][-1]


def test_the_merge_converts_a_killed_part_and_says_so_in_one_line(recorded, tmp_path):
    """hil up's merge meets a raw part without its end record (its program was SIGKILLed,
    cut mid-record): it converts what is there, names the part, where it ends and the
    record it ignored, in one line; the merged session reads back cut short."""
    import shutil
    _, path, _, _, _, _ = recorded
    session = tmp_path / "m.rrd"
    shutil.copy(R.part_path(path, "plant"), R.part_path(session, "plant"))
    data = R.part_path(path, "controller").read_bytes()
    R.part_path(session, "controller").write_bytes(data[: (len(data) // 2) // 8 * 8 + 4])
    notes = []
    R.merge_parts(session, n=6, recording_id="test-session", on_note=notes.append)
    rec = read_session(session)
    assert rec.cut_short_roles == ["controller"] and 0 < len(rec.ticks) < TICKS
    assert notes == [f"the controller's raw log {R.part_path(session, 'controller')} has no end "
                     f"record (the program was killed?): converted up to t = "
                     f"{rec.ticks['t_s'][-1]:.3f} s simulated; 1 record cut off at the end ignored"]


@pytest.mark.parametrize("content,message", [
    (b"hello", "is not a readable rerun recording"),
    (b"RRF2" + bytes(64), "is not a readable rerun recording"),
])
def test_a_file_that_is_not_a_recording_is_one_clear_error(tmp_path, content, message):
    f = tmp_path / "bad.rrd"
    f.write_bytes(content)
    with pytest.raises(R.RecordError, match=message):
        read_session(f)


def test_a_missing_session_names_the_parts_it_looked_for(tmp_path):
    with pytest.raises(R.RecordError, match=r"no such recording \(and no part files "
                                            r"s\.plant\.raw, s\.controller\.raw"):
        read_session(tmp_path / "s.rrd")


def test_a_rerun_file_of_another_application_is_refused(tmp_path):
    import rerun as rr
    rec = rr.RecordingStream("someone_else")
    rec.save(str(tmp_path / "x.rrd"))
    rec.log("a", rr.Scalars(1.0))
    rec.flush()
    rec.disconnect()
    with pytest.raises(R.RecordError, match="application 'someone_else', not a hil session"):
        read_session(tmp_path / "x.rrd")


def test_part_paths_and_viewer_values():
    assert R.part_path("/x/s.rrd", "plant") == Path("/x/s.plant.raw")
    assert R.part_path("run", "controller") == Path("run.controller.raw")
    assert R.rrd_part_path("/x/s.rrd", "plant") == Path("/x/s.plant.rrd")
    cfg = Config()
    assert with_overrides(cfg, {"record.viewer": "rerun+http://127.0.0.1:1/proxy"}).record.viewer
    with pytest.raises(ConfigError, match="record.viewer = 'foo': expected one of 'none', "
                                          "'spawn', 'web' or a viewer URL"):
        with_overrides(cfg, {"record.viewer": "foo"})


def test_the_blueprint_builds_for_any_joint_count(tmp_path):
    for n in (1, 6, 7):
        R.blueprint(n).save("hil", str(tmp_path / f"bp{n}.rbl"))
        assert (tmp_path / f"bp{n}.rbl").stat().st_size > 0


# ---------------------------------------------------------------- real sockets
def test_the_plant_records_the_exact_bytes_of_its_socket(tmp_path):
    """Byte-exact against the socket: what a plain client received and sent is what the
    plant's part holds, frame for frame (including a rejected command, |duty| > 1)."""
    session = tmp_path / "p.rrd"
    p = plant("--record", str(session))
    try:
        c = BlockClient(p.port)
        received, sent = [], []
        rng = np.random.default_rng(7)
        for i in range(60):
            received.append(c.read(48))
            duty = rng.uniform(-0.3, 0.3, 6) if i != 30 else np.full(6, 1.5)
            sent.append(struct.pack("<6f", *duty))
            c.s.sendall(sent[-1])
        received.append(c.read(48))
        c.s.close()
        p.wait_for_stderr("disconnected")
    finally:
        assert p.stop(signal.SIGTERM) == 0
    rec = read_session(session)
    assert rec.roles == ["plant"] and not rec.cut_short
    assert rec.wire[R.WIRE_STATE_SENT].frames == received
    assert rec.wire[R.WIRE_COMMAND_RECEIVED].frames == sent
    np.testing.assert_array_equal(rec.wire[R.WIRE_STATE_SENT].tick, np.arange(61))
    rejected = rec.role_events("plant", "command_rejected")
    assert len(rejected) == 1 and "duty[0] (joint 1) = 1.5" in rejected[0].text
    assert rec.end["plant"]["stats"]["rejected_commands"] == 1


def test_a_bad_viewer_value_is_one_line_and_starts_nothing():
    r = subprocess.run([sys.executable, "-m", "plant_server", "--port", "0", "--viewer", "sometimes"],
                       cwd=REPO, capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    assert "record.viewer = 'sometimes': expected one of 'none', 'spawn', 'web'" in r.stderr
    assert "Traceback" not in r.stderr and "ready" not in r.stdout


def test_viewer_spawn_without_a_display_says_what_to_do_instead():
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    r = subprocess.run([sys.executable, "-m", "controller_target", "--viewer", "spawn",
                        "--no-admin"], cwd=REPO, capture_output=True, text=True, timeout=30, env=env)
    assert r.returncode == 2
    assert "cannot open a viewer window, there is no display" in r.stderr
    assert "use --viewer web" in r.stderr and "Traceback" not in r.stderr


def test_viewer_web_serves_the_web_viewer_on_localhost(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[record]\nviewer = "web"\ngrpc_port = 0\nweb_port = 0\n')
    p = plant("--config", str(cfg), "--record", str(tmp_path / "w.rrd"))
    try:
        line = p.wait_for_stderr(r"web viewer http://127\.0\.0\.1:\d+", timeout_s=20)
        import re
        import urllib.request
        url = re.search(r"(http://127\.0\.0\.1:\d+)", line).group(1)
        with urllib.request.urlopen(url + "/", timeout=10) as r:
            assert r.status == 200 and b"<html" in r.read(2000).lower()
    finally:
        assert p.stop(signal.SIGINT) == 0
    assert read_session(tmp_path / "w.rrd").roles == ["plant"]


def test_a_live_viewer_gets_every_tenth_row_and_every_event(tmp_path, monkeypatch):
    """--viewer: the writer thread converts what it wrote for the viewer (here a file sink in
    place of the viewer's gRPC one): every LIVE_STRIDE-th telemetry and tick row, every
    event and state change, no wire frames; the raw log itself is complete."""
    import rerun as rr
    from hil_recording import convert as CV
    real = CV.LiveFeed.__init__
    sinks = {}

    def init(self, header, url, on_error, sink=None):
        sinks[header["role"]] = tmp_path / f"live.{header['role']}.rrd"
        real(self, header, url, on_error, sink=rr.FileSink(str(sinks[header["role"]])))
    monkeypatch.setattr(CV.LiveFeed, "__init__", init)
    monkeypatch.setattr(CV, "LIVE_PERIOD_S", 0.0)
    cfg = Config()
    session = tmp_path / "s.rrd"
    kw = dict(recording_id="live", n=6, config_text=dumps(cfg), flush_interval_s=0.01,
              viewer_url="rerun+http://127.0.0.1:9/proxy")
    prec = R.PlantRecorder(path=R.part_path(session, "plant"), **kw)
    crec = R.ControllerRecorder(path=R.part_path(session, "controller"), **kw)
    run_lockstep(cfg, 0, max_steps=TICKS, recorders=(prec, crec))
    crec.link_event("shutdown", "test ends")
    for r in (crec, prec):
        r.close()
    assert prec.error is None and crec.error is None
    live = read_session([sinks["plant"], sinks["controller"]])
    full = read_session(session)
    assert len(full.ticks) == TICKS
    assert len(live.ticks) == len(range(0, TICKS, CV.LIVE_STRIDE))
    np.testing.assert_array_equal(live.series["controller/q"].values,
                                  full.series["controller/q"].values[::CV.LIVE_STRIDE])
    np.testing.assert_array_equal(live.series["plant/q"].tick,
                                  full.series["plant/q"].tick[::CV.LIVE_STRIDE])
    assert [e.data for e in live.events] == [e.data for e in full.events]
    assert live.columns[R.CONTROLLER_STATE]["state"] == full.columns[R.CONTROLLER_STATE]["state"]
    assert not live.wire and len(full.wire) == 4


def test_merge_joins_every_part_with_the_blueprint_and_a_proxy_part(recorded, tmp_path):
    """hil up merges the parts into one file; the fault proxy's part (events only) joins."""
    import shutil
    _, path, _, s, _, _ = recorded
    session = tmp_path / "m.rrd"
    for role in ("plant", "controller"):
        shutil.copy(R.part_path(path, role), R.part_path(session, role))
    proxy = R.EventRecorder(path=R.part_path(session, "proxy"), recording_id="test-session", n=6)
    proxy.event("fault", "stall downstream for 100 ms", 0.2, data={"type": "stall"})
    proxy.close()
    merged = R.merge_parts(session, n=6, recording_id="test-session",
                           extra={"scenario": "default", "exit_reason": None})
    assert merged == session and not R.existing_parts(session)
    rec = read_session(session)
    assert rec.roles == ["plant", "controller", "proxy"] and not rec.cut_short
    assert rec.hil_end == {"scenario": "default", "exit_reason": None}
    fault = rec.role_events("proxy", "fault")
    assert [(f.text, f.sim_time_s, f.data) for f in fault] == [
        ("stall downstream for 100 ms", 0.2, {"type": "stall"})]
    assert len(rec.ticks) == TICKS
    from rerun.chunk import RrdReader
    assert len(RrdReader(session).blueprints()) == 1


# ---------------------------------------------------------------- a killed process
# docs/recording.md: a SIGKILLed program's raw log reaches within 20 ms plus one flush
# interval (record.flush_interval_s, 10 ms) of the kill
KILL_LOSS_BOUND_S = 0.020 + Config().record.flush_interval_s


def raw_last_wall_s(part: Path) -> tuple[float, int]:
    """(wall time of the last timed record, records cut off) of a raw log, read directly."""
    from hil_recording import rawlog as RAW
    log = RAW.open_raw(part)
    last = -np.inf
    for chunk in RAW.read_chunks(log):
        for arr in chunk.fixed.values():
            if "wall_s" in (arr.dtype.names or ()) and len(arr):
                last = max(last, float(arr["wall_s"].max()))
    return last, log.truncated_records


@pytest.mark.timeout(90)
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_killed_plant_loses_at_most_30_ms_of_its_part(tmp_path, mode):
    """SIGKILL a recording plant mid-session, a client reading every state frame and
    answering each with a zero command (so the plant steps until the kill in both pacings):
    its raw log's last record is within KILL_LOSS_BOUND_S (wall clock) of the kill, and
    the log converts: hil replay reads it, cut short."""
    import threading

    session = tmp_path / "k.rrd"
    with plant("--record", str(session), "--mode", mode) as p:
        sock = socket.create_connection(("127.0.0.1", p.port), timeout=5)
        frames = {"n": 0}

        def client():
            buf = b""
            try:
                while True:
                    chunk = sock.recv(65536)
                    if not chunk:
                        return
                    buf += chunk
                    while len(buf) >= 48:
                        buf = buf[48:]
                        frames["n"] += 1
                        frames["last_wall_s"] = time.time()
                        sock.sendall(bytes(24))   # duty 0 on every joint
            except OSError:
                return
        reader = threading.Thread(target=client, daemon=True)
        reader.start()
        deadline = time.monotonic() + 20
        while frames["n"] < 500 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert frames["n"] >= 500, "the plant did not stream"
        time.sleep(1.0)
        p.proc.send_signal(signal.SIGKILL)
        killed_at = time.time()
        p.proc.wait(5)
        sock.close()
        reader.join(5)
    part = R.part_path(session, R.PLANT)
    last_s, cut = raw_last_wall_s(part)
    gap_s = killed_at - last_s
    lost_s = frames["last_wall_s"] - last_s   # against the last frame the client received
    print(f"{mode}: the plant's raw log ends {gap_s * 1e3:.1f} ms before the kill, "
          f"{lost_s * 1e3:.1f} ms before the last frame the client received; {cut} record(s) "
          "cut off")
    assert 0 <= gap_s <= KILL_LOSS_BOUND_S, (
        f"the plant's raw log ends {gap_s * 1e3:.0f} ms before the kill ({lost_s * 1e3:.0f} ms "
        "before the last state frame it sent)")
    rec = read_session(session)                 # converted on the way
    assert R.PLANT in rec.cut_short_roles and part in rec.no_footer
    assert rec.last_wall_s(R.PLANT) == pytest.approx(last_s, abs=1e-6)   # every record read


# ---------------------------------------------------------------- write errors
ENOSPC_TEXT = "No space left on device (ENOSPC)"


def failing_flush(recorder, after: int, exc: BaseException):
    """Make the recorder's writes to its raw log raise ``exc`` from the ``after``-th write
    after the header on."""
    real, calls = recorder.log.write_bytes, {"n": 0}

    def write_bytes(fd, data):
        calls["n"] += 1
        if calls["n"] > after:
            raise exc
        return real(fd, data)
    recorder.log.write_bytes = write_bytes
    return calls


@pytest.mark.parametrize("exc, cause", [
    (OSError(errno.ENOSPC, "No space left on device"), ENOSPC_TEXT),
    (OSError(errno.EIO, "Input/output error"), "Input/output error (EIO)"),
    (PermissionError(errno.EACCES, "Permission denied"), "Permission denied (EACCES)"),
])
def test_a_write_error_stops_the_recording_not_the_session(tmp_path, caplog, exc, cause):
    """A flush that fails mid-session: one log line (what, path, errno text, what to do),
    the session runs to its end, close() does not raise, and status() says where the part
    stops (the last sample flushed before the error) and why."""
    cfg = Config()
    part = R.part_path(tmp_path / "s.rrd", "controller")
    crec = R.ControllerRecorder(path=part, recording_id="t", n=6, config_text=dumps(cfg),
                                flush_interval_s=0.01)
    failing_flush(crec, after=3, exc=exc)
    caplog.set_level("ERROR", logger="record")
    s = run_lockstep(cfg, 0, max_steps=2000, recorders=(None, crec))
    crec.close(end={"report": {"exit": "ok"}})       # does not raise
    assert s.firmware.t_s >= 1.998                    # the session ran to its end
    st = crec.status()
    assert st["ok"] is False and st["closed"] and st["path"] == str(part)
    assert st["error"] == f"flushing a batch to {part} failed: {cause}"
    assert 0 <= st["stopped_at_s"] < 1.999 and st["stopped_at_tick"] is not None
    lines = [r.getMessage() for r in caplog.records if r.name == "record"]
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"recording stopped: flushing a batch to {part} failed: {cause}; "
                               "the session goes on without it (the part holds it up to t = ")
    todo = {errno.ENOSPC: f"free space on the disk holding {tmp_path}, or record to another disk",
            errno.EACCES: f"make {tmp_path} writable, or record elsewhere",
            errno.EIO: f"check the disk holding {tmp_path} (dmesg), or record elsewhere"}
    assert lines[0].endswith(f"; {todo[exc.errno]} (--record PATH)")
    # nothing is queued any more (a long session does not grow memory), hooks still work
    crec.event("late", "after the error")
    assert crec.pending_bytes == 0
    rec = read_session(part)                          # what reached the file reads back
    assert rec.last_time_s(R.CONTROLLER) >= st["stopped_at_s"] - 1e-6


def test_rerun_s_own_writer_error_is_named_by_a_probe_write(tmp_path, caplog, monkeypatch):
    """rerun reports a dead file writer as RuntimeError without an errno: the recorder names
    the errno a probe write next to the file gets (here a full disk)."""
    part = tmp_path / "p.plant.raw"
    prec = R.PlantRecorder(path=part, recording_id="t", n=6)
    monkeypatch.setattr(W, "_probe_write", lambda d: OSError(errno.ENOSPC, "No space left"))
    failing_flush(prec, after=0, exc=RuntimeError("File-writer thread shut down prematurely"))
    caplog.set_level("ERROR", logger="record")
    prec.close(end={"stats": {}})
    st = prec.status()
    assert st["error"] == f"flushing a batch to {part} failed: {ENOSPC_TEXT}"
    assert st["stopped_at_s"] is None  # no sample reached the file
    assert R.destination(prec, None) == f"{part} (stopped already: see the error above)"
    monkeypatch.setattr(W, "_probe_write", lambda d: None)   # the disk is fine again
    what, todo = R.describe_write_error(RuntimeError("writer died"), part)
    assert what == "rerun's file writer stopped (writer died; rerun's own log line names the cause)"


def test_the_status_of_a_clean_close_is_ok_and_ends_at_the_last_sample(recorded):
    _, path, _, s, _, rec = recorded
    prec = R.PlantRecorder(path=path.with_name("x.plant.raw"), recording_id="t", n=6,
                           flush_interval_s=3600.0)   # no batch before close
    assert prec.status() == {"ok": True, "path": str(path.with_name("x.plant.raw")),
                             "stopped_at_s": None, "stopped_at_tick": None, "error": None,
                             "closed": False}
    for k in range(3):
        prec.plant_state(k, s.plant.state)
    prec.close()
    assert prec.status() == {"ok": True, "path": str(path.with_name("x.plant.raw")),
                             "stopped_at_s": round(s.plant.state.t_s, 6), "stopped_at_tick": 2,
                             "error": None, "closed": True}


def test_a_failed_merge_keeps_the_parts_and_leaves_no_merging_file(recorded, tmp_path,
                                                                  monkeypatch):
    import shutil

    import rerun as rr
    _, path, _, _, _, _ = recorded
    session = tmp_path / "m.rrd"
    for role in ("plant", "controller"):
        shutil.copy(R.part_path(path, role), R.part_path(session, role))

    def full(self, *a, **kw):
        raise RuntimeError("File-writer thread shut down prematurely")
    monkeypatch.setattr(rr.RecordingStream, "flush", full)
    monkeypatch.setattr(W, "_probe_write", lambda d: OSError(errno.ENOSPC, "No space left"))
    with pytest.raises(R.RecordError) as err:
        R.merge_parts(session, n=6, recording_id="test-session")
    parts = [R.part_path(session, "plant"), R.part_path(session, "controller")]
    assert str(err.value) == (
        f"merging the parts into {session} failed: {ENOSPC_TEXT}; the parts are kept: "
        f"{parts[0]}, {parts[1]} (hil replay {session} reads them); free space on the disk "
        f"holding {tmp_path}, or record to another disk (--record PATH)")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.controller.raw", "m.plant.raw"]


@pytest.fixture
def small_disk(tmp_path):
    """A 1 MB tmpfs (root only; skipped with the reason where mounting is not permitted)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    try:
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)],
                           capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired) as exc:
        pytest.skip(f"cannot mount a small tmpfs: {exc}")
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs (needs root): {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True, timeout=10)


@pytest.mark.timeout(120)
def test_a_full_disk_stops_the_recording_and_hil_up_reports_it(small_disk):
    """hil up recording onto a 1 MB disk (a 3 s session needs ~3 MB): both programs run to
    the end and report, each part stops where the disk filled (the report says when and
    why), the failed merge keeps the parts and leaves no .merging file, replay reads them."""
    session = small_disk / "s.rrd"
    r = subprocess.run([sys.executable, "-m", "hil", "up", "--mode", "lockstep", "--duration",
                        "3", "--port", "0", "--admin-port", "0", "--json", "--record",
                        str(session)], cwd=REPO, capture_output=True, text=True, timeout=100)
    assert r.returncode == 0, r.stderr
    import json
    rep = json.loads(r.stdout)
    assert rep["exit"] == "ok" and rep["duration_s"] == 3.0
    assert [s["state"] for s in rep["states"]][-2:] == ["RUNNING", "ESTOP"]
    stopped = rep["recording_stopped"]
    assert sorted(stopped) == ["controller", "plant"]
    for role, st in stopped.items():
        part = R.part_path(session, role)
        assert st["error"].endswith(f" to {part} failed: No space left on device (ENOSPC)")
        assert 0.0 < st["stopped_at_s"] < 3.0
    # the merge is refused up front (the disk has no room for it), the parts kept
    assert f"hil up: warning: merging the parts into {session} needs about " in r.stderr
    assert (f"MB free on that disk; the parts are kept: {R.part_path(session, 'plant')}, "
            f"{R.part_path(session, 'controller')}") in r.stderr
    assert "Traceback" not in r.stderr
    assert sorted(p.name for p in small_disk.iterdir()) == ["s.controller.raw", "s.plant.raw"]
    rec = read_session(session)   # the parts, up to where each stopped
    for role, st in stopped.items():
        assert rec.last_time_s(role) >= st["stopped_at_s"] - 1e-6   # rerun keeps ns


def test_a_record_path_in_a_missing_directory_is_refused_not_created(tmp_path):
    missing = tmp_path / "no" / "such" / "s.rrd"
    with pytest.raises(R.RecordPathError, match=r"directory .*/no/such does not exist; create it"):
        R.check_record_path(missing)
    assert not (tmp_path / "no").exists()
    assert R.check_record_path(tmp_path / "s.rrd") == tmp_path / "s.rrd"


def test_a_program_given_a_missing_record_directory_says_so_in_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "plant_server", "--port", "0", "--record",
                        str(tmp_path / "no" / "s.rrd")], cwd=REPO, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "does not exist; create it first" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "no").exists()
