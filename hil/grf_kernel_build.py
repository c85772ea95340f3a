"""Compile one kernel of :mod:`hil.grf_kernel_jit` for one signature into
numba's cache, in a process of its own (started by ``hil.grf_kernel`` when a
kernel is not cached, so the caller runs the numpy path meanwhile).

    python -m hil.grf_kernel_build NAME < pickled signature (tuple of numba types)
    python -m hil.grf_kernel_build --aot      (hil.grf_kernel_aot's module; one build at a time)
"""
from __future__ import annotations

import pickle
import sys


def build_aot() -> int:
    import os
    import time
    from . import grf_kernel_aot
    d = grf_kernel_aot.folder()
    os.makedirs(d, exist_ok=True)
    lock = os.path.join(d, "building")
    try:
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        if time.time() - os.path.getmtime(lock) < 900:
            return 0                     # another process builds it
        os.unlink(lock)                  # a build that died
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    try:
        if grf_kernel_aot.load() is None:
            grf_kernel_aot.build()
    finally:
        os.close(fd)
        os.unlink(lock)
    return 0


def main() -> int:
    if sys.argv[1] == "--aot":
        return build_aot()
    from . import grf_kernel_jit
    name = sys.argv[1]
    sig = pickle.loads(sys.stdin.buffer.read())
    getattr(grf_kernel_jit, name).compile(sig)      # cache=True: written to numba's cache
    return 0


if __name__ == "__main__":
    sys.exit(main())
