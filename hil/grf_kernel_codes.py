"""What the compiled kernels (:mod:`hil.grf_kernel_jit`, :mod:`hil.grf_kernel_aot`)
and their dispatcher (:mod:`hil.grf_kernel`) share: the options' integer
codes and the parameter record.  A leaf: it imports nothing of ours, so the
kernels depend on it and not on the dispatcher that loads them."""
from __future__ import annotations

import numpy as np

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
