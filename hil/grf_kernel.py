"""Compiled (numba) kernels of the emulated sensing and of one GRF controller
tick: serial loops per robot, ``cache=True``, no fastmath, numpy's division
semantics (``error_model="numpy"``).

They compute what the numpy reference in :mod:`hil.mocap_emulation` and
:mod:`hil.grf_controller` computes, operation for operation where it matters
(same formulas in the same order, the same summation order per robot), so the
chosen velocities agree to the last bits and the energies to rounding of a
few sums.  Everything random is drawn in numpy by the caller, and cos/sin/log
are evaluated there too, so results do not depend on the path.

The kernels (in :mod:`hil.grf_kernel_jit`, imported at first use) know
nothing about Sensing or GRFParams: the wrappers in the two modules pass
plain arrays and numbers.  Where numba is missing (``available()`` is False)
the numpy path runs.
"""
from __future__ import annotations

import os

# "auto" (kernel where numba imports), "numpy" (the reference path) or "kernel".
BACKEND_ENV = "HIL_GRF_BACKEND"
BACKENDS = ("auto", "numpy", "kernel")
_JIT: list = []                          # the imported grf_kernel_jit module, or None when numba is missing


def jit():
    """The compiled kernels' module (imported at the first call), or None
    where numba does not import."""
    if not _JIT:
        try:
            from . import grf_kernel_jit
        except ImportError:
            grf_kernel_jit = None
        _JIT.append(grf_kernel_jit)
    return _JIT[0]


def available() -> bool:
    return jit() is not None


# integer codes of the options
SAT_LINF, SAT_EUCLIDEAN = 0, 1
PUSH_OCCLUSION, PUSH_TOWARDS_GOAL, PUSH_TOWARDS_GOAL_CONTACT = 0, 1, 2
CIRCLE_PER_SAMPLE, CIRCLE_CURRENT = 0, 1
TIE_CXX, TIE_EXACT = 0, 1


_ENV_BACKEND: list[str] = []     # HIL_GRF_BACKEND, read once


def use_kernel(backend: str | None) -> bool:
    """Whether to run the compiled kernel for ``backend`` (None: the
    HIL_GRF_BACKEND environment variable, read once; default "auto")."""
    if backend is None:
        if not _ENV_BACKEND:
            _ENV_BACKEND.append(os.environ.get(BACKEND_ENV, "auto"))
        backend = _ENV_BACKEND[0]
    b = backend
    if b == "auto":
        return available()
    if b not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {b!r}")
    if b == "kernel" and not available():
        raise RuntimeError("backend 'kernel' needs numba, which is not importable here")
    return b == "kernel"
