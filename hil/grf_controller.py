"""The GRF controller: Coulomb-Buckingham potentials, kinetic terms and
Metropolis-Hastings sampling of each robot's holonomic velocity.

Faithful to ``grf_controller_spec.md`` and, where the spec leaves it open or
reads differently, to the authors' C++ (see the faithfulness fields of
:class:`GRFParams`).  Vectorised as DESIGN.md decision 3 says: every proposal
is drawn around the robot's current velocity, so the energies of all robots x
61 samples are one numpy batch, and only the 60-step accept/reject scan is
sequential (vectorised over robots).  This numpy code is the reference; the
compiled kernel (:mod:`hil.grf_kernel`, called through :mod:`hil.grf_tick`)
computes the same and is what :func:`choose_velocities` runs by default where
numba is available.

:func:`choose_velocities` is a pure function of (sensing, current velocities,
parameters, numpy Generator).  It knows nothing about where poses come from
or where commands go.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from . import grf_kernel as K
from .limits import TICK_RATE_HZ
from .mocap_emulation import Sensing

FOUR_PI = 4.0 * math.pi
PUSH_RULES = ("occlusion", "towards-goal", "towards-goal-contact")
# |cross product| (m^2) below which a point counts as on a line: collinear
# points must not be classified by rounding noise (a heading-dependent
# rounding flipped the circling direction and made replays diverge).
COLLINEAR_M2 = 1e-12
COLLINEAR_CXX_M2 = 1e-7       # the C++ orientation() tolerance
DBL_EPSILON = 2.220446049250313e-16
CIRCLING_TESTS = ("per-sample", "current")
OCCLUSION_TIES = ("cxx", "exact")
INITIAL_VELOCITIES = ("vmax", "zero")

# Controller profiles (issue 16).  "paper-sim": the authors' simulation code
# (src/grf_colletive_transport.cpp, as the spec describes it); "paper-real":
# their real-robot node (src/real.cpp + src/real.h; read at commit 04ee916,
# the only one the code search holds -- the issue cites 7e89a67).  Setting a
# profile (``with_(profile=...)``) sets these constants; explicit keys given
# with it override them.
PROFILES = ("paper-sim", "paper-real")
PROFILE_CONSTANTS = {
    "paper-sim": dict(sensing_radius_m=0.5, horizon_s=0.5, safezone_m=0.15, vmax_mps=0.06, mass=8000.0,
                      n_proposals=60, proposal_std_mps=0.05, keep_from=0.6, rho=0.4, grad_saturation=1.0,
                      lost_energy=1000.0, initial_velocity="vmax", control_rate_hz=10.0),
    # real.cpp, the constructor Controller::Controller (L6-20): sensing 0.30,
    # safezone 0.15, mass 7.0, vmax 0.30, dt 0.01; initial velocity (vmax,
    # vmax) (L49-51); metropolisHastings(): 100 proposals N(v, 0.05) per
    # axis, burn-in int(0.6 * 101) = 60; targetOcclusion(): push when rate >
    # 0.5; fof_Ust(): 10000 when a same-type neighbour is beyond sensing;
    # main(): ros::Rate rate(15).  (Function names are given where the line
    # numbers of the stored copy are only approximate.)
    "paper-real": dict(sensing_radius_m=0.30, horizon_s=0.01, safezone_m=0.15, vmax_mps=0.30, mass=7.0,
                       n_proposals=100, proposal_std_mps=0.05, keep_from=0.6, rho=0.5, grad_saturation=1.0,
                       lost_energy=10000.0, initial_velocity="vmax", control_rate_hz=15.0),
}
# The wheel mapping each profile's node uses (wheel_mapping.MAPPINGS); None:
# the scenario's / lab's.  real.cpp update(): the e-puck mapping.
PROFILE_MAPPING = {"paper-sim": None, "paper-real": "epuck"}


@dataclass(frozen=True)
class GRFParams:
    """Controller constants.  Defaults are the spec's simulation constants."""

    sensing_radius_m: float = 0.5      # lambda
    horizon_s: float = 0.5             # dt of the prediction p' = p + v dt
    safezone_m: float = 0.15
    vmax_mps: float = 0.06
    mass: float = 8000.0               # weights the kinetic terms only
    n_proposals: int = 60
    proposal_std_mps: float = 0.05
    keep_from: float = 0.6             # output = mean of chain[int(0.6 * 61):]
    temperature: float = 1.0
    rho: float = 0.4                   # push/circle occlusion ratio threshold
    grad_saturation: float = 1.0
    lost_energy: float = 1000.0        # energy of a sample that loses a neighbour / the object
    # Options (improvements; defaults reproduce the reference):
    saturation: str = "linf"           # "linf" (reference) or "euclidean"
    # When to push: "occlusion" (reference: the object hides the goal), or
    # also require that the push moves the object's centre c towards the goal
    # g by more than push_goal_margin_m per metre of push, the push taken
    # along robot -> centre ("towards-goal": (g - c) . u > margin, u the unit
    # vector from p' to c) or along robot -> its nearest sensed object point,
    # i.e. the face normal it pushes along ("towards-goal-contact").  Both use
    # the object's centre, which the spec's robot does not know.
    push_rule: str = "occlusion"
    push_goal_margin_m: float = 0.0
    # Faithfulness to the authors' C++ (rezeck/grf_transport,
    # src/grf_colletive_transport.cpp, commit 7e89a67; line numbers of that
    # commit).  Each default is the C++ behaviour; the other value is this
    # project's earlier reading of the spec.
    # * circling_test: the circling-direction test (``goCWise``, about lines
    #   640-680) runs for every sample at the predicted position p' = p + v dt
    #   (``fof_Ut`` moves the robot first, about lines 400-401), counting only
    #   object points closer than lambda to p' ("per-sample"); "current": once
    #   per robot at its current position.
    circling_test: str = "per-sample"
    # * occlusion_tie: the push/circle decision (``targetOcclusion``):
    #   rate = min(cw/(ccw+eps), ccw/(cw+eps)) + eps (eps = DBL_EPSILON) and
    #   push when rate > rho, so an exact rho (counts 2:5, 4:10, 6:15) pushes
    #   ("cxx"); "exact": push when min(cw/ccw, ccw/cw) > rho (ties circle).
    occlusion_tie: str = "cxx"
    # * collinear_tol: ``orientation(p, q, r)`` counts r as on the line p->q
    #   when |(q.y-p.y)(r.x-q.x) - (q.x-p.x)(r.y-q.y)| <= 1e-7 (m^2; the front
    #   segment p->q has length lambda/2).  The earlier value was 1e-12.
    collinear_tol: float = COLLINEAR_CXX_M2
    # * initial_velocity: the robots' velocity before the first tick (the
    #   first chains' start), (vmax, vmax) in the C++ constructor (about lines
    #   74-75), "vmax"; "zero" is the earlier (0, 0).
    initial_velocity: str = "vmax"
    # The controller profile (PROFILES): "paper-real" switches the energies to
    # the real-robot node's rules (see :func:`energies_real`); its constants
    # come from PROFILE_CONSTANTS when it is set with :meth:`with_`.
    profile: str = "paper-sim"
    # Control ticks per second in the fallback (the plant's clock); hardware
    # trials run at the lab's tick_rate_hz.  The real node runs at 15 Hz.
    control_rate_hz: float = TICK_RATE_HZ

    def __post_init__(self):
        if self.saturation not in ("linf", "euclidean"):
            raise ValueError(f"saturation must be 'linf' or 'euclidean', got {self.saturation!r}")
        if self.push_rule not in PUSH_RULES:
            raise ValueError(f"push_rule must be one of {', '.join(PUSH_RULES)}, got {self.push_rule!r}")
        for name in ("sensing_radius_m", "horizon_s", "vmax_mps", "mass", "proposal_std_mps"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name, allowed in (("circling_test", CIRCLING_TESTS), ("occlusion_tie", OCCLUSION_TIES),
                              ("initial_velocity", INITIAL_VELOCITIES)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {', '.join(allowed)}, got {getattr(self, name)!r}")
        if not 0 <= self.collinear_tol < 1e-3:
            raise ValueError(f"collinear_tol must be in [0, 1e-3), got {self.collinear_tol}")
        if self.push_goal_margin_m < 0:
            raise ValueError(f"push_goal_margin_m must be >= 0, got {self.push_goal_margin_m}")
        if self.n_proposals < 1:
            raise ValueError("n_proposals must be >= 1")
        if self.profile not in PROFILES:
            raise ValueError(f"profile must be one of {', '.join(PROFILES)}, got {self.profile!r}")
        if not 1.0 <= self.control_rate_hz <= 50.0:
            raise ValueError(f"control_rate_hz must be in [1, 50], got {self.control_rate_hz}")
        if self.profile == "paper-real":
            for name, value in (("push_rule", "occlusion"), ("circling_test", "per-sample")):
                if getattr(self, name) != value:
                    raise ValueError(f"{name} {getattr(self, name)!r} is not available with profile "
                                     f"'paper-real' (its node has {value!r} only)")

    def with_(self, **kw) -> "GRFParams":
        """A copy with ``kw`` replaced.  A new ``profile`` first brings its
        constants (PROFILE_CONSTANTS); the other keys then override them."""
        prof = kw.get("profile", self.profile)
        if prof != self.profile:
            if prof not in PROFILES:
                raise ValueError(f"profile must be one of {', '.join(PROFILES)}, got {prof!r}")
            kw = {**PROFILE_CONSTANTS[prof], **kw}
        return replace(self, **kw)

    @property
    def mapping(self) -> str | None:
        """The wheel mapping the profile's node uses (None: the scenario's)."""
        return PROFILE_MAPPING[self.profile]

    @property
    def keep_index(self) -> int:
        return int(self.keep_from * (self.n_proposals + 1))


def initial_velocities(n_robots: int, params: GRFParams) -> np.ndarray:
    """(N, 2) velocities before the first tick: (vmax, vmax) as in the C++
    constructor (``initial_velocity="vmax"``), or zero."""
    v = params.vmax_mps if params.initial_velocity == "vmax" else 0.0
    return np.full((n_robots, 2), v)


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


# ------------------------------------------------------------------ energies


def orientation_val(px, py, qx, qy, rx, ry):
    """The C++ ``orientation(p, q, r)`` value, in its own operation order:
    (q.y - p.y)(r.x - q.x) - (q.x - p.x)(r.y - q.y).  Positive: r is right of
    p -> q (clockwise); |val| <= tol: collinear (counts for both sides)."""
    return (qy - py) * (rx - qx) - (qx - px) * (ry - qy)


def front_points(px, py, headings, lam):
    """End of the front segment: p + (cos theta, sin theta) * lambda * 0.5 (C++ ``goCWise``)."""
    return px + np.cos(headings) * lam * 0.5, py + np.sin(headings) * lam * 0.5


def circling_clockwise(sensing: Sensing, params: GRFParams | None = None) -> np.ndarray:
    """Circling direction per robot at its current position (spec step 2;
    ``circling_test="current"``; the default runs it per sample, see
    :func:`energies`).

    The front segment goes from the robot along its heading, length lambda/2;
    the clockwise count is the number of object points right of it (the C++
    ``orientation`` value > 0).  Clockwise when that count is >= the
    counter-clockwise (left) count; a collinear point counts for both, which
    leaves the comparison as it is.  With clockwise, the surface gradient is
    ``o_k+1 - o_k`` in beam order (beams go counter-clockwise from the
    heading), which points forward along the surface: the robot keeps its
    heading while circling.
    """
    P = params or GRFParams()
    lam, tol = P.sensing_radius_m, P.collinear_tol
    px, py = sensing.positions[:, 0:1], sensing.positions[:, 1:2]
    qx, qy = front_points(px, py, sensing.headings[:, None], lam)
    ox, oy = sensing.object_points[..., 0], sensing.object_points[..., 1]
    val = orientation_val(px, py, qx, qy, ox, oy)
    dx, dy = px - ox, py - oy
    near = sensing.object_hit & (np.sqrt(dx * dx + dy * dy) + 1e-9 < lam)
    cw = (near & (val >= -tol)).sum(axis=1)
    ccw = (near & (val <= tol)).sum(axis=1)
    return cw >= ccw


def occlusion_pushes(cw, ccw, params: GRFParams):
    """Push (True) or circle from the counts of object points on either side
    of robot -> goal (C++ ``targetOcclusion``)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        if params.occlusion_tie == "cxx":
            rate = np.minimum(cw / (ccw + DBL_EPSILON), ccw / (cw + DBL_EPSILON)) + DBL_EPSILON
            return (cw > 0) & (ccw > 0) & (rate > params.rho)
        rate = np.minimum(cw / ccw, ccw / cw)
        return (cw > 0) & (ccw > 0) & ~(rate <= params.rho)


def _segment_sum(values: np.ndarray, starts: np.ndarray, n_rows: int, rows: np.ndarray) -> np.ndarray:
    """Sum of consecutive row blocks of ``values`` (T, S) into (n_rows, S).

    ``starts`` are the first flat index of each non-empty block, ``rows`` the
    output row of each block.
    """
    out = np.zeros((n_rows,) + values.shape[1:])
    if len(starts):
        out[rows] = np.add.reduceat(values, starts, axis=0)
    return out


def _flat(mask: np.ndarray):
    """Flat (row, col) indices of a (N, B) mask, rows ascending, cols ascending."""
    rows, cols = np.nonzero(mask)
    if len(rows) == 0:
        return rows, cols, rows, rows
    change = np.empty(len(rows), bool)       # where a new row's block starts
    change[0] = True
    np.not_equal(rows[1:], rows[:-1], out=change[1:])
    starts = np.flatnonzero(change)
    return rows, cols, starts, rows[starts]


def _nearest_points(op: np.ndarray, pos: np.ndarray, rows: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Per robot block: the sensed object point nearest the robot (its contact)."""
    d = op - pos[rows]
    order = np.lexsort((d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1], rows))
    return op[order[starts]]


def energies(sensing: Sensing, samples: np.ndarray, params: GRFParams):
    """U(v) for every robot and sample.

    samples (N, S, 2) holonomic velocities.  Returns (U (N, S), pushing (N, S)).
    Points and neighbour pairs are handled as flat (ragged) arrays so that the
    batch costs what the robots actually sense.
    """
    P = params
    if P.profile == "paper-real":
        return energies_real(sensing, samples, P)
    lam, dt, vmax, m = P.sensing_radius_m, P.horizon_s, P.vmax_mps, P.mass
    pos = sensing.positions
    n, s = samples.shape[:2]
    pred = pos[:, None, :] + samples * dt                        # (N, S, 2)
    px, py = pred[..., 0], pred[..., 1]
    speed2 = samples[..., 0] * samples[..., 0] + samples[..., 1] * samples[..., 1]
    keep_speed = vmax - speed2

    # --- obstacles: only points that some sample can bring within the safe zone
    u_obs = np.zeros((n, s))
    ohit = sensing.obstacle_hit
    if ohit.any():
        reach = P.safezone_m + 2.0 * vmax * dt
        d0 = np.nan_to_num(sensing.obstacle_points - pos[:, None, :], nan=1e3)
        ohit = ohit & (d0[..., 0] * d0[..., 0] + d0[..., 1] * d0[..., 1] < reach * reach)
    if ohit.any():
        rows, cols, starts, srows = _flat(ohit)
        pts = sensing.obstacle_points[rows, cols]               # (T, 2)
        dx = px[rows] - pts[:, None, 0]
        dy = py[rows] - pts[:, None, 1]
        r = np.sqrt(dx * dx + dy * dy) + 1e-9                     # (T, S)
        near = r < P.safezone_m
        cb = np.where(near, coulomb_buckingham(np.where(near, r, 1.0), *CB_OBSTACLE), 0.0)
        u_obs = _segment_sum(cb, starts, n, srows)

    # --- neighbours (cohesion and velocity consensus)
    M = np.full((n, s), m)
    vrel = np.zeros((n, s, 2))
    lost_nb = np.zeros((n, s), bool)
    u_nb = np.zeros((n, s))
    nb = sensing.neighbours
    if nb.any():
        ii, jj, starts, srows = _flat(nb)
        vj = sensing.neighbour_velocities[jj]                    # (P, 2)
        qj = pos[jj] + vj * dt
        dx = px[ii] - qj[:, None, 0]
        dy = py[ii] - qj[:, None, 1]
        r = np.sqrt(dx * dx + dy * dy) + 1e-9                     # (P, S)
        mid = (r > P.safezone_m) & (r < lam)
        sums = _segment_sum(np.stack([r > lam, coulomb_buckingham(r, *CB_NEIGHBOUR), mid,
                                      mid * vj[:, None, 0], mid * vj[:, None, 1]], axis=-1),
                            starts, n, srows)                     # one reduction for all five sums
        lost_nb = sums[..., 0] > 0
        u_nb = sums[..., 1]
        cnt = sums[..., 2]
        vrel = np.stack([sums[..., 3] - cnt * samples[..., 0], sums[..., 4] - cnt * samples[..., 1]], axis=-1)
        M = M + m * cnt
    vrel = saturate(vrel, vmax, P.saturation)
    u_nb = u_nb + kinetic(vrel[..., 0] * vrel[..., 0] + vrel[..., 1] * vrel[..., 1] + 1e-9, M) \
        + kinetic(keep_speed, M)
    u_nb = np.where(lost_nb, P.lost_energy, u_nb)

    # --- object (move around, push); robots with fewer than 2 points skip it
    u_obj = np.zeros((n, s))
    pushing = np.zeros((n, s), bool)
    hit = sensing.object_hit
    count = hit.sum(axis=1)
    has = count >= 2
    if has.any():
        g = sensing.goal
        rows, cols, starts, srows = _flat(hit & has[:, None])
        op = sensing.object_points[rows, cols]                   # (T, 2), beam order per robot
        dx = px[rows] - op[:, None, 0]
        dy = py[rows] - op[:, None, 1]
        r = np.sqrt(dx * dx + dy * dy) + 1e-9                     # (T, S)
        # 1. push or circle, from the predicted position (C++ targetOcclusion):
        # points closer than lambda to p' and not farther from the goal than
        # p' is, classified by the side of p' -> goal.
        gx, gy = g[0] - px, g[1] - py                             # (N, S)
        rg = np.sqrt(gx * gx + gy * gy) + 1e-9
        ogx, ogy = g[0] - op[:, 0], g[1] - op[:, 1]
        og = np.sqrt(ogx * ogx + ogy * ogy) + 1e-9                # (T,)
        near = r < lam
        cand = near & ~(rg[rows] < og[:, None])
        tol = P.collinear_tol
        val = orientation_val(px[rows], py[rows], g[0], g[1], op[:, None, 0], op[:, None, 1])
        # 2. circling direction (C++ goCWise): the front segment from p'
        # (per sample) or from p ("current"), points closer than lambda to it.
        if P.circling_test == "per-sample":
            fx, fy = front_points(px, py, sensing.headings[:, None], lam)       # (N, S)
            fval = orientation_val(px[rows], py[rows], fx[rows], fy[rows], op[:, None, 0], op[:, None, 1])
            fnear = near
        else:
            x0, y0 = pos[:, 0], pos[:, 1]
            fx, fy = front_points(x0, y0, sensing.headings, lam)               # (N,)
            fval = orientation_val(x0[rows], y0[rows], fx[rows], fy[rows], op[:, 0], op[:, 1])[:, None]
            d0x, d0y = x0[rows] - op[:, 0], y0[rows] - op[:, 1]
            fnear = (np.sqrt(d0x * d0x + d0y * d0y) + 1e-9 < lam)[:, None]
        cb = coulomb_buckingham(r, *CB_CIRCLE)
        last = np.append(starts[1:], len(rows)) - 1               # flat index of o_{n-1} per robot
        cb[last] = 0.0                                            # the last point starts no pair
        fw = np.broadcast_to
        sums = _segment_sum(np.stack([cand & (val >= -tol), cand & (val <= tol), r >= lam, cb,
                                      fw(fnear & (fval >= -tol), r.shape), fw(fnear & (fval <= tol), r.shape)],
                                     axis=-1),
                            starts, n, srows)                     # one reduction for all six sums
        circle = ~occlusion_pushes(sums[..., 0], sums[..., 1], P)
        clockwise = sums[..., 4] >= sums[..., 5]                  # (N, S)
        if P.push_rule != "occlusion":
            c = sensing.object_centre
            if c is None:
                raise ValueError(f"push_rule {P.push_rule!r} needs the object's centre in the sensing")
            if P.push_rule == "towards-goal":
                cx, cy = c[0] - px, c[1] - py                     # (N, S) robot -> centre
            else:                                                 # robot -> its contact point, (N, 1)
                u = np.zeros((n, 2))
                u[srows] = _nearest_points(op, pos, rows, starts) - pos[srows]
                cx, cy = u[:, 0:1], u[:, 1:2]
            circle |= ((g[0] - c[0]) * cx + (g[1] - c[1]) * cy
                       <= P.push_goal_margin_m * np.sqrt(cx * cx + cy * cy))
        pushing = ~circle & has[:, None]
        # 3. consecutive points o_0 .. o_{n-1}
        first = starts                                            # flat index of o_0 per robot
        push_far = np.zeros((n, s), bool)
        push_far[srows] = (r[first] >= lam) | (r[first + 1] >= lam)
        r0 = np.ones((n, s))
        r0[srows] = r[first]
        u_push = np.where(push_far, P.lost_energy, coulomb_buckingham(r0, *CB_PUSH))
        far_any = sums[..., 2] > 0
        cb_sum = sums[..., 3]
        span = np.zeros((n, 1, 2))
        span[srows, 0] = op[last] - op[first]                     # sum of (o_k+1 - o_k)
        span = np.where(clockwise[..., None], span, -span)        # (N, S, 2)
        pairs = np.maximum(count - 1, 0).astype(float)
        grad = span - pairs[:, None, None] * samples
        grad = saturate(grad, P.grad_saturation, P.saturation)
        Mo = (m + 0.01 * m * pairs)[:, None]
        u_circle = (cb_sum + kinetic(grad[..., 0] * grad[..., 0] + grad[..., 1] * grad[..., 1] + 1e-9, Mo)
                    + kinetic(keep_speed, Mo))
        u_circle = np.where(far_any, P.lost_energy, u_circle)
        u_obj = np.where(has[:, None], np.where(pushing, u_push, u_circle), 0.0)
    return u_obs + u_obj + u_nb, pushing


# ------------------------------------------------------- paper-real energies
# Potential constants of real.cpp (eps, eps0, r0, alpha, q1, q2) and the
# distance scale each one is applied at.
CB_REAL_OBSTACLE = (0.04, 0.04, 0.8, 1.0, 16.0, 1.0)        # fof_Us: CB(dist * 1.5; ...)
CB_REAL_NEIGHBOUR = (0.04, 0.04, 0.8, 1.0, 16.0, -1.0)      # fof_Ust: CB(dist * 1.1; ..., 16 I, -1), I = +1
CB_REAL_PUSH = (0.04, 0.04, 0.8, 1.0, -8000000.0, 1.0)      # fof_Ut, factor >= 5: CB(dist * factor; ...)
CB_REAL_CIRCLE = (0.04, 0.04, 0.8, 1.0, -64.0, 1.0)         # fof_Ut, else: CB(dist * factor * 1.8; ...)
REAL_OBSTACLE_SCALE = 1.5
REAL_NEIGHBOUR_SCALE = 1.1
REAL_CIRCLE_SCALE = 1.8
REAL_OBJECT_MASS_PER_PAIR = 18.8       # fof_Ut: object_mass (from 0) += 18.8 * mass per point pair
REAL_NEIGHBOUR_SATURATION = 1.0        # fof_Ust: saturation(group_vrel, 1.0)
REAL_PUSH_FACTOR, REAL_CIRCLE_FACTOR, REAL_NO_SIDE_FACTOR = 5.0, 2.2, 1.2   # targetOcclusion


def real_beams(headings):
    """(object beam directions (N, 63, 2), obstacle beam directions (N, 32, 2))
    of the real node: getObjectPoints steps 0.1 rad, getObstaclesPoints 0.2
    rad, both from the heading."""
    from .mocap_emulation import N_OBSTACLE_BEAMS_REAL, OBSTACLE_BEAM_STEP_REAL, beam_directions
    return beam_directions(headings), beam_directions(headings, N_OBSTACLE_BEAMS_REAL, OBSTACLE_BEAM_STEP_REAL)


def _cast_at(pred, dirs, lam, segments):
    """Beams from every sample's p' (N, S, 2) along the robot's beams (N, B, 2):
    points (N, S, B, 2) and hits (N, S, B)."""
    from .mocap_emulation import cast_beams
    n, s = pred.shape[:2]
    b = dirs.shape[1]
    d = np.broadcast_to(dirs[:, None], (n, s, b, 2)).reshape(n * s, b, 2)
    pts, hit = cast_beams(pred.reshape(n * s, 2), d, lam, np.asarray(segments, float).reshape(-1, 2, 2))
    return pts.reshape(n, s, b, 2), hit.reshape(n, s, b)


def real_factor(cw, ccw, params: GRFParams):
    """targetOcclusion's factor from the side counts: no point on one side
    1.2; rate > rho (0.5) 5.0 (push); else 2.2."""
    cw, ccw = np.asarray(cw, float), np.asarray(ccw, float)
    push = occlusion_pushes(cw, ccw, params)
    return np.where((cw == 0) | (ccw == 0), REAL_NO_SIDE_FACTOR, np.where(push, REAL_PUSH_FACTOR, REAL_CIRCLE_FACTOR))


def energies_real(sensing: Sensing, samples: np.ndarray, params: GRFParams):
    """U(v) of the real-robot node (real.cpp fof_Us + fof_Ut + fof_Ust) for
    every robot and sample: (U (N, S), pushing (N, S)).

    Differences from the simulation rules (:func:`energies`), each from real.cpp:
    * fof_Us: obstacle points are cast again from p' = p + v dt, 32 beams
      0.2 rad apart; a point at dist <= 0.5 safezone adds CB(1.5 dist).
    * fof_Ut: object points are cast again from p' (63 beams; the points
      passed in are ignored); points at >= lambda from p' are skipped, not
      priced 1e3; targetOcclusion and goCWise run at p' on those points;
      factor >= 5 (push): U = CB(factor dist_i) of the first point in range,
      returned at once; else every point in range adds CB(1.8 factor dist_i)
      and, when the next beam's point (wrapping 62 -> 0) is in range too, the
      pair adds its surface step to the gradient and 18.8 mass to the object
      mass (which starts at 0); the gradient saturates at 1.0.
    * fof_Ust: CB(1.1 dist), 10000 for the whole term when a neighbour (all
      robots are one type) is beyond lambda; the relative velocity sum
      saturates at 1.0.
    Sums run in the C++ order (beams, then neighbours ascending), so the
    compiled kernel agrees to the last bits.
    """
    P = params
    if sensing.object_segments is None or sensing.obstacle_segments is None:
        raise ValueError("profile 'paper-real' needs the outlines in the sensing (mocap_emulation.sense gives them)")
    lam, dt, vmax, m, safe = P.sensing_radius_m, P.horizon_s, P.vmax_mps, P.mass, P.safezone_m
    pos = sensing.positions
    n, s = samples.shape[:2]
    sx, sy = samples[..., 0], samples[..., 1]
    pred = pos[:, None, :] + samples * dt                        # (N, S, 2)
    px, py = pred[..., 0], pred[..., 1]
    keep_speed = vmax - (sx * sx + sy * sy)
    dirs_obj, dirs_obs = real_beams(sensing.headings)

    # --- fof_Us
    u_obs = np.zeros((n, s))
    if len(sensing.obstacle_segments):
        pts, hit = _cast_at(pred, dirs_obs, lam, sensing.obstacle_segments)
        for b in range(pts.shape[2]):
            dx, dy = pts[:, :, b, 0] - px, pts[:, :, b, 1] - py
            r = np.sqrt(dx * dx + dy * dy) + 1e-9
            add = hit[:, :, b] & (r <= 0.5 * safe)
            if add.any():
                u_obs += np.where(add, coulomb_buckingham(np.where(add, r * REAL_OBSTACLE_SCALE, 1.0),
                                                          *CB_REAL_OBSTACLE), 0.0)

    # --- fof_Ut
    u_obj = np.zeros((n, s))
    pushing = np.zeros((n, s), bool)
    if len(sensing.object_segments):
        pts, hit = _cast_at(pred, dirs_obj, lam, sensing.object_segments)
        nb_ = pts.shape[2]
        ox, oy = pts[..., 0], pts[..., 1]                          # (N, S, B)
        dx, dy = ox - px[..., None], oy - py[..., None]
        r = np.where(hit, np.sqrt(dx * dx + dy * dy) + 1e-9, np.inf)
        inr = r < lam
        tol = P.collinear_tol
        g0, g1 = sensing.goal[0], sensing.goal[1]
        gx, gy = g0 - px, g1 - py
        rg = (np.sqrt(gx * gx + gy * gy) + 1e-9)[..., None]
        ogx, ogy = g0 - ox, g1 - oy
        og = np.sqrt(ogx * ogx + ogy * ogy) + 1e-9
        cand = inr & ~(rg < og)
        val = orientation_val(px[..., None], py[..., None], g0, g1, ox, oy)
        cw = (cand & (val >= -tol)).sum(axis=2)
        ccw = (cand & (val <= tol)).sum(axis=2)
        factor = real_factor(cw, ccw, P)                          # (N, S)
        fx, fy = front_points(px, py, sensing.headings[:, None], lam)
        fval = orientation_val(px[..., None], py[..., None], fx[..., None], fy[..., None], ox, oy)
        cwise = (inr & (fval >= -tol)).sum(axis=2) >= (inr & (fval <= tol)).sum(axis=2)
        pushing = factor >= REAL_PUSH_FACTOR
        first = np.argmax(inr, axis=2)                           # the first point in range (beam order)
        r_first = np.take_along_axis(np.where(inr, r, 1.0), first[..., None], axis=2)[..., 0]
        u_push = coulomb_buckingham(r_first * factor, *CB_REAL_PUSH)
        ut = np.zeros((n, s))
        gx_, gy_ = np.zeros((n, s)), np.zeros((n, s))
        mo = np.zeros((n, s))
        for b in range(nb_):
            c = (b + 1) % nb_
            here = inr[..., b]
            if not here.any():
                continue
            ut += np.where(here, coulomb_buckingham(np.where(here, r[..., b] * factor * REAL_CIRCLE_SCALE, 1.0),
                                                    *CB_REAL_CIRCLE), 0.0)
            pair = here & inr[..., c]
            if not pair.any():
                continue
            dvx = np.where(cwise, ox[..., c] - ox[..., b], ox[..., b] - ox[..., c])
            dvy = np.where(cwise, oy[..., c] - oy[..., b], oy[..., b] - oy[..., c])
            gx_ = np.where(pair, gx_ + (dvx - sx), gx_)
            gy_ = np.where(pair, gy_ + (dvy - sy), gy_)
            mo = np.where(pair, mo + REAL_OBJECT_MASS_PER_PAIR * m, mo)
        grad = saturate(np.stack([gx_, gy_], axis=-1), P.grad_saturation, P.saturation)
        # Ut += KE(group_speed, object_mass) + KE(object_mass, vmax - my_speed)
        u_circle = ut + (0.5 * (grad[..., 0] * grad[..., 0] + grad[..., 1] * grad[..., 1] + 1e-9) * mo
                         + 0.5 * mo * keep_speed)
        u_obj = np.where(pushing, u_push, u_circle)

    # --- fof_Ust (neighbours ascending, as getAllRobotsNeighborns lists them)
    u_nb = np.zeros((n, s))
    lost = np.zeros((n, s), bool)
    vrx, vry = np.zeros((n, s)), np.zeros((n, s))
    M = np.full((n, s), m)
    nb = sensing.neighbours
    vel = np.asarray(sensing.neighbour_velocities, float)
    for i in np.flatnonzero(nb.any(axis=1)):
        for j in np.flatnonzero(nb[i]):
            qx, qy = pos[j, 0] + vel[j, 0] * dt, pos[j, 1] + vel[j, 1] * dt
            dx, dy = qx - px[i], qy - py[i]
            r = np.sqrt(dx * dx + dy * dy) + 1e-9
            lost[i] |= r > lam
            u_nb[i] += coulomb_buckingham(r * REAL_NEIGHBOUR_SCALE, *CB_REAL_NEIGHBOUR)
            mid = (r < lam) & (r > safe)
            vrx[i] = np.where(mid, vrx[i] + (vel[j, 0] - sx[i]), vrx[i])
            vry[i] = np.where(mid, vry[i] + (vel[j, 1] - sy[i]), vry[i])
            M[i] = np.where(mid, M[i] + m, M[i])
    vr = saturate(np.stack([vrx, vry], axis=-1), REAL_NEIGHBOUR_SATURATION, P.saturation)
    u_nb = u_nb + (0.5 * (vr[..., 0] * vr[..., 0] + vr[..., 1] * vr[..., 1] + 1e-9) * M + 0.5 * M * keep_speed)
    u_nb = np.where(lost, P.lost_energy, u_nb)
    return u_obs + u_obj + u_nb, pushing


# ------------------------------------------------------------------ sampling
@dataclass
class Draws:
    """The random numbers of one tick: proposal noise and acceptance uniforms."""

    noise: np.ndarray    # (N, K, 2) standard normal
    uniform: np.ndarray  # (N, K) in [0, 1)


def draw(rng: np.random.Generator, n_robots: int, params: GRFParams) -> Draws:
    k = params.n_proposals
    return Draws(rng.standard_normal((n_robots, k, 2)), rng.random((n_robots, k)))


@dataclass
class Decision:
    velocities: np.ndarray      # (N, 2) chosen holonomic velocities
    pushing: np.ndarray         # (N,) the chosen sample's neighbourhood pushes (mode of the kept chain)
    sees_object: np.ndarray     # (N,) at least 2 object points sensed
    energy: np.ndarray          # (N,) energy of the chain's last state
    sample_energies: np.ndarray | None = None   # (N, K+1) U of the chain start and every proposal
    sample_pushing: np.ndarray | None = None    # (N, K+1) whether each sample pushes


def proposals(v0: np.ndarray, draws: Draws, params: GRFParams) -> np.ndarray:
    """(N, K+1, 2): the chain start v0 then K proposals around v0, saturated."""
    prop = v0[:, None, :] + params.proposal_std_mps * draws.noise
    prop = saturate(prop, params.vmax_mps, params.saturation)
    return np.concatenate([v0[:, None, :], prop], axis=1)


SCAN_PYTHON_MAX_ROBOTS = 32


def _scan_lists(U: np.ndarray, threshold: np.ndarray) -> np.ndarray:
    """The accept/reject scan robot by robot in plain Python floats: for a few
    robots this beats numpy's per-call overhead; same arithmetic, same result."""
    out = []
    for u_row, t_row in zip(U.tolist(), threshold.tolist()):
        cur, cur_e = 0, u_row[0]
        row = [0]
        for k in range(1, len(u_row)):
            e = u_row[k]
            if e < cur_e + t_row[k - 1]:
                cur, cur_e = k, e
            row.append(cur)
        out.append(row)
    return np.array(out, dtype=np.intp)


def metropolis_scan(U: np.ndarray, uniform: np.ndarray, temperature: float = 1.0) -> np.ndarray:
    """Indices (N, K+1) of the chain's state after each step (index 0 = start)."""
    # u < exp(-dE/T)  <=>  dE < -T log u, and dE < 0 is implied (-log u >= 0).
    n, k1 = U.shape
    with np.errstate(divide="ignore"):
        threshold = -temperature * np.log(uniform)                # (N, K), +inf for u = 0
    if n <= SCAN_PYTHON_MAX_ROBOTS:
        return _scan_lists(U, threshold)
    idx = np.zeros((k1, n), dtype=np.intp)
    cur = np.zeros(n, dtype=np.intp)
    cur_e = U[:, 0].copy()
    Ut = np.ascontiguousarray(U.T)
    thr = np.ascontiguousarray(threshold.T)
    for k in range(1, k1):
        acc = Ut[k] < cur_e + thr[k - 1]
        np.copyto(cur, k, where=acc)
        np.copyto(cur_e, Ut[k], where=acc)
        idx[k] = cur
    return idx.T


def _cb_constants(eps, eps0, r0, alpha, q1, q2):
    """(c1, r0, c2, c3) with CB(r) = c1 (1 - r/r0) - c2 (r0/r)^6 + c3 / r, each
    folded exactly as :func:`coulomb_buckingham` evaluates it."""
    return (eps * 6.0 / (alpha - 6.0) * math.exp(alpha), r0, eps * alpha / (alpha - 6.0),
            q1 * q2 / (FOUR_PI * eps0))


def choose_velocities(sensing: Sensing, current: np.ndarray, params: GRFParams,
                      rng: np.random.Generator | None = None,
                      draws: Draws | None = None, backend: str | None = None) -> Decision:
    """One control tick for every robot.

    ``current`` (N, 2) are the robots' current holonomic velocities (the
    chains' starts).  Random numbers come from ``rng`` (or pre-drawn ``draws``).
    ``backend``: "auto" (default: the compiled kernel of :mod:`hil.grf_kernel`
    where numba is available), "kernel" or "numpy" (the reference below).
    """
    current = np.ascontiguousarray(current, float).reshape(-1, 2)
    n = len(current)
    if draws is None:
        if rng is None:
            raise ValueError("choose_velocities needs rng or draws")
        draws = draw(rng, n, params)
    if K.use_kernel(backend):
        from .grf_tick import run_choose_kernel
        dec = run_choose_kernel(sensing, current, params, draws, backend)
        if dec is not None:
            return dec
    samples = proposals(current, draws, params)
    U, pushing = energies(sensing, samples, params)
    idx = metropolis_scan(U, draws.uniform, params.temperature)
    rows = np.arange(n)[:, None]
    kept = idx[:, params.keep_index:]
    v = samples[rows, kept].mean(axis=1)
    v = saturate(v, params.vmax_mps, params.saturation)
    push_share = pushing[rows, kept].mean(axis=1)
    count = sensing.object_hit.sum(axis=1)
    return Decision(v, push_share > 0.5, count >= 2, U[np.arange(n), idx[:, -1]], U, pushing)
