"""Compile one kernel of :mod:`hil.grf_kernel_jit` for one signature into
numba's cache, in a process of its own (started by ``hil.grf_kernel`` when a
kernel is not cached, so the caller runs the numpy path meanwhile).

    python -m hil.grf_kernel_build NAME < pickled signature (tuple of numba types)
"""
from __future__ import annotations

import pickle
import sys


def main() -> int:
    from . import grf_kernel_jit
    name = sys.argv[1]
    sig = pickle.loads(sys.stdin.buffer.read())
    getattr(grf_kernel_jit, name).compile(sig)      # cache=True: written to numba's cache
    return 0


if __name__ == "__main__":
    sys.exit(main())
