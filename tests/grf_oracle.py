"""A plain loop-per-robot implementation of grf_controller_spec.md, kept as
the oracle for the vectorised controller.  Written for clarity, not speed:
every robot, sample, neighbour and point is visited in a Python loop, in the
order the spec describes."""
from __future__ import annotations

import math

import numpy as np


def cb(r, eps, eps0, r0, alpha, q1, q2):
    return (eps * (6.0 / (alpha - 6.0) * math.exp(alpha) * (1.0 - r / r0)
                   - alpha / (alpha - 6.0) * (r0 / r) ** 6)
            + q1 * q2 / (4.0 * math.pi * eps0 * r))


def ke(s, m):
    return 0.5 * s * m


def sat(v, bound):
    big = max(abs(v[0]), abs(v[1]))
    if big > bound:
        return (v[0] * bound / big, v[1] * bound / big)
    return (v[0], v[1])


def dist(a, b):
    return math.sqrt((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2)


def clockwise_of(sensing, i):
    p = sensing.positions[i]
    h = (math.cos(sensing.headings[i]), math.sin(sensing.headings[i]))
    left = right = 0
    for k in range(sensing.object_hit.shape[1]):
        if not sensing.object_hit[i, k]:
            continue
        o = sensing.object_points[i, k]
        c = h[0] * (o[1] - p[1]) - h[1] * (o[0] - p[0])
        if c > 1e-12:
            left += 1
        elif c < -1e-12:
            right += 1
    return right >= left


def energy(sensing, i, v, P):
    lam, dt, vmax, m, safe = P.sensing_radius_m, P.horizon_s, P.vmax_mps, P.mass, P.safezone_m
    p = sensing.positions[i]
    q = (p[0] + v[0] * dt, p[1] + v[1] * dt)
    speed2 = v[0] ** 2 + v[1] ** 2
    # obstacles
    u_obs = 0.0
    for k in range(sensing.obstacle_hit.shape[1]):
        if sensing.obstacle_hit[i, k]:
            r = dist(q, sensing.obstacle_points[i, k]) + 1e-9
            if r < safe:
                u_obs += cb(r, 0.04, 0.04, 0.8, 0.05, 1, 1)
    # neighbours
    def neighbours_term():
        u = 0.0
        vrel = [0.0, 0.0]
        M = m
        for j in range(sensing.n_robots):
            if not sensing.neighbours[i, j]:
                continue
            vj = sensing.neighbour_velocities[j]
            qj = (sensing.positions[j][0] + vj[0] * dt, sensing.positions[j][1] + vj[1] * dt)
            r = dist(q, qj) + 1e-9
            if r > lam:
                return 1000.0
            u += cb(r, 0.04, 0.04, 0.8, 0.65, 50, -1)
            if safe < r < lam:
                vrel[0] += vj[0] - v[0]
                vrel[1] += vj[1] - v[1]
                M += m
        vr = sat(vrel, vmax)
        return u + ke(vr[0] ** 2 + vr[1] ** 2 + 1e-9, M) + ke(vmax - speed2, M)
    # object
    def object_term():
        pts = [sensing.object_points[i, k] for k in range(sensing.object_hit.shape[1])
               if sensing.object_hit[i, k]]
        if len(pts) < 2:
            return 0.0
        g = sensing.goal
        rg = dist(q, g)
        left = right = 0
        for o in pts:
            if dist(q, o) <= lam and dist(o, g) < rg:
                c = (g[0] - q[0]) * (o[1] - q[1]) - (g[1] - q[1]) * (o[0] - q[0])
                if c >= -1e-12:
                    left += 1
                if c <= 1e-12:
                    right += 1
        if left == 0 or right == 0 or min(left / right, right / left) <= P.rho:
            pushing = False
        else:
            pushing = True
        cw = clockwise_of(sensing, i)
        u = 0.0
        grad = [0.0, 0.0]
        Mo = m
        for k in range(len(pts) - 1):
            a, b = pts[k], pts[k + 1]
            ra = dist(q, a) + 1e-9
            rb = dist(q, b) + 1e-9
            if ra >= lam or rb >= lam:
                return 1000.0
            if pushing:
                return cb(ra, 0.04, 0.04, 0.8, 0.2, 8e6, -1)
            u += cb(ra, 0.04, 0.04, 0.8, 0.2, 100, -1)
            d = (b[0] - a[0], b[1] - a[1]) if cw else (a[0] - b[0], a[1] - b[1])
            grad[0] += d[0] - v[0]
            grad[1] += d[1] - v[1]
            Mo += 0.01 * m
        gs = sat(grad, 1.0)
        return u + ke(gs[0] ** 2 + gs[1] ** 2 + 1e-9, Mo) + ke(vmax - speed2, Mo)
    return u_obs + object_term() + neighbours_term()


def choose(sensing, current, P, noise, uniform):
    """Chosen velocities of every robot, robot by robot, step by step."""
    out = []
    keep = int(P.keep_from * (P.n_proposals + 1))
    for i in range(sensing.n_robots):
        v0 = (float(current[i][0]), float(current[i][1]))
        chain = [v0]
        last, last_e = v0, energy(sensing, i, v0, P)
        for k in range(P.n_proposals):
            prop = sat((v0[0] + P.proposal_std_mps * noise[i, k, 0],
                        v0[1] + P.proposal_std_mps * noise[i, k, 1]), P.vmax_mps)
            e = energy(sensing, i, prop, P)
            dE = e - last_e
            if dE < 0 or uniform[i, k] < math.exp(min(-dE, 700.0)):
                last, last_e = prop, e
            chain.append(last)
        kept = chain[keep:]
        mean = (sum(c[0] for c in kept) / len(kept), sum(c[1] for c in kept) / len(kept))
        out.append(sat(mean, P.vmax_mps))
    return np.array(out)
