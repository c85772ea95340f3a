"""A plain loop-per-robot GRF controller, written from a reading of the
authors' C++ (rezeck/grf_transport, src/grf_colletive_transport.cpp: the
functions fof_Us, fof_Ut, fof_Ust, targetOcclusion, goCWise, orientation,
saturation, euclidean and metropolisHastings) with the constants of
grf_controller_spec.md.  It is the oracle of the vectorised controller and of
the compiled kernel, so it takes none of their shortcuts: every robot, sample,
neighbour and point is visited in a Python loop, in the C++ order, with the
C++ arithmetic (distances carry +1e-9, the C++ orientation value and its
tolerance, the occlusion rate with DBL_EPSILON, the ratio form of the
saturation, the acceptance test ``dE < 0 or u < exp(-dE)``).

Where the spec replaces a C++ detail, the spec is followed and said so:
* object and obstacle points are the sensed beam hits (the C++ keeps every
  beam, a miss at the full range, which its lambda filters then drop);
* the potentials' constants, the 1000 of a lost neighbour or object point,
  the circling mass 0.01 m per pair, the 60 proposals and keep index;
* the surface pairs are (o_k, o_k+1) for k = 0..n-2 (no wrap-around), and a
  pair with a point at lambda or beyond gives 1000 (spec step 3).

Options beyond the reference (saturation="euclidean", the push rules other
than "occlusion", circling_test="current", occlusion_tie="exact") are
written here from their descriptions in GRFParams.
"""
from __future__ import annotations

import math

import numpy as np

DBL_EPSILON = 2.220446049250313e-16


def cb(r, eps, eps0, r0, alpha, q1, q2):
    """coulombBuckinghamPotential, as the C++ writes it."""
    return (eps * ((6.0 / (alpha - 6.0)) * math.exp(alpha) * (1.0 - r / r0)
                   - (alpha / (alpha - 6.0)) * (r0 / r) ** 6)
            + (q1 * q2) / (4.0 * math.pi * eps0 * r))


def ke(s, m):
    return 0.5 * s * m


def euclidean(a, b):
    """The C++ euclidean(): every distance carries +1e-9."""
    dx = b[0] - a[0]
    dy = b[1] - a[1]
    return math.sqrt(dx * dx + dy * dy) + 1.0e-9


def saturation(v, norm, mode="linf"):
    """The C++ saturation(): the ratio r = |vy / vx| picks the axis that is
    scaled to the bound.  (At vx = 0 the C++ gives NaN for an oversize vy;
    here the x component is 0 then.)"""
    x, y = float(v[0]), float(v[1])
    if mode == "euclidean":
        n = math.sqrt(x * x + y * y)
        return (x * norm / n, y * norm / n) if n > norm else (x, y)
    if x == 0.0:
        return (0.0, y * norm / abs(y)) if abs(y) > norm else (x, y)
    r = abs(y / x)
    if r >= 1.0 and abs(y) > norm:
        return (x * norm / (r * abs(x)), y * norm / abs(y))
    if r < 1.0 and abs(x) > norm:
        return (x * norm / abs(x), y * norm * r / abs(y) if y != 0.0 else 0.0)
    return (x, y)


def orientation(p, q, r, tol):
    """0 collinear, 1 clockwise (r right of p -> q), 2 counter-clockwise."""
    val = (q[1] - p[1]) * (r[0] - q[0]) - (q[0] - p[0]) * (r[1] - q[1])
    if abs(val) <= tol:
        return 0
    return 1 if val > 0 else 2


def side_counts(p, q, points, lam, tol, closer_than_goal=None):
    cw = ccw = 0
    for o in points:
        if euclidean(p, o) >= lam:
            continue
        if closer_than_goal is not None and euclidean(p, closer_than_goal) < euclidean(o, closer_than_goal):
            continue
        w = orientation(p, q, o, tol)
        if w in (0, 1):
            cw += 1
        if w in (0, 2):
            ccw += 1
    return cw, ccw


def target_occlusion_pushes(p, goal, points, P):
    """targetOcclusion: True when the robot pushes (factor 5), False: circles (2.2)."""
    cw, ccw = side_counts(p, goal, points, P.sensing_radius_m, P.collinear_tol, closer_than_goal=goal)
    if cw == 0 or ccw == 0:
        return False
    if P.occlusion_tie == "cxx":
        rate = min(cw / (ccw + DBL_EPSILON), ccw / (cw + DBL_EPSILON)) + DBL_EPSILON
        return rate > P.rho
    return not min(cw / ccw, ccw / cw) <= P.rho


def go_cwise(p, theta, points, P):
    """goCWise: the front segment from p along theta, length lambda / 2."""
    lam = P.sensing_radius_m
    front = (p[0] + math.cos(theta) * lam * 0.5, p[1] + math.sin(theta) * lam * 0.5)
    cw, ccw = side_counts(p, front, points, lam, P.collinear_tol)
    return cw >= ccw


def push_allowed(sensing, i, q, points, P):
    """The push rules beyond the reference's occlusion test."""
    if P.push_rule == "occlusion":
        return True
    c, g = sensing.object_centre, sensing.goal
    if P.push_rule == "towards-goal":
        u = (c[0] - q[0], c[1] - q[1])
    else:                                   # robot -> its nearest sensed object point (from p)
        p = sensing.positions[i]
        best = None
        for o in points:
            d2 = (o[0] - p[0]) ** 2 + (o[1] - p[1]) ** 2
            if best is None or d2 < best[0]:
                best = (d2, o)
        u = (best[1][0] - p[0], best[1][1] - p[1])
    along = (g[0] - c[0]) * u[0] + (g[1] - c[1]) * u[1]
    return along > P.push_goal_margin_m * math.hypot(u[0], u[1])


def fof_us(sensing, i, q, P):
    """Obstacles: each sensed obstacle point within the safe zone of p'."""
    u = 0.0
    for k in range(sensing.obstacle_hit.shape[1]):
        if sensing.obstacle_hit[i, k]:
            r = euclidean(q, sensing.obstacle_points[i, k])
            if r < P.safezone_m:
                u += cb(r, 0.04, 0.04, 0.8, 0.05, 1.0, 1.0)
    return u


def fof_ust(sensing, i, q, v, P):
    """Neighbours, each predicted with its own velocity."""
    lam, dt, m, vmax = P.sensing_radius_m, P.horizon_s, P.mass, P.vmax_mps
    u = 0.0
    vrel = [0.0, 0.0]
    M = m
    for j in range(sensing.n_robots):
        if not sensing.neighbours[i, j]:
            continue
        vj = sensing.neighbour_velocities[j]
        pj = sensing.positions[j]
        nq = (pj[0] + vj[0] * dt, pj[1] + vj[1] * dt)
        r = euclidean(q, nq)
        if r > lam:
            return P.lost_energy
        u += cb(r, 0.04, 0.04, 0.8, 0.65, 50.0, -1.0)
        if r < lam and r > P.safezone_m:
            vrel[0] += vj[0] - v[0]
            vrel[1] += vj[1] - v[1]
            M += m
    vr = saturation(vrel, vmax, P.saturation)
    return u + ke(vr[0] * vr[0] + vr[1] * vr[1] + 1.0e-9, M) + ke(vmax - (v[0] * v[0] + v[1] * v[1]), M)


def fof_ut(sensing, i, q, v, points, P):
    """The object: push (attraction onto it) or circle (follow its surface).
    Returns (energy, pushing)."""
    lam, m, vmax = P.sensing_radius_m, P.mass, P.vmax_mps
    if len(points) < 2:
        return 0.0, False
    here = q if P.circling_test == "per-sample" else tuple(sensing.positions[i])
    pushing = target_occlusion_pushes(q, sensing.goal, points, P) and push_allowed(sensing, i, q, points, P)
    cwise = go_cwise(here, float(sensing.headings[i]), points, P)
    u = 0.0
    grad = [0.0, 0.0]
    Mo = m
    for k in range(len(points) - 1):
        a, b = points[k], points[k + 1]
        if euclidean(q, a) >= lam or euclidean(q, b) >= lam:
            return P.lost_energy, pushing
        if pushing:
            return cb(euclidean(q, a), 0.04, 0.04, 0.8, 0.2, 8e6, -1.0), True
        u += cb(euclidean(q, a), 0.04, 0.04, 0.8, 0.2, 100.0, -1.0)
        d = (b[0] - a[0], b[1] - a[1]) if cwise else (a[0] - b[0], a[1] - b[1])
        grad[0] += d[0] - v[0]
        grad[1] += d[1] - v[1]
        Mo += 0.01 * m
    gs = saturation(grad, P.grad_saturation, P.saturation)
    return u + ke(gs[0] * gs[0] + gs[1] * gs[1] + 1.0e-9, Mo) + ke(vmax - (v[0] * v[0] + v[1] * v[1]), Mo), False


def object_points(sensing, i):
    return [tuple(sensing.object_points[i, k]) for k in range(sensing.object_hit.shape[1])
            if sensing.object_hit[i, k]]


# ------------------------------------------------ the real-robot node (real.cpp)
# Written from a reading of src/real.cpp (read at commit 04ee916): fof_Us,
# fof_Ut, fof_Ust, targetOcclusion, goCWise, getObjectPoints,
# getObstaclesPoints, getSegmentIntersection, doIntersect, onSegment, with
# the constructor's constants (in GRFParams' paper-real profile).

def on_segment(p, q, r):
    return min(p[0], r[0]) <= q[0] <= max(p[0], r[0]) and min(p[1], r[1]) <= q[1] <= max(p[1], r[1])


def do_intersect(p1, q1, p2, q2, tol):
    o1, o2 = orientation(p1, q1, p2, tol), orientation(p1, q1, q2, tol)
    o3, o4 = orientation(p2, q2, p1, tol), orientation(p2, q2, q1, tol)
    if o1 != o2 and o3 != o4:
        return True
    return ((o1 == 0 and on_segment(p1, p2, q1)) or (o2 == 0 and on_segment(p1, q2, q1))
            or (o3 == 0 and on_segment(p2, p1, q2)) or (o4 == 0 and on_segment(p2, q1, q2)))


def segment_intersection(p1, q1, p2, q2, tol):
    """getSegmentIntersection: the crossing point of two segments, or None."""
    if not do_intersect(p1, q1, p2, q2, tol):
        return None
    a1, b1 = q1[1] - p1[1], p1[0] - q1[0]
    c1 = a1 * p1[0] + b1 * p1[1]
    a2, b2 = q2[1] - p2[1], p2[0] - q2[0]
    c2 = a2 * p2[0] + b2 * p2[1]
    det = a1 * b2 - a2 * b1
    if abs(det) < DBL_EPSILON:
        return None
    return ((b2 * c1 - b1 * c2) / det, (a1 * c2 - a2 * c1) / det)


def laser_points(p, theta, rng, res, segments, tol):
    """getObjectPoints / getObstaclesPoints: one point per beam (step 0, res,
    .. < 2 pi, accumulated as the C++ loop does), the closest crossing of the
    segments, or the beam's end when it crosses none."""
    out = []
    step = 0.0
    while step < 2.0 * math.pi:
        end = (p[0] + rng * math.cos(step + theta), p[1] + rng * math.sin(step + theta))
        best, best_d = end, rng
        for a, b in segments:
            o = segment_intersection(p, end, tuple(a), tuple(b), tol)
            if o is not None:
                d = euclidean(p, o)
                if d < best_d:
                    best, best_d = o, d
        out.append(best)
        step += res
    return out


def real_target_occlusion(p, goal, points, P):
    lam, tol = P.sensing_radius_m, P.collinear_tol
    to_goal = euclidean(p, goal)
    cw = ccw = 0
    for o in points:
        if euclidean(p, o) >= lam or to_goal < euclidean(o, goal):
            continue
        w = orientation(p, goal, o, tol)
        if w in (0, 1):
            cw += 1
        if w in (0, 2):
            ccw += 1
    if cw == 0 or ccw == 0:
        return 1.2
    if P.occlusion_tie == "cxx":
        rate = min(cw / (ccw + DBL_EPSILON), ccw / (cw + DBL_EPSILON)) + DBL_EPSILON
        return 5.0 if rate > P.rho else 2.2
    return 2.2 if min(cw / ccw, ccw / cw) <= P.rho else 5.0


def real_fof_us(sensing, i, q, P):
    pts = laser_points(q, float(sensing.headings[i]), P.sensing_radius_m, 0.2, sensing.obstacle_segments,
                       P.collinear_tol)
    u = 0.0
    for o in pts:
        d = euclidean(q, o)
        if d <= 0.5 * P.safezone_m:
            u += cb(d * 1.5, 0.04, 0.04, 0.8, 1.0, 16.0, 1.0)
    return u


def real_fof_ut(sensing, i, q, v, P):
    """Returns (energy, pushing)."""
    lam, m, vmax = P.sensing_radius_m, P.mass, P.vmax_mps
    theta = float(sensing.headings[i])
    objs = laser_points(q, theta, lam, 0.1, sensing.object_segments, P.collinear_tol)
    factor = real_target_occlusion(q, tuple(sensing.goal), objs, P)
    cwise = go_cwise(q, theta, objs, P)
    u = 0.0
    grad = [0.0, 0.0]
    mo = 0.0
    n = len(objs)
    for k in range(n):
        a, b = objs[k], objs[(k + 1) % n]
        if euclidean(q, a) >= lam:
            continue
        if factor >= 5:
            return u + cb(euclidean(q, a) * factor, 0.04, 0.04, 0.8, 1.0, -8000000.0, 1.0), True
        u += cb(euclidean(q, a) * factor * 1.8, 0.04, 0.04, 0.8, 1.0, -64.0, 1.0)
        if euclidean(q, b) >= lam:
            continue
        d = (b[0] - a[0], b[1] - a[1]) if cwise else (a[0] - b[0], a[1] - b[1])
        grad[0] += d[0] - v[0]
        grad[1] += d[1] - v[1]
        mo += 18.8 * m
    gs = saturation(grad, 1.0, P.saturation)
    speed = gs[0] * gs[0] + gs[1] * gs[1] + 1.0e-9
    return u + (ke(speed, mo) + ke(mo, vmax - (v[0] * v[0] + v[1] * v[1]))), factor >= 5


def real_fof_ust(sensing, i, q, v, P):
    lam, dt, m, vmax = P.sensing_radius_m, P.horizon_s, P.mass, P.vmax_mps
    u = 0.0
    vrel = [0.0, 0.0]
    M = m
    for j in range(sensing.n_robots):
        if not sensing.neighbours[i, j]:
            continue
        vj = sensing.neighbour_velocities[j]
        pj = sensing.positions[j]
        d = euclidean(q, (pj[0] + vj[0] * dt, pj[1] + vj[1] * dt))
        I = 1.0                          # one robot type
        if I < 0 and d > P.safezone_m:
            continue
        if I > 0 and d > lam:
            return 10000.0
        u += cb(d * 1.1, 0.04, 0.04, 0.8, 1.0, 16.0 * I, -1.0)
        if I > 0 and d < lam and d > P.safezone_m:
            vrel[0] += vj[0] - v[0]
            vrel[1] += vj[1] - v[1]
            M += m
    vr = saturation(vrel, 1.0, P.saturation)
    speed = vr[0] * vr[0] + vr[1] * vr[1] + 1.0e-9
    return u + (ke(speed, M) + ke(M, vmax - (v[0] * v[0] + v[1] * v[1])))


def real_energy_and_push(sensing, i, v, P):
    p = sensing.positions[i]
    q = (p[0] + v[0] * P.horizon_s, p[1] + v[1] * P.horizon_s)
    u_t, pushing = real_fof_ut(sensing, i, q, v, P)
    return real_fof_us(sensing, i, q, P) + u_t + real_fof_ust(sensing, i, q, v, P), pushing


def energy_and_push(sensing, i, v, P):
    if getattr(P, "profile", "paper-sim") == "paper-real":
        return real_energy_and_push(sensing, i, v, P)
    p = sensing.positions[i]
    q = (p[0] + v[0] * P.horizon_s, p[1] + v[1] * P.horizon_s)   # fof_*: the robot moved first
    u_t, pushing = fof_ut(sensing, i, q, v, object_points(sensing, i), P)
    return fof_us(sensing, i, q, P) + u_t + fof_ust(sensing, i, q, v, P), pushing


def energy(sensing, i, v, P):
    return energy_and_push(sensing, i, v, P)[0]


def chain(sensing, i, v0, P, noise, uniform):
    """metropolisHastings for robot i: the chain's velocities and energies."""
    vs = [v0]
    es = [energy(sensing, i, v0, P)]
    for k in range(P.n_proposals):
        prop = saturation((v0[0] + P.proposal_std_mps * noise[i, k, 0],
                           v0[1] + P.proposal_std_mps * noise[i, k, 1]), P.vmax_mps, P.saturation)
        e = energy(sensing, i, prop, P)
        dE = e - es[-1]
        if dE < 0.0 or uniform[i, k] < math.exp(-dE / P.temperature):
            vs.append(prop)
            es.append(e)
        else:
            vs.append(vs[-1])
            es.append(es[-1])
    return vs, es


def choose(sensing, current, P, noise, uniform, with_energy=False, robots=None):
    """Chosen velocities of every robot (or of the listed ``robots``), robot
    by robot, step by step."""
    out, last_e = [], []
    for i in (range(sensing.n_robots) if robots is None else robots):
        v0 = (float(current[i][0]), float(current[i][1]))
        vs, es = chain(sensing, i, v0, P, noise, uniform)
        kept = vs[int(P.keep_from * len(vs)):]          # burnin = (int)(0.6 * chain size)
        mean = (sum(c[0] for c in kept) / len(kept), sum(c[1] for c in kept) / len(kept))
        out.append(saturation(mean, P.vmax_mps, P.saturation))
        last_e.append(es[-1])
    return (np.array(out), np.array(last_e)) if with_energy else np.array(out)
