"""``python -m plant_server``: the simulated arm behind TCP port 50001."""

import argparse
import sys


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m plant_server", description="plant_server: the simulated arm behind TCP port 50001.")
    p.add_argument("--config", metavar="FILE", help="session TOML config")
    p.parse_args(argv)
    print("plant_server: not implemented yet (see issue tracker); nothing was started", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
