"""U(v) of the authors' real-robot node (profile "paper-real", real.cpp
``fof_Us`` + ``fof_Ut`` + ``fof_Ust``): beams cast again from every sample's
predicted position, the real node's potentials, factors and masses.  Sums run
in the C++ order (beams, then neighbours ascending), so the compiled kernel
agrees to the last bits.  :func:`hil.grf_controller.energies` picks this or
:func:`hil.grf_energy_sim.energies_sim` by profile."""
from __future__ import annotations

import numpy as np

from .grf_params import GRFParams
from .grf_potentials import coulomb_buckingham, front_points, occlusion_pushes, orientation_val, saturate
from .mocap_emulation import Sensing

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

    Differences from the simulation rules (:func:`hil.grf_energy_sim.energies_sim`),
    each from real.cpp:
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
    dt, vmax = P.horizon_s, P.vmax_mps
    pos = sensing.positions
    sx, sy = samples[..., 0], samples[..., 1]
    pred = pos[:, None, :] + samples * dt                        # (N, S, 2)
    keep_speed = vmax - (sx * sx + sy * sy)
    dirs_obj, dirs_obs = real_beams(sensing.headings)
    u_obs = _fof_us(sensing, pred, dirs_obs, P)
    u_obj, pushing = _fof_ut(sensing, samples, pred, dirs_obj, keep_speed, P)
    u_nb = _fof_ust(sensing, samples, pred, keep_speed, P)
    return u_obs + u_obj + u_nb, pushing


def _fof_us(sensing: Sensing, pred, dirs_obs, P: GRFParams) -> np.ndarray:
    """fof_Us: the obstacle term, beams cast again from p'."""
    lam, safe = P.sensing_radius_m, P.safezone_m
    n, s = pred.shape[:2]
    px, py = pred[..., 0], pred[..., 1]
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
    return u_obs


def _fof_ut(sensing: Sensing, samples, pred, dirs_obj, keep_speed, P: GRFParams):
    """fof_Ut: the object term (push or circle), beams cast again from p':
    (U (N, S), pushing (N, S))."""
    lam, m = P.sensing_radius_m, P.mass
    n, s = samples.shape[:2]
    sx, sy = samples[..., 0], samples[..., 1]
    px, py = pred[..., 0], pred[..., 1]
    u_obj = np.zeros((n, s))
    pushing = np.zeros((n, s), bool)
    if not len(sensing.object_segments):
        return u_obj, pushing
    pts, hit = _cast_at(pred, dirs_obj, lam, sensing.object_segments)
    nb_ = pts.shape[2]
    ox, oy = pts[..., 0], pts[..., 1]                          # (N, S, B)
    dx, dy = ox - px[..., None], oy - py[..., None]
    r = np.where(hit, np.sqrt(dx * dx + dy * dy) + 1e-9, np.inf)
    inr = r < lam
    factor, cwise = _occlusion_and_side(sensing, px, py, ox, oy, inr, P)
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
    return np.where(pushing, u_push, u_circle), pushing


def _occlusion_and_side(sensing: Sensing, px, py, ox, oy, inr, P: GRFParams):
    """targetOcclusion's factor and goCWise's direction at p', from the object
    points in range: (factor (N, S), clockwise (N, S))."""
    lam, tol = P.sensing_radius_m, P.collinear_tol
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
    return factor, cwise


def _fof_ust(sensing: Sensing, samples, pred, keep_speed, P: GRFParams) -> np.ndarray:
    """fof_Ust: the neighbour term, neighbours ascending as
    getAllRobotsNeighborns lists them."""
    lam, dt, m, safe = P.sensing_radius_m, P.horizon_s, P.mass, P.safezone_m
    n, s = samples.shape[:2]
    sx, sy = samples[..., 0], samples[..., 1]
    px, py = pred[..., 0], pred[..., 1]
    pos = sensing.positions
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
    return np.where(lost, P.lost_energy, u_nb)
