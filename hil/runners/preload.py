"""``python -m hil.runners.preload MODULE``: a program started before its arguments are known.

It imports ``MODULE.__main__`` and calls its ``preload()`` if it has one (the program's
imports, numba's kernels: most of what its start costs), then reads the arguments as one
JSON list on stdin and runs ``MODULE.__main__.main(args)``: what ``python -m MODULE ARGS``
does, started earlier. ``hil up`` (:class:`hil.runners.launcher.Launcher`) starts the
controller this way at the same time as the plant and gives it the plant's address once the
plant is ready, so the two programs' start-ups overlap instead of adding up. End of input
before the arguments (the launcher gave up): exit 0, having run nothing.
"""

from __future__ import annotations

import importlib
import json
import sys


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m hil.runners.preload MODULE  (arguments: a JSON list on stdin)",
              file=sys.stderr)
        return 2
    try:
        program = importlib.import_module(f"{argv[0]}.__main__")
        if hasattr(program, "preload"):
            program.preload()
        line = sys.stdin.readline()
    except KeyboardInterrupt:   # stopped while waiting
        return 130
    if not line.strip():
        return 0
    args = json.loads(line)
    sys.argv = [program.__file__, *args]   # what python -m MODULE ARGS has (recordings keep it)
    return program.main(args)


if __name__ == "__main__":
    sys.exit(main())
