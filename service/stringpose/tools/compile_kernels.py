"""Compile the core's kernels into numba's cache and exit: ``python -m stringpose.tools.compile_kernels``.

docker/Dockerfile runs it at build time (with the image's ``NUMBA_CACHE_DIR``), so a new container loads the
compiled FK, tick and block kernels from the cache instead of compiling them before its first log line. It takes
the core's own start-up path (``stringpose.core.main.build`` with the default settings), so the cache holds
exactly what ``stringpose core`` loads. No socket is opened.
"""

from __future__ import annotations

import argparse
import sys
import time


def main(argv: list[str] | None = None) -> int:
    from ..core import main as core_main

    parser = argparse.ArgumentParser(prog="python -m stringpose.tools.compile_kernels")
    core_main.configure(parser)
    args = parser.parse_args(argv)
    t0 = time.monotonic()
    core_main.build(core_main.settings_from_args(args), args)
    print(
        f"compile_kernels: the core's kernels compiled (or loaded from the cache) in {time.monotonic() - t0:.1f} s",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
