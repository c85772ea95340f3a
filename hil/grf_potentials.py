"""The pieces both profiles' energies are made of: the Coulomb-Buckingham
potential (:func:`coulomb_buckingham`, as printed in the paper) with the spec's
constants, the kinetic term, saturation, and the C++'s side tests that decide
push or circle (``orientation``, the front segment, ``targetOcclusion``)."""
from __future__ import annotations

import math

import numpy as np

from .grf_params import GRFParams

FOUR_PI = 4.0 * math.pi
DBL_EPSILON = 2.220446049250313e-16

# Potential constants (eps, eps0, r0, alpha, q1, q2) from the spec.
CB_OBSTACLE = (0.04, 0.04, 0.8, 0.05, 1.0, 1.0)
CB_NEIGHBOUR = (0.04, 0.04, 0.8, 0.65, 50.0, -1.0)
CB_CIRCLE = (0.04, 0.04, 0.8, 0.2, 100.0, -1.0)
CB_PUSH = (0.04, 0.04, 0.8, 0.2, 8e6, -1.0)


def coulomb_buckingham(r, eps, eps0, r0, alpha, q1, q2):
    """CB potential exactly as printed in the paper (``exp(alpha) * (1 - r/r0)``)."""
    r = np.asarray(r, float)
    x = r0 / r
    x2 = x * x
    return (eps * 6.0 / (alpha - 6.0) * math.exp(alpha) * (1.0 - r / r0)
            - eps * alpha / (alpha - 6.0) * (x2 * x2 * x2)
            + q1 * q2 / (FOUR_PI * eps0) / r)


def kinetic(s, m):
    """KE(s, m) = 0.5 s m, s already a squared speed."""
    return 0.5 * np.asarray(s) * m


def saturate(v: np.ndarray, bound: float, mode: str = "linf") -> np.ndarray:
    """Scale vectors (..., 2) down so their norm is at most ``bound``.

    ``linf`` (reference): the larger of |vx|, |vy| becomes the bound.
    """
    v = np.asarray(v, float)
    x, y = v[..., 0], v[..., 1]
    if mode == "linf":
        n = np.maximum(np.abs(x), np.abs(y))
    else:
        n = np.sqrt(x * x + y * y)
    scale = bound / np.maximum(n, bound)        # 1 where within the bound
    return v * scale[..., None]


def _cb_constants(eps, eps0, r0, alpha, q1, q2):
    """(c1, r0, c2, c3) with CB(r) = c1 (1 - r/r0) - c2 (r0/r)^6 + c3 / r, each
    folded exactly as :func:`coulomb_buckingham` evaluates it."""
    return (eps * 6.0 / (alpha - 6.0) * math.exp(alpha), r0, eps * alpha / (alpha - 6.0),
            q1 * q2 / (FOUR_PI * eps0))


def orientation_val(px, py, qx, qy, rx, ry):
    """The C++ ``orientation(p, q, r)`` value, in its own operation order:
    (q.y - p.y)(r.x - q.x) - (q.x - p.x)(r.y - q.y).  Positive: r is right of
    p -> q (clockwise); |val| <= tol: collinear (counts for both sides)."""
    return (qy - py) * (rx - qx) - (qx - px) * (ry - qy)


def front_points(px, py, headings, lam):
    """End of the front segment: p + (cos theta, sin theta) * lambda * 0.5 (C++ ``goCWise``)."""
    return px + np.cos(headings) * lam * 0.5, py + np.sin(headings) * lam * 0.5


def occlusion_pushes(cw, ccw, params: GRFParams):
    """Push (True) or circle from the counts of object points on either side
    of robot -> goal (C++ ``targetOcclusion``)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        if params.occlusion_tie == "cxx":
            rate = np.minimum(cw / (ccw + DBL_EPSILON), ccw / (cw + DBL_EPSILON)) + DBL_EPSILON
            return (cw > 0) & (ccw > 0) & (rate > params.rho)
        rate = np.minimum(cw / ccw, ccw / cw)
        return (cw > 0) & (ccw > 0) & ~(rate <= params.rho)
