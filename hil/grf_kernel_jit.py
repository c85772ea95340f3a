"""The numba kernels behind :mod:`hil.grf_kernel` (imported there at first
use, so processes that never run the controller do not import numba).
Serial loops per robot, ``cache=True``, no fastmath, numpy's division
semantics (``error_model="numpy"``)."""
import numba
import numpy as np

from .grf_kernel import (CIRCLE_PER_SAMPLE, PUSH_OCCLUSION, PUSH_TOWARDS_GOAL, PUSH_TOWARDS_GOAL_CONTACT,
                         SAT_LINF, TIE_CXX)

_jit = numba.njit(cache=True, error_model="numpy", nogil=True)

@_jit
def sense_kernel(pos, dirs, segs, n_obj, radius, obj_pts, obj_hit, obs_pts, obs_hit, nb):
    """Beams (closest hit per beam, object and obstacle kept apart) and
    neighbours with line of sight; fills the output arrays."""
    n, n_beams = dirs.shape[0], dirs.shape[1]
    m_all = segs.shape[0]
    inf = np.inf
    for i in range(n):
        ox, oy = pos[i, 0], pos[i, 1]
        for b in range(n_beams):
            dx, dy = dirs[i, b, 0], dirs[i, b, 1]
            t_obj, t_obs = inf, inf
            for m in range(m_all):
                ax, ay = segs[m, 0, 0], segs[m, 0, 1]
                ex, ey = segs[m, 1, 0] - ax, segs[m, 1, 1] - ay
                wx, wy = ax - ox, ay - oy
                denom = dx * ey - dy * ex
                t = (wx * ey - wy * ex) / denom
                sp = (wx * dy - wy * dx) / denom
                if abs(denom) > 1e-12 and t >= 0.0 and t <= radius and sp >= 0.0 and sp <= 1.0:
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
def _cb(r, c1, r0, c2, c3):
    """Coulomb-Buckingham with the numpy reference's constants folded the
    same way: c1 (1 - r/r0) - c2 (r0/r)^6 + c3 / r."""
    x = r0 / r
    x2 = x * x
    return c1 * (1.0 - r / r0) - c2 * (x2 * x2 * x2) + c3 / r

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
    """The push/circle decision from the two side counts (both kernels):
    TIE_CXX as the C++ (``rate = min(cw/(ccw+eps), ccw/(cw+eps)) + eps``,
    push when ``rate > rho``), TIE_EXACT with ties circling."""
    if tie == TIE_CXX:
        rate = min(cw / (ccw + eps), ccw / (cw + eps)) + eps
        return cw > 0.0 and ccw > 0.0 and rate > rho
    rate = min(cw / ccw, ccw / cw)
    return cw > 0.0 and ccw > 0.0 and not rate <= rho


@_jit
def _mh_output(i, u, sx, sy, threshold, keep, push_out, idx, out, vmax, sat_mode):
    """Robot i's Metropolis-Hastings scan over its sample energies u (accept
    when dE < -T log u, the threshold row holding -T log u) and its output:
    the saturated mean of the kept chain, the chain's push fraction and the
    energy of the last kept sample (both kernels share it)."""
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
def choose_kernel(pos, cos_h, sin_h, obj_pts, obj_hit, obs_pts, obs_hit, nb, nb_vel, goal, centre,
                  current, noise, threshold, fparams, iparams, u_out, push_out, out):
    """Energies of every robot's 61 samples, the Metropolis-Hastings scan
    and the output, robot by robot.  fparams / iparams: see
    :func:`hil.grf_controller._kernel_params`.  Fills u_out, push_out
    (N, K+1) and out (N, 4): chosen vx, vy, share of pushing samples in
    the kept chain, energy of the chain's last state."""
    lam, dt, safe, vmax, mass = fparams[0], fparams[1], fparams[2], fparams[3], fparams[4]
    std, rho, grad_sat, lost_e, margin = fparams[5], fparams[6], fparams[7], fparams[8], fparams[9]
    tol, reach2, eps = fparams[10], fparams[11], fparams[12]
    cb_obs = fparams[13:17]
    cb_nb = fparams[17:21]
    cb_circ = fparams[21:25]
    cb_push = fparams[25:29]
    sat_mode, push_rule, circ_test, tie, keep = iparams[0], iparams[1], iparams[2], iparams[3], iparams[4]
    n = pos.shape[0]
    n_beams = obj_hit.shape[1]
    k_prop = noise.shape[1]
    n_s = k_prop + 1
    g0, g1 = goal[0], goal[1]
    c0, c1 = centre[0], centre[1]
    sx = np.empty(n_s)
    sy = np.empty(n_s)
    px = np.empty(n_s)
    py = np.empty(n_s)
    keep_speed = np.empty(n_s)
    u = np.empty(n_s)
    nb_u = np.empty(n_s)
    nb_lost = np.empty(n_s, np.bool_)
    nb_cnt = np.empty(n_s)
    nb_sx = np.empty(n_s)
    nb_sy = np.empty(n_s)
    nbl = np.empty(n, np.int64)
    opx = np.empty(n_beams)
    opy = np.empty(n_beams)
    idx = np.empty(n_s, np.int64)
    for i in range(n):
        x0, y0 = pos[i, 0], pos[i, 1]
        # samples: the chain start, then the proposals around it, saturated
        sx[0], sy[0] = current[i, 0], current[i, 1]
        for k in range(k_prop):
            sx[k + 1], sy[k + 1] = _saturate(current[i, 0] + std * noise[i, k, 0],
                                             current[i, 1] + std * noise[i, k, 1], vmax, sat_mode)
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
            if not d0x * d0x + d0y * d0y < reach2:
                continue
            for s in range(n_s):
                dx, dy = px[s] - ox, py[s] - oy
                r = np.sqrt(dx * dx + dy * dy) + 1e-9
                if r < safe:
                    u[s] += _cb(r, cb_obs[0], cb_obs[1], cb_obs[2], cb_obs[3])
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
            if push_rule == PUSH_TOWARDS_GOAL_CONTACT:
                best = 0
                best_d2 = np.inf
                for k in range(cnt):
                    dx, dy = opx[k] - x0, opy[k] - y0
                    d2 = dx * dx + dy * dy
                    if d2 < best_d2:
                        best_d2 = d2
                        best = k
                ogx0, ogy0 = opx[best] - x0, opy[best] - y0
            fx0 = x0 + cos_h[i] * lam * 0.5
            fy0 = y0 + sin_h[i] * lam * 0.5
            for s in range(n_s):
                qx, qy = px[s], py[s]
                gx, gy = g0 - qx, g1 - qy
                rg = np.sqrt(gx * gx + gy * gy) + 1e-9
                if circ_test == CIRCLE_PER_SAMPLE:
                    fx = qx + cos_h[i] * lam * 0.5
                    fy = qy + sin_h[i] * lam * 0.5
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
                    ogx, ogy = g0 - ox, g1 - oy
                    og = np.sqrt(ogx * ogx + ogy * ogy) + 1e-9
                    if near and not rg < og:
                        val = (g1 - qy) * (ox - g0) - (g0 - qx) * (oy - g1)
                        if val >= -tol:
                            cw += 1.0
                        if val <= tol:
                            ccw += 1.0
                    if r >= lam:
                        far = True
                    if k < cnt - 1:
                        cb_sum += _cb(r, cb_circ[0], cb_circ[1], cb_circ[2], cb_circ[3])
                    if circ_test == CIRCLE_PER_SAMPLE:
                        if near:
                            fval = (fy - qy) * (ox - fx) - (fx - qx) * (oy - fy)
                            if fval >= -tol:
                                fcw += 1.0
                            if fval <= tol:
                                fccw += 1.0
                    else:
                        d0x, d0y = x0 - ox, y0 - oy
                        if np.sqrt(d0x * d0x + d0y * d0y) + 1e-9 < lam:
                            fval = (fy0 - y0) * (ox - fx0) - (fx0 - x0) * (oy - fy0)
                            if fval >= -tol:
                                fcw += 1.0
                            if fval <= tol:
                                fccw += 1.0
                push = _occlusion_pushes(cw, ccw, tie, rho, eps)
                if push and push_rule != PUSH_OCCLUSION:
                    if push_rule == PUSH_TOWARDS_GOAL:
                        cx, cy = c0 - qx, c1 - qy
                    else:
                        cx, cy = ogx0, ogy0
                    if (g0 - c0) * cx + (g1 - c1) * cy <= margin * np.sqrt(cx * cx + cy * cy):
                        push = False
                push_out[i, s] = push
                if push:
                    if r_first >= lam or r_second >= lam:
                        u_obj = lost_e
                    else:
                        u_obj = _cb(r_first, cb_push[0], cb_push[1], cb_push[2], cb_push[3])
                elif far:
                    u_obj = lost_e
                else:
                    if fcw >= fccw:
                        ex, ey = span_x, span_y
                    else:
                        ex, ey = -span_x, -span_y
                    gdx, gdy = _saturate(ex - pairs * sx[s], ey - pairs * sy[s], grad_sat, sat_mode)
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
            nb_lost[s] = False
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
                nb_lost[s] = nb_lost[s] or r > lam
                nb_u[s] += _cb(r, cb_nb[0], cb_nb[1], cb_nb[2], cb_nb[3])
                mid = r > safe and r < lam
                nb_cnt[s] += 1.0 if mid else 0.0
                nb_sx[s] += vjx if mid else 0.0
                nb_sy[s] += vjy if mid else 0.0
        for s in range(n_s):
            if nb_lost[s]:
                u_nb = lost_e
            else:
                vrx, vry = _saturate(nb_sx[s] - nb_cnt[s] * sx[s], nb_sy[s] - nb_cnt[s] * sy[s],
                                     vmax, sat_mode)
                m_g = mass + mass * nb_cnt[s]
                u_nb = nb_u[s] + 0.5 * (vrx * vrx + vry * vry + 1e-9) * m_g + 0.5 * keep_speed[s] * m_g
            u[s] = u[s] + u_nb
            u_out[i, s] = u[s]
        _mh_output(i, u, sx, sy, threshold, keep, push_out, idx, out, vmax, sat_mode)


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
def choose_kernel_real(pos, cos_h, sin_h, obj_dirs, obs_dirs, obj_segs, obs_segs, nb, nb_vel, goal,
                       current, noise, threshold, fparams, iparams, u_out, push_out, out):
    """The ``paper-real`` profile (real.cpp fof_Us + fof_Ut + fof_Ust, see
    :func:`hil.grf_controller.energies_real`): beams cast again from every
    sample's p'; then the scan and the output as :func:`choose_kernel`.
    fparams / iparams: see :func:`hil.grf_controller._kernel_params_real`."""
    lam, dt, safe, vmax, mass = fparams[0], fparams[1], fparams[2], fparams[3], fparams[4]
    std, rho, grad_sat, lost_e, tol, eps = fparams[5], fparams[6], fparams[7], fparams[8], fparams[9], fparams[10]
    obs_scale, nb_scale, circ_scale, mass_pair, nb_sat = fparams[11], fparams[12], fparams[13], fparams[14], fparams[15]
    f_push, f_circ, f_side = fparams[16], fparams[17], fparams[18]
    cb_obs = fparams[19:23]
    cb_nb = fparams[23:27]
    cb_push = fparams[27:31]
    cb_circ = fparams[31:35]
    sat_mode, tie, keep = iparams[0], iparams[1], iparams[2]
    n = pos.shape[0]
    n_ob = obj_dirs.shape[1]
    n_os = obs_dirs.shape[1]
    n_obj_seg = obj_segs.shape[0]
    n_obs_seg = obs_segs.shape[0]
    k_prop = noise.shape[1]
    n_s = k_prop + 1
    g0, g1 = goal[0], goal[1]
    sx = np.empty(n_s)
    sy = np.empty(n_s)
    u = np.empty(n_s)
    opx = np.empty(n_ob)
    opy = np.empty(n_ob)
    rr = np.empty(n_ob)
    inr = np.empty(n_ob, np.bool_)
    idx = np.empty(n_s, np.int64)
    for i in range(n):
        x0, y0 = pos[i, 0], pos[i, 1]
        sx[0], sy[0] = current[i, 0], current[i, 1]
        for k in range(k_prop):
            sx[k + 1], sy[k + 1] = _saturate(current[i, 0] + std * noise[i, k, 0],
                                             current[i, 1] + std * noise[i, k, 1], vmax, sat_mode)
        for s in range(n_s):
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
                            us += _cb(r * obs_scale, cb_obs[0], cb_obs[1], cb_obs[2], cb_obs[3])
            # --- fof_Ut: 63 beams from p'
            ut = 0.0
            push = False
            if n_obj_seg > 0:
                fx = qx + cos_h[i] * lam * 0.5
                fy = qy + sin_h[i] * lam * 0.5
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
                pushes = _occlusion_pushes(cw, ccw, tie, rho, eps)
                if cw == 0.0 or ccw == 0.0:
                    factor = f_side
                elif pushes:
                    factor = f_push
                else:
                    factor = f_circ
                push = factor >= f_push
                if push:
                    ut = _cb(rr[first] * factor, cb_push[0], cb_push[1], cb_push[2], cb_push[3])
                else:
                    cwise = fcw >= fccw
                    gdx, gdy, mo = 0.0, 0.0, 0.0
                    for b in range(n_ob):
                        if not inr[b]:
                            continue
                        ut += _cb(rr[b] * factor * circ_scale, cb_circ[0], cb_circ[1], cb_circ[2], cb_circ[3])
                        c = (b + 1) % n_ob
                        if not inr[c]:
                            continue
                        if cwise:
                            dvx, dvy = opx[c] - opx[b], opy[c] - opy[b]
                        else:
                            dvx, dvy = opx[b] - opx[c], opy[b] - opy[c]
                        gdx = gdx + (dvx - vx)
                        gdy = gdy + (dvy - vy)
                        mo = mo + mass_pair * mass
                    gdx, gdy = _saturate(gdx, gdy, grad_sat, sat_mode)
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
                ust += _cb(r * nb_scale, cb_nb[0], cb_nb[1], cb_nb[2], cb_nb[3])
                if r < lam and r > safe:
                    vrx = vrx + (nb_vel[j, 0] - vx)
                    vry = vry + (nb_vel[j, 1] - vy)
                    mg = mg + mass
            if lost:
                ust = lost_e
            else:
                vrx, vry = _saturate(vrx, vry, nb_sat, sat_mode)
                ust = ust + (0.5 * (vrx * vrx + vry * vry + 1e-9) * mg + 0.5 * mg * keep_speed)
            u[s] = us + ut + ust
            u_out[i, s] = u[s]
        _mh_output(i, u, sx, sy, threshold, keep, push_out, idx, out, vmax, sat_mode)
