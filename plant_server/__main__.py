"""``python -m plant_server``: the simulated arm behind TCP port 50001."""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import sys

from protocol import ProtocolError, describe_sizes
from hil_config.schema import ConfigError, dumps, load, with_flags
from hil_recording import PlantRecorder, destination, open_recorder
from hil_recording import add_arguments as add_record_arguments

from plant_server.core import Plant, PlantParams
from plant_server.server import PlantServer

log = logging.getLogger("plant")

LOOPBACK = ("127.0.0.1", "::1", "localhost")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m plant_server",
        description="The simulated arm (Pinocchio dynamics, drives, friction, end stops) as a TCP "
                    "server. Streams little-endian float32 [q, tau] state frames and receives "
                    "PWM duty command frames. Flags override the config file.")
    p.add_argument("--config", metavar="FILE", help="session TOML config (default: embedded defaults)")
    p.add_argument("--host", help="address to bind (default 127.0.0.1; other addresses warn)")
    p.add_argument("--port", type=int, help="data port (default 50001; 0 = any free port)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), help="pacing (default lockstep)")
    p.add_argument("--wire", choices=("raw", "framed"), help="wire format (default raw)")
    p.add_argument("--period", type=float, metavar="S", help="control period in s (lockstep step)")
    p.add_argument("--rate", type=float, metavar="HZ", help="state-frame rate in realtime (default 1000)")
    p.add_argument("--physics-rate", type=float, metavar="HZ", help="physics rate (default 5000)")
    p.add_argument("--step-timeout", type=float, metavar="S", help="lockstep command timeout (default 1)")
    p.add_argument("--cmd-timeout", type=float, metavar="S", help="realtime drive watchdog (default 0.05)")
    p.add_argument("--takeover", action="store_true", help="a new controller replaces the current one")
    p.add_argument("--stats", metavar="FILE", help="write exit statistics as JSON to FILE")
    add_record_arguments(p, "plant")
    p.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))
    return p


def config_from_args(args: argparse.Namespace):
    cfg = load(args.config)
    flags = {"link.host": args.host, "link.port": args.port, "link.mode": args.mode,
             "link.wire": args.wire, "controller.period_s": args.period,
             "plant.state_rate_hz": args.rate, "plant.physics_rate_hz": args.physics_rate,
             "plant.step_timeout_s": args.step_timeout, "plant.cmd_timeout_s": args.cmd_timeout,
             "plant.takeover": True if args.takeover else None,
             "record.path": args.record, "record.viewer": args.viewer}
    return with_flags(cfg, flags)


async def serve(cfg, args) -> int:
    from robot_model import RobotModel

    model = RobotModel.from_config(cfg.robot)
    plant = Plant(model, PlantParams.from_config(cfg, model))
    plant.reset(model.pose(cfg.scenario.q0), seed=cfg.plant.seed)
    host = cfg.link.host
    if host not in LOOPBACK:
        log.warning("binding %s: the plant is reachable from other machines; anything that connects "
                    "can move the simulated arm (use 127.0.0.1 unless you need this)", host)
    recorder, viewer = open_recorder(
        PlantRecorder, cfg, n=model.n, config_text=dumps(cfg), urdf=model.to_urdf(),
        info={"robot": model.name, "model": "true"},
        kinematics=RobotModel.from_config(cfg.robot).fkine_all,  # its own data: writer thread
        arm_rate_hz=cfg.record.arm_rate_hz)
    if recorder is not None:
        log.info("recording to %s", destination(recorder, viewer))
    result: dict = {}
    try:
        return await _serve(cfg, args, model, plant, host, recorder, result)
    finally:
        if recorder is not None:
            recorder.close(end={"stats": result.get("stats")})   # never raises
            if result.get("stats") is not None:
                result["stats"]["recording"] = recorder.status()
        if viewer is not None and viewer.mode == "web":
            viewer.stop()
        if args.stats and result.get("stats") is not None:
            with open(args.stats, "w", encoding="utf-8") as f:
                json.dump(result["stats"], f, indent=1)


async def _serve(cfg, args, model, plant, host, recorder, result: dict) -> int:
    server = PlantServer(cfg, plant, host=host, port=cfg.link.port, recorder=recorder)
    try:
        await server.start()
    except OSError as exc:
        raise ConfigError(f"cannot listen on {host}:{cfg.link.port}: {exc.strerror}; is another plant "
                          "running? choose another --port (0 = any free port)") from None
    server.stop_on_signals()
    rates = (f"period={cfg.controller.period_s * 1e3:g}ms" if cfg.link.mode == "lockstep"
             else f"state_rate={cfg.plant.state_rate_hz:g}Hz")
    print(f"plant_server ready: {host}:{server.bound_port} wire={cfg.link.wire} n={model.n} "
          f"{describe_sizes(model.n, cfg.link.wire).replace(', ', ' ').replace(' B', 'B')} "
          f"mode={cfg.link.mode} {rates} physics={cfg.plant.physics_rate_hz:g}Hz robot={model.name}",
          flush=True)
    await server.wait_closed()
    stats = server.stats.as_dict()
    result["stats"] = stats
    log.info("exit: %d steps, %d commands (%d rejected), %d watchdog trips, %d connections, "
             "%d refused", stats["steps"], stats["commands"], stats["rejected_commands"],
             stats["watchdog_trips"], stats["connections"], stats["refused"])
    stats["failure"] = server.failure   # written to --stats by serve, after the recording closed
    return 1 if server.failure else 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="plant: %(message)s", stream=sys.stderr)
    try:
        cfg = config_from_args(args)
        return asyncio.run(serve(cfg, args))
    except (ConfigError, ProtocolError, ValueError) as exc:
        print(f"plant_server: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
