"""The controller program: firmware core + executive + link + admin endpoint, wired up."""

from __future__ import annotations

import logging
import sys

from protocol import describe_sizes
from hil_config.schema import Config, dumps
from hil_recording import ControllerRecorder, destination, open_recorder
from hil_timing.clock import set_switch_interval
from hil_timing.realtime import plan_for
from robot_model import RobotModel

from controller_target import token as session_token
from controller_target.admin import AdminServer
from controller_target.executive import Executive
from controller_target.firmware import Firmware
from controller_target.link import LinkRefused, PlantLink
from controller_target.trace import TraceRing

log = logging.getLogger("controller")

LOOPBACK = ("127.0.0.1", "::1", "localhost")
CLEAN_EXITS = ("duration reached", "scenario done", "stop requested")


def nominal_model(cfg: Config) -> RobotModel:
    """The firmware's model of the arm: the robot without the true payload, with the
    parameter errors of ``[controller.nominal]`` (seed 000: link masses known to +-15%)."""
    nm = cfg.controller.nominal
    base = RobotModel.from_config(type(cfg.robot)(model=cfg.robot.model))
    return base.nominal(mass_scale=nm.mass_scale, link_mass_scale=nm.link_mass_scale,
                        payload_kg=nm.payload_kg)


class Program:
    def __init__(self, cfg: Config, *, admin: bool = True) -> None:
        self.cfg = cfg
        # realtime: the tick thread's CPU, scheduling and collector (checked here: a CPU
        # this process may not use is an error at start-up, ValueError)
        self.rt_plan = (plan_for("controller", cfg.controller, cfg.plant)
                        if cfg.link.mode == "realtime" else None)
        self.model = nominal_model(cfg)
        self.firmware = Firmware(cfg, self.model)
        lc = cfg.link
        self.link = PlantLink(lc.host, lc.port, self.model.n, wire=lc.wire, mode=lc.mode,
                              period_s=cfg.controller.period_s)
        self.recorder, self.viewer = open_recorder(
            ControllerRecorder, cfg, n=self.model.n, config_text=dumps(cfg),
            urdf=self.model.to_urdf(), info={"robot": self.model.name, "model": "nominal"})
        if self.recorder is not None:
            self.recorder.attach(self.firmware)
            self.link.on_wire = self.recorder.wire_frame
            log.info("recording to %s", destination(self.recorder, self.viewer))
        self.admin = None
        self.token: str | None = None
        self.token_path = None
        self.trace = TraceRing(self.model.n, cfg.controller.period_s)
        if admin:
            if lc.admin_host not in LOOPBACK:
                log.warning("admin endpoint on %s: anyone who can reach it can e-stop the arm "
                            "(changes need the session token)", lc.admin_host)
            self.token = session_token.new_token()
            self.admin = AdminServer(lc.admin_host, lc.admin_port, n=self.model.n,
                                     period_s=cfg.controller.period_s, token=self.token,
                                     trace=self.trace)
            try:
                self.admin.start()
                path = lc.admin_token_file or session_token.default_token_path(self.admin.bound_port)
                self.token_path = session_token.write_token(path, self.token)
            except OSError:
                self.admin.stop()
                self.close_recording({"exit": "admin port unavailable"})
                raise
        self.executive = Executive(cfg, self.firmware, self.link, self.admin, self.recorder,
                                   trace=self.trace, rt_plan=self.rt_plan)

    def ready_line(self) -> str:
        lc = self.cfg.link
        admin = f"{lc.admin_host}:{self.admin.bound_port}" if self.admin else "off"
        token = f" token-file {self.token_path}" if self.token_path else ""
        return (f"controller_target ready: admin {admin}{token} plant {lc.host}:{lc.port} "
                f"wire={lc.wire} n={self.model.n} "
                f"{describe_sizes(self.model.n, lc.wire).replace(', ', ' ').replace(' B', 'B')} "
                f"mode={lc.mode} period={self.cfg.controller.period_s * 1e3:g}ms")

    def run(self) -> tuple[int, dict]:
        cfg = self.cfg
        set_switch_interval()   # once, at the start (hil_timing.clock.SWITCH_INTERVAL_S)
        print(self.ready_line(), flush=True)
        ex = self.executive
        reason = None
        try:
            if cfg.link.mode == "lockstep":
                reason = ex.run_lockstep(cfg.scenario.duration_s)
            else:
                reason = ex.run_realtime(cfg.scenario.duration_s)
        except LinkRefused as exc:
            log.error("%s", exc)
            reason = f"refused by the plant: {exc}"
        finally:
            try:
                ex.shutdown()
                if self.admin is not None:
                    self.admin.stop()
                if self.token_path is not None:
                    session_token.remove_token(self.token_path, self.token)
            finally:
                report = self.report(ex.exit_reason if reason is None else reason)
                self.close_recording(report)
        self.print_summary(report)
        return (0 if report["exit"] == "ok" else 1), report

    def close_recording(self, report: dict) -> None:
        """Write the end marker (the final report) and close the part file (never raises);
        the report gets the recording's status: where it stopped and why."""
        if self.recorder is not None:
            self.recorder.close(end={"report": report})
            report["recording"] = self.recorder.status()
            self.recorder = None

    def report(self, reason: str) -> dict:
        rep = self.firmware.report()
        rep["timing"] = self.executive.timing()
        rep["exit"] = "ok" if reason in CLEAN_EXITS or reason.startswith("SIG") else reason
        rep["exit_detail"] = reason
        rep["mode"] = self.cfg.link.mode
        # the time the run covered: up to the end of the last tick's period
        ticks = self.executive.stats.ticks
        rep["duration_s"] = round(self.firmware.t_s + self.cfg.controller.period_s, 6) if ticks else 0.0
        rep["link_losses"] = self.executive.stats.link_losses.as_list()
        if self.admin is not None:
            rep["admin_bad_requests"] = self.admin.bad_requests
            rep["admin_refused_clients"] = self.admin.refused_clients
        return rep

    def print_summary(self, rep: dict) -> None:
        t = rep["timing"]
        lat = t["lateness_us"]
        rmse = ", ".join(f"{j['rmse_rad']:.4g}" for j in rep["joints"])
        print(f"controller: exit ({rep['exit_detail']}): {t['ticks']} ticks, {t['overruns']} overruns, "
              f"lateness p99 {lat['p99']} us, state {rep['final_state']}, rmse [rad] [{rmse}]",
              file=sys.stderr)
