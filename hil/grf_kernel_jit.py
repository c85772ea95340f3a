"""The numba kernels behind :mod:`hil.grf_kernel` (imported there at first
use, so processes that never run the controller do not import numba).
Serial loops per robot, ``cache=True``, no fastmath, numpy's division
semantics (``error_model="numpy"``).

One controller tick is the same for both profiles: per robot, the samples
(:func:`_proposals`), their energies, the Metropolis-Hastings scan and the
output (:func:`_mh_output`).  Only the energy differs: :func:`_energies_sim`
(the authors' simulation, ``grf_controller.energies``) and
:func:`_energies_real` (real.cpp, ``grf_controller.energies_real``); the two
entry kernels are that driver with one energy each (a numba function taking
the energy as an argument could not be cached).  Parameters come as one
record of ``grf_kernel.PARAMS_DTYPE``."""
import numba
import numpy as np

from .grf_kernel_codes import (CIRCLE_PER_SAMPLE, PUSH_OCCLUSION, PUSH_TOWARDS_GOAL, PUSH_TOWARDS_GOAL_CONTACT,
                         SAT_LINF, TIE_CXX)

_jit = numba.njit(cache=True, error_model="numpy", nogil=True)

@_jit
def sense_kernel(pos, dirs, segs, n_obj, radius, obj_pts, obj_hit, obs_pts, obs_hit, nb):
    """Beams (closest hit per beam, object and obstacle kept apart) and
    neighbours with line of sight; fills the output arrays."""
    _sense(pos, dirs, segs, n_obj, radius, obj_pts, obj_hit, obs_pts, obs_hit, nb)


@_jit
def _sense(pos, dirs, segs, n_obj, radius, obj_pts, obj_hit, obs_pts, obs_hit, nb):
    """The body of :func:`sense_kernel` (also run by :func:`tick_kernel`).
    Over 80 lines: one loop nest per robot, kept whole so that its order of
    operations reads against mocap_emulation's."""
    n, n_beams = dirs.shape[0], dirs.shape[1]
    m_all = segs.shape[0]
    inf = np.inf
    near = np.empty(m_all, np.int64)
    for i in range(n):
        ox, oy = pos[i, 0], pos[i, 1]
        # Only segments within the beams' reach can be hit: skipping the
        # others changes no result (the scan keeps ascending m).  The margin
        # bounds the rounding of t for a near-parallel beam (|denom| > 1e-12):
        # |dt| <~ 4.4e-4 |e| (|w| + t), taken twice over.
        n_near = 0
        for m in range(m_all):
            ax, ay = segs[m, 0, 0], segs[m, 0, 1]
            ex, ey = segs[m, 1, 0] - ax, segs[m, 1, 1] - ay
            wx, wy = ox - ax, oy - ay
            ee = ex * ex + ey * ey
            f = (wx * ex + wy * ey) / ee if ee > 0.0 else 0.0
            f = min(1.0, max(0.0, f))
            cx, cy = wx - f * ex, wy - f * ey
            le = np.sqrt(ee)
            reach = radius + 1e-3 + 1e-3 * le * (np.sqrt(wx * wx + wy * wy) + radius)
            if not cx * cx + cy * cy > reach * reach:
                near[n_near] = m
                n_near += 1
        for b in range(n_beams):
            dx, dy = dirs[i, b, 0], dirs[i, b, 1]
            t_obj, t_obs = inf, inf
            for q in range(n_near):
                m = near[q]
                ax, ay = segs[m, 0, 0], segs[m, 0, 1]
                ex, ey = segs[m, 1, 0] - ax, segs[m, 1, 1] - ay
                wx, wy = ax - ox, ay - oy
                denom = dx * ey - dy * ex
                t = (wx * ey - wy * ex) / denom
                if not (abs(denom) > 1e-12 and t >= 0.0 and t <= radius):
                    continue
                sp = (wx * dy - wy * dx) / denom
                if sp >= 0.0 and sp <= 1.0:
                    if m < n_obj:
                        if t < t_obj:
                            t_obj = t
                    elif t < t_obs:
                        t_obs = t
            if t_obj < inf:
                obj_hit[i, b] = True
                obj_pts[i, b, 0] = ox + dx * t_obj
                obj_pts[i, b, 1] = oy + dy * t_obj
            else:
                obj_hit[i, b] = False
                obj_pts[i, b, 0] = np.nan
                obj_pts[i, b, 1] = np.nan
            if t_obs < inf:
                obs_hit[i, b] = True
                obs_pts[i, b, 0] = ox + dx * t_obs
                obs_pts[i, b, 1] = oy + dy * t_obs
            else:
                obs_hit[i, b] = False
                obs_pts[i, b, 0] = np.nan
                obs_pts[i, b, 1] = np.nan
    for i in range(n):
        nb[i, i] = False
        px, py = pos[i, 0], pos[i, 1]
        for j in range(i + 1, n):
            qx, qy = pos[j, 0], pos[j, 1]
            ddx, ddy = qx - px, qy - py
            vis = np.sqrt(ddx * ddx + ddy * ddy) + 1e-9 <= radius
            if vis:
                for m in range(m_all):
                    ax, ay = segs[m, 0, 0], segs[m, 0, 1]
                    bx, by = segs[m, 1, 0], segs[m, 1, 1]
                    d1 = (bx - ax) * (py - ay) - (by - ay) * (px - ax)
                    d2 = (bx - ax) * (qy - ay) - (by - ay) * (qx - ax)
                    d3 = (qx - px) * (ay - py) - (qy - py) * (ax - px)
                    d4 = (qx - px) * (by - py) - (qy - py) * (bx - px)
                    if d1 == 0.0 and d2 == 0.0:
                        crosses = (min(ax, bx) <= max(px, qx) and max(ax, bx) >= min(px, qx)
                                   and min(ay, by) <= max(py, qy) and max(ay, by) >= min(py, qy))
                    else:
                        crosses = d1 * d2 <= 0.0 and d3 * d4 <= 0.0
                    if crosses:
                        vis = False
                        break
            nb[i, j] = vis
            nb[j, i] = vis


@_jit
def _cb(r, c):
    """Coulomb-Buckingham from its folded constants c = (c1, r0, c2, c3), as
    the numpy reference folds them: c1 (1 - r/r0) - c2 (r0/r)^6 + c3 / r."""
    x = c[1] / r
    x2 = x * x
    return c[0] * (1.0 - r / c[1]) - c[2] * (x2 * x2 * x2) + c[3] / r


@_jit
def _saturate(x, y, bound, mode):
    if mode == SAT_LINF:
        nrm = max(abs(x), abs(y))
    else:
        nrm = np.sqrt(x * x + y * y)
    scale = bound / max(nrm, bound)
    return x * scale, y * scale


@_jit
def _occlusion_pushes(cw, ccw, tie, rho, eps):
    """The push/circle decision from the two side counts (both profiles):
    TIE_CXX as the C++ (``rate = min(cw/(ccw+eps), ccw/(cw+eps)) + eps``,
    push when ``rate > rho``), TIE_EXACT with ties circling."""
    if tie == TIE_CXX:
        rate = min(cw / (ccw + eps), ccw / (cw + eps)) + eps
        return cw > 0.0 and ccw > 0.0 and rate > rho
    rate = min(cw / ccw, ccw / cw)
    return cw > 0.0 and ccw > 0.0 and not rate <= rho


@_jit
def _proposals(i, current, noise, p, sx, sy):
    """Robot i's samples: the chain start, then the proposals around it,
    saturated (``grf_controller.proposals``)."""
    sx[0], sy[0] = current[i, 0], current[i, 1]
    for k in range(noise.shape[1]):
        sx[k + 1], sy[k + 1] = _saturate(current[i, 0] + p.std * noise[i, k, 0],
                                         current[i, 1] + p.std * noise[i, k, 1], p.vmax, p.sat_mode)


@_jit
def _mh_output(i, u, sx, sy, threshold, keep, push_out, idx, out, vmax, sat_mode):
    """Robot i's Metropolis-Hastings scan over its sample energies u (accept
    when dE < -T log u, the threshold row holding -T log u) and its output:
    the saturated mean of the kept chain, the chain's push fraction and the
    energy of the last kept sample (both profiles share it)."""
    n_s = u.shape[0]
    cur = 0
    cur_e = u[0]
    idx[0] = 0
    for k in range(1, n_s):
        if u[k] < cur_e + threshold[i, k - 1]:
            cur = k
            cur_e = u[k]
        idx[k] = cur
    mx, my, pc = 0.0, 0.0, 0
    for k in range(keep, n_s):
        mx += sx[idx[k]]
        my += sy[idx[k]]
        if push_out[i, idx[k]]:
            pc += 1
    n_kept = n_s - keep
    out[i, 0], out[i, 1] = _saturate(mx / n_kept, my / n_kept, vmax, sat_mode)
    out[i, 2] = pc / n_kept
    out[i, 3] = u[idx[n_s - 1]]


@_jit
def _sees_object(obj_hit, i):
    """At least 2 object points sensed (``Decision.sees_object``)."""
    cnt = 0
    for b in range(obj_hit.shape[1]):
        if obj_hit[i, b]:
            cnt += 1
    return cnt >= 2


@_jit
def _energies_sim(i, pos, dirs, obj_pts, obj_hit, obs_pts, obs_hit, nb, nb_vel, goal, centre, p,
                  sx, sy, ws, nbl, opx, opy, u, push_out):
    """Energies u of robot i's samples (sx, sy) under the simulation rules
    (``grf_controller.energies``; obstacle, object and neighbour terms added
    in its order) and whether each pushes (push_out[i]).  ws: (11, S)
    scratch rows, nbl (N,), opx / opy (B,) scratch.  Over 80 lines: the
    three terms in one pass, in the reference's order of sums (split, the
    order would have to be carried across calls)."""
    n = pos.shape[0]
    n_beams = obj_hit.shape[1]
    n_s = sx.shape[0]
    lam, dt, safe, vmax, mass, tol = p.lam, p.dt, p.safe, p.vmax, p.mass, p.tol
    g0, g1 = goal[0], goal[1]
    c0, c1 = centre[0], centre[1]
    cos_h, sin_h = dirs[i, 0, 0], dirs[i, 0, 1]     # beam 0 points along the heading
    px, py, keep_speed = ws[0], ws[1], ws[2]
    nb_u, nb_cnt, nb_sx, nb_sy, nb_lost = ws[3], ws[4], ws[5], ws[6], ws[7]
    og_k, fval0_k, near0_k = ws[8], ws[9], ws[10]
    x0, y0 = pos[i, 0], pos[i, 1]
    for s in range(n_s):
        px[s] = x0 + sx[s] * dt
        py[s] = y0 + sy[s] * dt
        keep_speed[s] = vmax - (sx[s] * sx[s] + sy[s] * sy[s])
        u[s] = 0.0
    # --- obstacles within the safe zone of p'
    for b in range(n_beams):
        if not obs_hit[i, b]:
            continue
        ox, oy = obs_pts[i, b, 0], obs_pts[i, b, 1]
        d0x, d0y = ox - x0, oy - y0
        if not d0x * d0x + d0y * d0y < p.reach2:
            continue
        for s in range(n_s):
            dx, dy = px[s] - ox, py[s] - oy
            r = np.sqrt(dx * dx + dy * dy) + 1e-9
            if r < safe:
                u[s] += _cb(r, p.cb_obs)
    # --- object: push or circle
    cnt = 0
    for b in range(n_beams):
        if obj_hit[i, b]:
            opx[cnt] = obj_pts[i, b, 0]
            opy[cnt] = obj_pts[i, b, 1]
            cnt += 1
    if cnt >= 2:
        pairs = float(cnt - 1)
        span_x, span_y = opx[cnt - 1] - opx[0], opy[cnt - 1] - opy[0]
        mo = mass + 0.01 * mass * pairs
        ogx0, ogy0 = 0.0, 0.0
        if p.push_rule == PUSH_TOWARDS_GOAL_CONTACT:
            best = 0
            best_d2 = np.inf
            for k in range(cnt):
                dx, dy = opx[k] - x0, opy[k] - y0
                d2 = dx * dx + dy * dy
                if d2 < best_d2:
                    best_d2 = d2
                    best = k
            ogx0, ogy0 = opx[best] - x0, opy[best] - y0
        fx0 = x0 + cos_h * lam * 0.5
        fy0 = y0 + sin_h * lam * 0.5
        # per point, the same for every sample: its distance to the goal and
        # (circling_test "current") its side of the front segment from p
        for k in range(cnt):
            ox, oy = opx[k], opy[k]
            ogx, ogy = g0 - ox, g1 - oy
            og_k[k] = np.sqrt(ogx * ogx + ogy * ogy) + 1e-9
            d0x, d0y = x0 - ox, y0 - oy
            near0_k[k] = 1.0 if np.sqrt(d0x * d0x + d0y * d0y) + 1e-9 < lam else 0.0
            fval0_k[k] = (fy0 - y0) * (ox - fx0) - (fx0 - x0) * (oy - fy0)
        per_sample = p.circ_test == CIRCLE_PER_SAMPLE
        for s in range(n_s):
            qx, qy = px[s], py[s]
            gx, gy = g0 - qx, g1 - qy
            rg = np.sqrt(gx * gx + gy * gy) + 1e-9
            fx = qx + cos_h * lam * 0.5
            fy = qy + sin_h * lam * 0.5
            cw, ccw, fcw, fccw = 0.0, 0.0, 0.0, 0.0
            far = False
            cb_sum = 0.0
            r_first, r_second = 0.0, 0.0
            for k in range(cnt):
                ox, oy = opx[k], opy[k]
                dx, dy = qx - ox, qy - oy
                r = np.sqrt(dx * dx + dy * dy) + 1e-9
                if k == 0:
                    r_first = r
                elif k == 1:
                    r_second = r
                near = r < lam
                if near and not rg < og_k[k]:
                    val = (g1 - qy) * (ox - g0) - (g0 - qx) * (oy - g1)
                    if val >= -tol:
                        cw += 1.0
                    if val <= tol:
                        ccw += 1.0
                if r >= lam:
                    far = True
                if k < cnt - 1:
                    cb_sum += _cb(r, p.cb_circ)
                if per_sample:
                    if near:
                        fval = (fy - qy) * (ox - fx) - (fx - qx) * (oy - fy)
                        if fval >= -tol:
                            fcw += 1.0
                        if fval <= tol:
                            fccw += 1.0
                elif near0_k[k] > 0.0:
                    if fval0_k[k] >= -tol:
                        fcw += 1.0
                    if fval0_k[k] <= tol:
                        fccw += 1.0
            push = _occlusion_pushes(cw, ccw, p.tie, p.rho, p.eps)
            if push and p.push_rule != PUSH_OCCLUSION:
                if p.push_rule == PUSH_TOWARDS_GOAL:
                    cx, cy = c0 - qx, c1 - qy
                else:
                    cx, cy = ogx0, ogy0
                if (g0 - c0) * cx + (g1 - c1) * cy <= p.margin * np.sqrt(cx * cx + cy * cy):
                    push = False
            push_out[i, s] = push
            if push:
                if r_first >= lam or r_second >= lam:
                    u_obj = p.lost_e
                else:
                    u_obj = _cb(r_first, p.cb_push)
            elif far:
                u_obj = p.lost_e
            else:
                if fcw >= fccw:
                    ex, ey = span_x, span_y
                else:
                    ex, ey = -span_x, -span_y
                gdx, gdy = _saturate(ex - pairs * sx[s], ey - pairs * sy[s], p.grad_sat, p.sat_mode)
                u_obj = (cb_sum + 0.5 * (gdx * gdx + gdy * gdy + 1e-9) * mo) + 0.5 * keep_speed[s] * mo
            u[s] = u[s] + u_obj
    else:
        for s in range(n_s):
            push_out[i, s] = False
    # --- neighbours (cohesion and velocity consensus), j ascending
    n_nb = 0
    for j in range(n):
        if nb[i, j]:
            nbl[n_nb] = j
            n_nb += 1
    for s in range(n_s):
        nb_u[s] = 0.0
        nb_lost[s] = 0.0
        nb_cnt[s] = 0.0
        nb_sx[s] = 0.0
        nb_sy[s] = 0.0
    for t in range(n_nb):
        j = nbl[t]
        vjx, vjy = nb_vel[j, 0], nb_vel[j, 1]
        qjx = pos[j, 0] + vjx * dt
        qjy = pos[j, 1] + vjy * dt
        for s in range(n_s):
            dx, dy = px[s] - qjx, py[s] - qjy
            r = np.sqrt(dx * dx + dy * dy) + 1e-9
            if r > lam:
                nb_lost[s] = 1.0
            nb_u[s] += _cb(r, p.cb_nb)
            mid = r > safe and r < lam
            nb_cnt[s] += 1.0 if mid else 0.0
            nb_sx[s] += vjx if mid else 0.0
            nb_sy[s] += vjy if mid else 0.0
    for s in range(n_s):
        if nb_lost[s] > 0.0:
            u_nb = p.lost_e
        else:
            vrx, vry = _saturate(nb_sx[s] - nb_cnt[s] * sx[s], nb_sy[s] - nb_cnt[s] * sy[s], vmax, p.sat_mode)
            m_g = mass + mass * nb_cnt[s]
            u_nb = nb_u[s] + 0.5 * (vrx * vrx + vry * vry + 1e-9) * m_g + 0.5 * keep_speed[s] * m_g
        u[s] = u[s] + u_nb


@_jit
def choose_kernel(pos, dirs, obj_pts, obj_hit, obs_pts, obs_hit, nb, nb_vel, goal, centre,
                  current, noise, threshold, prm, u_out, push_out, out):
    """One tick of the simulation profile, robot by robot: samples, their
    energies (:func:`_energies_sim`), the Metropolis-Hastings scan and the
    output.  prm: one record of ``grf_kernel.PARAMS_DTYPE``.  Fills u_out,
    push_out (N, K+1) and out (N, 5): chosen vx, vy, share of pushing
    samples in the kept chain, energy of the chain's last state, 1 where the
    robot senses >= 2 object points."""
    _choose_sim(pos, dirs, obj_pts, obj_hit, obs_pts, obs_hit, nb, nb_vel, goal, centre,
                current, noise, threshold, prm, u_out, push_out, out)


@_jit
def tick_kernel(pos, dirs, segs, n_obj, pts, hits, nb, nb_vel, goal, centre, current, noise, threshold, prm,
                u_out, push_out, out):
    """The sensing (:func:`sense_kernel`; pts / hits: object [0] and
    obstacle [1] points and hits) and the simulation profile's tick
    (:func:`choose_kernel`) in one call: what one control tick computes,
    without a second dispatch and the Python between them."""
    _sense(pos, dirs, segs, n_obj, prm[0].lam, pts[0], hits[0], pts[1], hits[1], nb)
    _choose_sim(pos, dirs, pts[0], hits[0], pts[1], hits[1], nb, nb_vel, goal, centre,
                current, noise, threshold, prm, u_out, push_out, out)


@_jit
def _choose_sim(pos, dirs, obj_pts, obj_hit, obs_pts, obs_hit, nb, nb_vel, goal, centre,
                current, noise, threshold, prm, u_out, push_out, out):
    """The body of :func:`choose_kernel`."""
    p = prm[0]
    n = pos.shape[0]
    n_s = noise.shape[1] + 1
    sx = np.empty(n_s)
    sy = np.empty(n_s)
    u = np.empty(n_s)
    ws = np.empty((11, max(n_s, obj_hit.shape[1])))
    nbl = np.empty(n, np.int64)
    opx = np.empty(obj_hit.shape[1])
    opy = np.empty(obj_hit.shape[1])
    idx = np.empty(n_s, np.int64)
    for i in range(n):
        _proposals(i, current, noise, p, sx, sy)
        _energies_sim(i, pos, dirs, obj_pts, obj_hit, obs_pts, obs_hit, nb, nb_vel, goal, centre, p,
                      sx, sy, ws, nbl, opx, opy, u, push_out)
        for s in range(n_s):
            u_out[i, s] = u[s]
        _mh_output(i, u, sx, sy, threshold, p.keep, push_out, idx, out, p.vmax, p.sat_mode)
        out[i, 4] = 1.0 if _sees_object(obj_hit, i) else 0.0

@_jit
def _cast(ox, oy, dx, dy, segs, lo, hi, radius):
    """Closest hit (t along the unit beam) of one beam on segs[lo:hi], inf
    when it misses; the arithmetic of sense_kernel and of mocap_emulation."""
    best = np.inf
    for m in range(lo, hi):
        ax, ay = segs[m, 0, 0], segs[m, 0, 1]
        ex, ey = segs[m, 1, 0] - ax, segs[m, 1, 1] - ay
        wx, wy = ax - ox, ay - oy
        denom = dx * ey - dy * ex
        t = (wx * ey - wy * ex) / denom
        sp = (wx * dy - wy * dx) / denom
        if abs(denom) > 1e-12 and t >= 0.0 and t <= radius and sp >= 0.0 and sp <= 1.0:
            if t < best:
                best = t
    return best


@_jit
def _energies_real(i, pos, obj_dirs, obs_dirs, obj_segs, obs_segs, nb, nb_vel, goal, p, sx, sy,
                   opx, opy, rr, inr, u, push_out):
    """Energies u of robot i's samples under real.cpp's rules (fof_Us +
    fof_Ut + fof_Ust, ``grf_controller.energies_real``): beams cast again
    from every sample's p', sums in the C++ order; push_out[i] as there.
    Over 80 lines: real.cpp's three terms per sample in one pass, as there."""
    n = pos.shape[0]
    n_ob = obj_dirs.shape[1]
    n_os = obs_dirs.shape[1]
    n_obj_seg = obj_segs.shape[0]
    n_obs_seg = obs_segs.shape[0]
    lam, dt, safe, vmax, mass, tol = p.lam, p.dt, p.safe, p.vmax, p.mass, p.tol
    f_push = p.f_push
    g0, g1 = goal[0], goal[1]
    cos_h, sin_h = obj_dirs[i, 0, 0], obj_dirs[i, 0, 1]     # beam 0 points along the heading
    x0, y0 = pos[i, 0], pos[i, 1]
    for s in range(sx.shape[0]):
        vx, vy = sx[s], sy[s]
        qx = x0 + vx * dt
        qy = y0 + vy * dt
        keep_speed = vmax - (vx * vx + vy * vy)
        # --- fof_Us: 32 beams from p'
        us = 0.0
        if n_obs_seg > 0:
            for b in range(n_os):
                dx, dy = obs_dirs[i, b, 0], obs_dirs[i, b, 1]
                t = _cast(qx, qy, dx, dy, obs_segs, 0, n_obs_seg, lam)
                if t < np.inf:
                    ddx = (qx + dx * t) - qx
                    ddy = (qy + dy * t) - qy
                    r = np.sqrt(ddx * ddx + ddy * ddy) + 1e-9
                    if r <= 0.5 * safe:
                        us += _cb(r * p.obs_scale, p.cb_obs)
        # --- fof_Ut: 63 beams from p'
        ut = 0.0
        push = False
        if n_obj_seg > 0:
            fx = qx + cos_h * lam * 0.5
            fy = qy + sin_h * lam * 0.5
            gx, gy = g0 - qx, g1 - qy
            rg = np.sqrt(gx * gx + gy * gy) + 1e-9
            cw, ccw, fcw, fccw = 0.0, 0.0, 0.0, 0.0
            first = -1
            for b in range(n_ob):
                dx, dy = obj_dirs[i, b, 0], obj_dirs[i, b, 1]
                t = _cast(qx, qy, dx, dy, obj_segs, 0, n_obj_seg, lam)
                inr[b] = False
                if t < np.inf:
                    ox = qx + dx * t
                    oy = qy + dy * t
                    opx[b], opy[b] = ox, oy
                    ddx, ddy = ox - qx, oy - qy
                    r = np.sqrt(ddx * ddx + ddy * ddy) + 1e-9
                    rr[b] = r
                    if r < lam:
                        inr[b] = True
                        if first < 0:
                            first = b
                        ogx, ogy = g0 - ox, g1 - oy
                        og = np.sqrt(ogx * ogx + ogy * ogy) + 1e-9
                        if not rg < og:
                            val = (g1 - qy) * (ox - g0) - (g0 - qx) * (oy - g1)
                            if val >= -tol:
                                cw += 1.0
                            if val <= tol:
                                ccw += 1.0
                        fval = (fy - qy) * (ox - fx) - (fx - qx) * (oy - fy)
                        if fval >= -tol:
                            fcw += 1.0
                        if fval <= tol:
                            fccw += 1.0
            pushes = _occlusion_pushes(cw, ccw, p.tie, p.rho, p.eps)
            if cw == 0.0 or ccw == 0.0:
                factor = p.f_side
            elif pushes:
                factor = f_push
            else:
                factor = p.f_circ
            push = factor >= f_push
            if push:
                ut = _cb(rr[first] * factor, p.cb_push)
            else:
                cwise = fcw >= fccw
                gdx, gdy, mo = 0.0, 0.0, 0.0
                for b in range(n_ob):
                    if not inr[b]:
                        continue
                    ut += _cb(rr[b] * factor * p.circ_scale, p.cb_circ)
                    c = (b + 1) % n_ob
                    if not inr[c]:
                        continue
                    if cwise:
                        dvx, dvy = opx[c] - opx[b], opy[c] - opy[b]
                    else:
                        dvx, dvy = opx[b] - opx[c], opy[b] - opy[c]
                    gdx = gdx + (dvx - vx)
                    gdy = gdy + (dvy - vy)
                    mo = mo + p.mass_pair * mass
                gdx, gdy = _saturate(gdx, gdy, p.grad_sat, p.sat_mode)
                ut = ut + (0.5 * (gdx * gdx + gdy * gdy + 1e-9) * mo + 0.5 * mo * keep_speed)
        push_out[i, s] = push
        # --- fof_Ust, neighbours ascending
        ust = 0.0
        lost = False
        vrx, vry, mg = 0.0, 0.0, mass
        for j in range(n):
            if not nb[i, j]:
                continue
            njx = pos[j, 0] + nb_vel[j, 0] * dt
            njy = pos[j, 1] + nb_vel[j, 1] * dt
            ddx, ddy = njx - qx, njy - qy
            r = np.sqrt(ddx * ddx + ddy * ddy) + 1e-9
            if r > lam:
                lost = True
            ust += _cb(r * p.nb_scale, p.cb_nb)
            if r < lam and r > safe:
                vrx = vrx + (nb_vel[j, 0] - vx)
                vry = vry + (nb_vel[j, 1] - vy)
                mg = mg + mass
        if lost:
            ust = p.lost_e
        else:
            vrx, vry = _saturate(vrx, vry, p.nb_sat, p.sat_mode)
            ust = ust + (0.5 * (vrx * vrx + vry * vry + 1e-9) * mg + 0.5 * mg * keep_speed)
        u[s] = us + ut + ust


@_jit
def choose_kernel_real(pos, obj_dirs, obs_dirs, obj_segs, obs_segs, obj_hit, nb, nb_vel, goal,
                       current, noise, threshold, prm, u_out, push_out, out):
    """One tick of the ``paper-real`` profile: the driver of
    :func:`choose_kernel` with :func:`_energies_real`.  out (N, 5) as there
    (sees-object from the sensed object_hit, as the simulation profile)."""
    p = prm[0]
    n = pos.shape[0]
    n_ob = obj_dirs.shape[1]
    n_s = noise.shape[1] + 1
    sx = np.empty(n_s)
    sy = np.empty(n_s)
    u = np.empty(n_s)
    opx = np.empty(n_ob)
    opy = np.empty(n_ob)
    rr = np.empty(n_ob)
    inr = np.empty(n_ob, np.bool_)
    idx = np.empty(n_s, np.int64)
    for i in range(n):
        _proposals(i, current, noise, p, sx, sy)
        _energies_real(i, pos, obj_dirs, obs_dirs, obj_segs, obs_segs, nb, nb_vel, goal, p, sx, sy,
                       opx, opy, rr, inr, u, push_out)
        for s in range(n_s):
            u_out[i, s] = u[s]
        _mh_output(i, u, sx, sy, threshold, p.keep, push_out, idx, out, p.vmax, p.sat_mode)
        out[i, 4] = 1.0 if _sees_object(obj_hit, i) else 0.0
