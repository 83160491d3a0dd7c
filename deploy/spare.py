"""A warm spare of a service, kept by the supervisor for a `spare = true` service.

    python -m deploy.spare <module> [args ...]

Imports `<module>.service` (else `<module>`), the costly part of a start (the interpreter,
numpy, numba, zenoh, the service's own modules), then waits on stdin. On the line "go" it runs
`<module>` as `python -m <module> args ...` would, in this process; on anything else (EOF: the
supervisor closed the pipe or stopped) it exits 0 without having opened a session. So a
restarted loop service begins at its session and map instead of at the interpreter: on a busy
2-core machine that start is most of a restart's time (benchmarks/chaos.py restart phases).
"""

from __future__ import annotations

import importlib
import importlib.util
import runpy
import sys


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0].startswith("-"):
        print("usage: python -m deploy.spare <module> [args ...]", file=sys.stderr)
        return 2
    module, args = argv[0], argv[1:]
    for name in (f"{module}.service", module):
        try:
            found = importlib.util.find_spec(name) is not None
        except ModuleNotFoundError:  # the parent package is missing
            found = False
        if found:
            importlib.import_module(name)
            break
    if sys.stdin.readline().strip() != "go":
        return 0
    sys.argv = [module, *args]
    runpy.run_module(module, run_name="__main__", alter_sys=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
