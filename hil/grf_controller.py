"""The GRF controller: Coulomb-Buckingham potentials, kinetic terms and
Metropolis-Hastings sampling of each robot's holonomic velocity.

Faithful to ``grf_controller_spec.md``.  Vectorised as DESIGN.md decision 3
says: every proposal is drawn around the robot's current velocity, so the
energies of all robots x 61 samples are one numpy batch, and only the 60-step
accept/reject scan is sequential (vectorised over robots).

:func:`choose_velocities` is a pure function of (sensing, current velocities,
parameters, numpy Generator).  It knows nothing about where poses come from
or where commands go.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .mocap_emulation import Sensing

FOUR_PI = 4.0 * math.pi
PUSH_RULES = ("occlusion", "towards-goal", "towards-goal-contact")
# |cross product| (m^2) below which a point counts as on a line: collinear
# points must not be classified by rounding noise (a heading-dependent
# rounding flipped the circling direction and made replays diverge).
COLLINEAR_M2 = 1e-12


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

    def __post_init__(self):
        if self.saturation not in ("linf", "euclidean"):
            raise ValueError(f"saturation must be 'linf' or 'euclidean', got {self.saturation!r}")
        if self.push_rule not in PUSH_RULES:
            raise ValueError(f"push_rule must be one of {', '.join(PUSH_RULES)}, got {self.push_rule!r}")
        for name in ("sensing_radius_m", "horizon_s", "vmax_mps", "mass", "proposal_std_mps"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.push_goal_margin_m < 0:
            raise ValueError(f"push_goal_margin_m must be >= 0, got {self.push_goal_margin_m}")
        if self.n_proposals < 1:
            raise ValueError("n_proposals must be >= 1")

    def with_(self, **kw) -> "GRFParams":
        return replace(self, **kw)

    @property
    def keep_index(self) -> int:
        return int(self.keep_from * (self.n_proposals + 1))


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
def object_geometry(sensing: Sensing):
    """Per robot: counts and beam indices of the first, second and last object points."""
    hit = sensing.object_hit
    n_beams = hit.shape[1]
    count = hit.sum(axis=1)
    idx = np.arange(n_beams)
    first = np.where(hit, idx, n_beams).min(axis=1)
    last = np.where(hit, idx, -1).max(axis=1)
    after_first = hit & (idx[None, :] > first[:, None])
    second = np.where(after_first, idx, n_beams).min(axis=1)
    return count, first, second, last


def compact(points: np.ndarray, hit: np.ndarray):
    """Hit points moved to the front of each row, beam order kept.

    Returns (points (N, K, 2), valid (N, K)) with K the largest hit count.
    """
    k = int(hit.sum(axis=1).max()) if hit.size else 0
    order = np.argsort(~hit, axis=1, kind="stable")[:, :k]
    rows = np.arange(len(hit))[:, None]
    return points[rows, order], hit[rows, order]


def circling_clockwise(sensing: Sensing) -> np.ndarray:
    """Circling direction per robot: the front segment test (spec step 2).

    The "clockwise count" is the number of object points right of the front
    segment (the robot's heading): an object on the robot's right means that
    driving forward goes clockwise around it.  Clockwise when that count is >=
    the counter-clockwise (left) count.  With clockwise, the surface gradient
    is ``o_k+1 - o_k`` in beam order (beams go counter-clockwise from the
    heading), which points forward along the surface: the robot keeps its
    heading while circling.  (Counting the left side as clockwise makes the
    gradient point backwards and a differential-drive robot turns on the spot
    forever: the direction flips with every half turn.)
    """
    p = sensing.positions[:, None, :]
    hx, hy = np.cos(sensing.headings)[:, None], np.sin(sensing.headings)[:, None]
    d = sensing.object_points - p
    cross = hx * d[..., 1] - hy * d[..., 0]
    hit = sensing.object_hit
    # Beam 0 runs along the heading: its point is on the segment (cross = 0
    # up to rounding) and belongs to neither side.
    left = (hit & (cross > COLLINEAR_M2)).sum(axis=1)
    right = (hit & (cross < -COLLINEAR_M2)).sum(axis=1)
    return right >= left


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


def energies(sensing: Sensing, samples: np.ndarray, params: GRFParams,
             clockwise: np.ndarray | None = None):
    """U(v) for every robot and sample.

    samples (N, S, 2) holonomic velocities.  Returns (U (N, S), pushing (N, S)).
    Points and neighbour pairs are handled as flat (ragged) arrays so that the
    batch costs what the robots actually sense.
    """
    P = params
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
        # 1. push or circle, from the predicted position
        gx, gy = g[0] - px, g[1] - py                             # (N, S)
        rg = np.sqrt(gx * gx + gy * gy)
        og = np.hypot(op[:, 0] - g[0], op[:, 1] - g[1])           # (T,)
        cand = (r - 1e-9 <= lam) & (og[:, None] < rg[rows])
        cross = gx[rows] * (-dy) - gy[rows] * (-dx)               # (g - p') x (o - p')
        cb = coulomb_buckingham(r, *CB_CIRCLE)
        last = np.append(starts[1:], len(rows)) - 1               # flat index of o_{n-1} per robot
        cb[last] = 0.0                                            # the last point starts no pair
        sums = _segment_sum(np.stack([cand & (cross >= -COLLINEAR_M2), cand & (cross <= COLLINEAR_M2),
                                      r >= lam, cb], axis=-1),
                            starts, n, srows)                     # one reduction for all four sums
        n_left, n_right = sums[..., 0], sums[..., 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.minimum(n_left / n_right, n_right / n_left)
        circle = (n_left == 0) | (n_right == 0) | (ratio <= P.rho)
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
        if clockwise is None:
            clockwise = circling_clockwise(sensing)
        span = np.zeros((n, 2))
        span[srows] = op[last] - op[first]                        # sum of (o_k+1 - o_k)
        span = np.where(clockwise[:, None], span, -span)
        pairs = np.maximum(count - 1, 0).astype(float)
        grad = span[:, None, :] - pairs[:, None, None] * samples
        grad = saturate(grad, P.grad_saturation, P.saturation)
        Mo = (m + 0.01 * m * pairs)[:, None]
        u_circle = (cb_sum + kinetic(grad[..., 0] * grad[..., 0] + grad[..., 1] * grad[..., 1] + 1e-9, Mo)
                    + kinetic(keep_speed, Mo))
        u_circle = np.where(far_any, P.lost_energy, u_circle)
        u_obj = np.where(has[:, None], np.where(pushing, u_push, u_circle), 0.0)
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


def choose_velocities(sensing: Sensing, current: np.ndarray, params: GRFParams,
                      rng: np.random.Generator | None = None,
                      draws: Draws | None = None) -> Decision:
    """One control tick for every robot.

    ``current`` (N, 2) are the robots' current holonomic velocities (the
    chains' starts).  Random numbers come from ``rng`` (or pre-drawn ``draws``).
    """
    current = np.asarray(current, float).reshape(-1, 2)
    n = len(current)
    if draws is None:
        if rng is None:
            raise ValueError("choose_velocities needs rng or draws")
        draws = draw(rng, n, params)
    samples = proposals(current, draws, params)
    U, pushing = energies(sensing, samples, params)
    idx = metropolis_scan(U, draws.uniform, params.temperature)
    rows = np.arange(n)[:, None]
    kept = idx[:, params.keep_index:]
    v = samples[rows, kept].mean(axis=1)
    v = saturate(v, params.vmax_mps, params.saturation)
    push_share = pushing[rows, kept].mean(axis=1)
    count = sensing.object_hit.sum(axis=1)
    return Decision(v, push_share > 0.5, count >= 2, U[np.arange(n), idx[:, -1]])
