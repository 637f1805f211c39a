"""``python -m controller_target``: the MCU firmware emulator (TCP client of the plant)."""

import argparse
import sys


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m controller_target", description="controller_target: the MCU firmware emulator (TCP client of the plant).")
    p.add_argument("--config", metavar="FILE", help="session TOML config")
    p.parse_args(argv)
    print("controller_target: not implemented yet (see issue tracker); nothing was started", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
