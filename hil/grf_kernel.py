"""Compiled (numba) kernels of the emulated sensing and of one GRF controller
tick: serial loops per robot, ``cache=True``, no fastmath, numpy's division
semantics (``error_model="numpy"``).

They compute what the numpy reference in :mod:`hil.mocap_emulation` and
:mod:`hil.grf_controller` computes, operation for operation where it matters
(same formulas in the same order, the same summation order per robot), so the
chosen velocities agree to the last bits and the energies to rounding of a
few sums.  Everything random is drawn in numpy by the caller, and cos/sin/log
are evaluated there too, so results do not depend on the path (numpy's SIMD
log differs from libm's in the last bit on AVX-512 machines).

The kernels (in :mod:`hil.grf_kernel_jit`, imported at first use) know
nothing about Sensing or GRFParams: the wrappers pass plain arrays and one
typed parameter record (:data:`PARAMS_DTYPE`, built once per GRFParams by
:func:`hil.grf_controller.kernel_params`), whose option fields hold the named
codes below.  Where numba is missing (``available()`` is False) the numpy
path runs.
"""
from __future__ import annotations

import os

import numpy as np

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


# Integer codes of the options, by the names GRFParams uses.
SAT_LINF, SAT_EUCLIDEAN = 0, 1
PUSH_OCCLUSION, PUSH_TOWARDS_GOAL, PUSH_TOWARDS_GOAL_CONTACT = 0, 1, 2
CIRCLE_PER_SAMPLE, CIRCLE_CURRENT = 0, 1
TIE_CXX, TIE_EXACT = 0, 1
SATURATION_CODES = {"linf": SAT_LINF, "euclidean": SAT_EUCLIDEAN}
PUSH_RULE_CODES = {"occlusion": PUSH_OCCLUSION, "towards-goal": PUSH_TOWARDS_GOAL,
                   "towards-goal-contact": PUSH_TOWARDS_GOAL_CONTACT}
CIRCLING_CODES = {"per-sample": CIRCLE_PER_SAMPLE, "current": CIRCLE_CURRENT}
TIE_CODES = {"cxx": TIE_CXX, "exact": TIE_EXACT}

# The kernels' parameter record: one numpy structured scalar (passed as a
# 1-element array, read as ``p = prm[0]; p.lam``).  Each Coulomb-Buckingham
# potential is its four folded constants (c1, r0, c2, c3), see
# ``grf_controller._cb_constants``; which potentials fill cb_* depends on the
# profile (the simulation's or real.cpp's).
PARAMS_DTYPE = np.dtype([
    ("lam", "f8"),            # sensing radius lambda (m)
    ("dt", "f8"),             # horizon of p' = p + v dt (s)
    ("safe", "f8"),           # safe zone (m)
    ("vmax", "f8"),
    ("mass", "f8"),
    ("std", "f8"),            # proposal standard deviation (m/s)
    ("rho", "f8"),            # occlusion ratio threshold
    ("grad_sat", "f8"),       # saturation of the surface gradient
    ("lost_e", "f8"),         # energy of a sample that loses a neighbour / the object
    ("margin", "f8"),         # push_goal_margin_m
    ("tol", "f8"),            # collinear tolerance (m^2)
    ("reach2", "f8"),         # (safezone + 2 vmax dt)^2: obstacle points any sample can reach
    ("eps", "f8"),            # DBL_EPSILON of targetOcclusion
    # paper-real (real.cpp) only
    ("obs_scale", "f8"), ("nb_scale", "f8"), ("circ_scale", "f8"), ("mass_pair", "f8"), ("nb_sat", "f8"),
    ("f_push", "f8"), ("f_circ", "f8"), ("f_side", "f8"),
    ("cb_obs", "f8", (4,)), ("cb_nb", "f8", (4,)), ("cb_circ", "f8", (4,)), ("cb_push", "f8", (4,)),
    # options (the codes above) and the burn-in
    ("sat_mode", "i8"), ("push_rule", "i8"), ("circ_test", "i8"), ("tie", "i8"), ("keep", "i8"),
], align=True)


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
