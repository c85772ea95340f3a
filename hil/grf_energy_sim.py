"""U(v) of the authors' simulation (profile "paper-sim", the spec's rules):
obstacle, neighbour and object terms for every robot and sample, the points
and neighbour pairs handled as flat (ragged) arrays so that the batch costs
what the robots actually sense.  :func:`hil.grf_controller.energies` picks
this or :func:`hil.grf_energy_real.energies_real` by profile."""
from __future__ import annotations

import numpy as np

from .grf_params import GRFParams
from .grf_potentials import (CB_CIRCLE, CB_NEIGHBOUR, CB_OBSTACLE, CB_PUSH, coulomb_buckingham, front_points,
                             kinetic, occlusion_pushes, orientation_val, saturate)
from .mocap_emulation import Sensing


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


def energies_sim(sensing: Sensing, samples: np.ndarray, params: GRFParams):
    """U(v) for every robot and sample under the simulation rules.

    samples (N, S, 2) holonomic velocities.  Returns (U (N, S), pushing (N, S)).
    """
    P = params
    dt, vmax = P.horizon_s, P.vmax_mps
    pos = sensing.positions
    pred = pos[:, None, :] + samples * dt                        # (N, S, 2)
    px, py = pred[..., 0], pred[..., 1]
    speed2 = samples[..., 0] * samples[..., 0] + samples[..., 1] * samples[..., 1]
    keep_speed = vmax - speed2
    u_obs = _obstacle_term(sensing, px, py, P)
    u_nb = _neighbour_term(sensing, samples, px, py, keep_speed, P)
    u_obj, pushing = _object_term(sensing, samples, px, py, keep_speed, P)
    return u_obs + u_obj + u_nb, pushing


def _obstacle_term(sensing: Sensing, px, py, P: GRFParams) -> np.ndarray:
    """Obstacles: only points that some sample can bring within the safe zone."""
    dt, vmax = P.horizon_s, P.vmax_mps
    pos = sensing.positions
    n, s = px.shape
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
    return u_obs


def _neighbour_term(sensing: Sensing, samples, px, py, keep_speed, P: GRFParams) -> np.ndarray:
    """Neighbours: cohesion and velocity consensus."""
    lam, dt, vmax, m = P.sensing_radius_m, P.horizon_s, P.vmax_mps, P.mass
    pos = sensing.positions
    n, s = samples.shape[:2]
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
    return np.where(lost_nb, P.lost_energy, u_nb)


def _object_term(sensing: Sensing, samples, px, py, keep_speed, P: GRFParams):
    """The object (move around it, push it): (U (N, S), pushing (N, S)).
    Robots with fewer than 2 object points skip it."""
    lam, m = P.sensing_radius_m, P.mass
    n, s = samples.shape[:2]
    u_obj = np.zeros((n, s))
    pushing = np.zeros((n, s), bool)
    hit = sensing.object_hit
    count = hit.sum(axis=1)
    has = count >= 2
    if not has.any():
        return u_obj, pushing
    rows, cols, starts, srows = _flat(hit & has[:, None])
    op = sensing.object_points[rows, cols]                   # (T, 2), beam order per robot
    dx = px[rows] - op[:, None, 0]
    dy = py[rows] - op[:, None, 1]
    r = np.sqrt(dx * dx + dy * dy) + 1e-9                     # (T, S)
    cb = coulomb_buckingham(r, *CB_CIRCLE)
    last = np.append(starts[1:], len(rows)) - 1               # flat index of o_{n-1} per robot
    cb[last] = 0.0                                            # the last point starts no pair
    sums = _object_sums(sensing, px, py, op, r, cb, rows, starts, srows, P)
    circle = ~occlusion_pushes(sums[..., 0], sums[..., 1], P)
    clockwise = sums[..., 4] >= sums[..., 5]                  # (N, S)
    if P.push_rule != "occlusion":
        circle |= _push_misses_goal(sensing, px, py, op, rows, starts, srows, P)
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
    return u_obj, pushing


def _object_sums(sensing: Sensing, px, py, op, r, cb, rows, starts, srows, P: GRFParams) -> np.ndarray:
    """Per robot and sample, in one reduction: the object points on either side
    of p' -> goal that decide push or circle, whether a point is beyond lambda,
    the circling potentials' sum, and the points on either side of the front
    segment that decide the circling direction.  (N, S, 6)."""
    lam = P.sensing_radius_m
    pos = sensing.positions
    n = len(pos)
    g = sensing.goal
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
    fw = np.broadcast_to
    return _segment_sum(np.stack([cand & (val >= -tol), cand & (val <= tol), r >= lam, cb,
                                  fw(fnear & (fval >= -tol), r.shape), fw(fnear & (fval <= tol), r.shape)],
                                 axis=-1),
                        starts, n, srows)                     # one reduction for all six sums


def _push_misses_goal(sensing: Sensing, px, py, op, rows, starts, srows, P: GRFParams) -> np.ndarray:
    """The push rules beyond "occlusion": True where the push would not move the
    object's centre towards the goal by more than ``push_goal_margin_m`` per
    metre of push (the push along robot -> centre, "towards-goal", or robot ->
    its contact point, "towards-goal-contact")."""
    pos = sensing.positions
    n = len(pos)
    g = sensing.goal
    c = sensing.object_centre
    if c is None:
        raise ValueError(f"push_rule {P.push_rule!r} needs the object's centre in the sensing")
    if P.push_rule == "towards-goal":
        cx, cy = c[0] - px, c[1] - py                     # (N, S) robot -> centre
    else:                                                 # robot -> its contact point, (N, 1)
        u = np.zeros((n, 2))
        u[srows] = _nearest_points(op, pos, rows, starts) - pos[srows]
        cx, cy = u[:, 0:1], u[:, 1:2]
    return ((g[0] - c[0]) * cx + (g[1] - c[1]) * cy
            <= P.push_goal_margin_m * np.sqrt(cx * cx + cy * cy))
