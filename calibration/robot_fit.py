"""One robot's calibration from its marker's track while it is driven with
known wheel commands: a least-squares fit of a differential-drive model.

Unknowns: the delay between command and observation (a command sent at t
acts from t + lag as seen by the tracker; the fallback plant's robots follow
their drive one physics step late, real robots have radio and motor delays,
a camera its exposure -> grab delay; up to :data:`MAX_LAG_S`), the start pose (x0, y0, theta0) of the wheel-axis centre, the
marker mount (offset_x, offset_y from the wheel axis in the body frame,
heading offset phi), the left / right wheel factors (actual m/s per nominal
m/s) and the effective axle length.  The model integrates the piecewise
constant commands exactly (circular arcs) and predicts the marker's floor
pose: ``p = (x, y) + R(theta) (ox, oy)``, ``yaw = theta + phi``.

Why the routine's manoeuvres determine everything: spinning in place moves
the marker on a circle around the axis (offset; angular rate ->
(fl + fr) / axle); driving straight gives the direction of travel (heading
-> phi), the speed ((fl + fr) / 2) and the curvature ((fr - fl) / axle).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from hil.model import RobotSpec, wrap_angle
from hil.sources.camera_model import MarkerMount
from hil.wheel_mapping import WheelCalibration

__all__ = ["DriveLog", "RobotFit", "integrate", "fit_robot"]


@dataclass
class DriveLog:
    """What the routine recorded for one robot.

    ``cmd_steps`` (K, 2): wheel command (steps/s) sent at ``t_cmd[k]`` and
    held until the next one (``t_cmd`` defaults to ``t[:-1]``: command k held
    over ``[t[k], t[k+1])``); ``obs`` (K+1, 3): marker floor pose (x, y, yaw)
    stamped ``t[k]``, NaN where the marker was not seen.  On wall time the
    two differ: an observation is stamped when its frame is read, a command
    when it is sent, and a loaded machine moves them apart by a good part of
    a tick (the model's timing must come from the sends, not the reads)."""

    t: np.ndarray
    cmd_steps: np.ndarray
    obs: np.ndarray
    t_cmd: np.ndarray | None = None

    def command_times(self) -> np.ndarray:
        if self.t_cmd is None:
            return np.asarray(self.t, float)[:-1]
        return np.asarray(self.t_cmd, float)


@dataclass
class RobotFit:
    mount: MarkerMount
    wheels: WheelCalibration
    start_pose: tuple[float, float, float]
    rms_position_mm: float
    rms_heading_deg: float
    n_obs: int
    latency_s: float = 0.0      # command -> motion delay (fitted)
    timing_sigma_s: float = 0.0  # scatter of the observation stamps (estimated; weights the fit)

    def summary(self) -> dict:
        return {"offset_x_mm": 1000 * self.mount.offset_x_m, "offset_y_mm": 1000 * self.mount.offset_y_m,
                "heading_offset_deg": math.degrees(self.mount.heading_offset_rad),
                "left_factor": self.wheels.left_factor, "right_factor": self.wheels.right_factor,
                "axle_mm": 1000 * self.wheels.axle_m, "fit_rms_position_mm": self.rms_position_mm,
                "fit_rms_heading_deg": self.rms_heading_deg, "observations": self.n_obs,
                "latency_ms": 1000 * self.latency_s, "timing_sigma_ms": 1000 * self.timing_sigma_s}


def integrate(pose0, dt, v, w) -> np.ndarray:
    """Poses (K+1, 3) of a unicycle from ``pose0`` under piecewise constant
    (v, w) held for ``dt`` (K,) each (exact arcs)."""
    K = len(dt)
    out = np.empty((K + 1, 3))
    x, y, th = pose0
    out[0] = pose0
    for k in range(K):
        a = w[k] * dt[k]
        if abs(a) > 1e-9:
            r = v[k] / w[k]
            x += r * (math.sin(th + a) - math.sin(th))
            y -= r * (math.cos(th + a) - math.cos(th))
        else:
            x += v[k] * dt[k] * math.cos(th + a / 2)
            y += v[k] * dt[k] * math.sin(th + a / 2)
        th += a
        out[k + 1] = (x, y, th)
    return out


def _predict(p, log: DriveLog, mps):
    """Predicted marker poses (K+1, 3) at the observation stamps.

    ``lag`` is the whole delay between the two time bases: a command sent at
    ``t_cmd[k]`` acts at once in the model, and the pose stamped ``t[j]`` is
    the robot's at ``t[j] - lag`` (radio + motor delay on the way out, camera
    exposure -> grab or tracker -> read on the way in: only their sum shows)."""
    x0, y0, th0, ox, oy, phi, fl, fr, axle, lag = p
    cmd = np.asarray(log.cmd_steps, float)
    tc = log.command_times()
    te = np.asarray(log.t, float) - lag
    u = np.concatenate([tc, te])                 # every switch and every observed instant
    order = np.argsort(u, kind="mergesort")
    us = u[order]
    k = np.searchsorted(tc, us[:-1], side="right") - 1   # the command in force from us[i]
    c = np.where((k >= 0)[:, None], cmd[np.maximum(k, 0)], 0.0)   # at rest before the first
    vl = c[:, 0] * mps * fl
    vr = c[:, 1] * mps * fr
    poses = integrate((x0, y0, th0), np.diff(us), (vl + vr) / 2, (vr - vl) / axle)
    at = np.empty(len(u), int)
    at[order] = np.arange(len(u))
    poses = poses[at[len(tc):]]
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    mx = poses[:, 0] + c * ox - s * oy
    my = poses[:, 1] + s * ox + c * oy
    return np.c_[mx, my, poses[:, 2] + phi]


MAX_LAG_S = 1.0     # command -> seen delay the fit may find (a loaded camera pipeline: ~0.1-0.5 s)


def _nominal_rates(log: DriveLog, mps: float, axle: float, lag: float) -> tuple[np.ndarray, np.ndarray]:
    """Per observation: the commanded marker speed (m/s, centre + a 1 cm mount on
    the turn) and turn rate (rad/s) around its instant (+-0.1 s), the larger."""
    cmd = np.asarray(log.cmd_steps, float)
    tc = log.command_times()
    v = np.abs(cmd.sum(axis=1)) / 2 * mps
    w = np.abs(cmd[:, 1] - cmd[:, 0]) * mps / axle
    out_v, out_w = np.zeros(len(log.t)), np.zeros(len(log.t))
    for d in (-0.1, 0.0, 0.1):
        k = np.searchsorted(tc, np.asarray(log.t, float) - lag + d, side="right") - 1
        on = k >= 0
        out_v[on] = np.maximum(out_v[on], v[k[on]] + 0.01 * w[k[on]])
        out_w[on] = np.maximum(out_w[on], w[k[on]])
    return out_v, out_w


MAX_TIMING_SIGMA_S = 0.2


def timing_sigma(log: DriveLog, p, mps: float, sigma_pos_m: float, sigma_yaw_rad: float) -> float:
    """How far off in time the observation stamps scatter (s), from a fit's
    residuals: while the robot moves at v, a stamp off by dt puts the pose v*dt
    off; at rest it costs nothing."""
    ok = np.all(np.isfinite(log.obs), axis=1)
    pr = _predict(p, log, mps)
    v, w = _nominal_rates(log, mps, p[8], p[9])
    e_pos = np.hypot(pr[:, 0] - log.obs[:, 0], pr[:, 1] - log.obs[:, 1])
    e_yaw = np.abs(wrap_angle(pr[:, 2] - log.obs[:, 2]))
    r = []
    mv = ok & (v > 0.02)
    r += list((e_pos[mv] ** 2 - sigma_pos_m ** 2) / v[mv] ** 2)
    tw = ok & (w > 0.5)
    r += list((e_yaw[tw] ** 2 - sigma_yaw_rad ** 2) / w[tw] ** 2)
    if len(r) < 5:
        return 0.0
    return float(min(math.sqrt(max(0.0, float(np.median(r)))), MAX_TIMING_SIGMA_S))


def fit_robot(log: DriveLog, spec: RobotSpec, sigma_pos_m: float = 0.001,
              sigma_yaw_rad: float = math.radians(0.5), height_m: float = 0.0,
              lag_starts=(0.01, 0.15, 0.35), timing_sigma_s: float | None = None) -> RobotFit:
    """Fit the model to ``log``; ``height_m`` is stored in the mount.  The fit
    starts from each delay in ``lag_starts`` and keeps the best.

    Observations whose stamps scatter in time (a camera frame rendered, sent and
    grabbed with a varying delay) are weighted by what that costs where the
    robot moves: sigma^2 = sigma_pos^2 + (v * timing_sigma)^2 (and the same for
    the heading with the turn rate), so the poses at rest, which no timing error
    blurs, carry the distances.  ``timing_sigma_s`` None: estimated from a
    first fit's residuals (a second fit then uses it); 0: off."""
    ok = np.all(np.isfinite(log.obs), axis=1)
    if ok.sum() < 10:
        raise ValueError(f"only {int(ok.sum())} observations of the marker")
    first = int(np.argmax(ok))
    obs = log.obs
    # start guess: the first seen pose (marker on the axis, aligned)
    p0 = np.array([obs[first, 0], obs[first, 1], obs[first, 2], 0, 0, 0, 1.0, 1.0, spec.axle_m, 0.01])
    mps = spec.metres_per_step
    unwrapped = obs[ok, 2]
    lo = [-np.inf, -np.inf, -np.inf, -0.05, -0.05, -math.pi, 0.3, 0.3, 0.5 * spec.axle_m, 0.0]
    hi = [np.inf, np.inf, np.inf, 0.05, 0.05, math.pi, 3.0, 3.0, 2.0 * spec.axle_m, MAX_LAG_S]

    def solve(sig_t: float, starts, p_init):
        sp, sy = np.full(int(ok.sum()), sigma_pos_m), np.full(int(ok.sum()), sigma_yaw_rad)
        if sig_t > 0:
            v, w = _nominal_rates(log, mps, p_init[8], p_init[9])
            sp = np.hypot(sp, v[ok] * sig_t)
            sy = np.hypot(sy, w[ok] * sig_t)

        def resid(p):
            pr = _predict(p, log, mps)[ok]
            return np.r_[(pr[:, 0] - obs[ok, 0]) / sp, (pr[:, 1] - obs[ok, 1]) / sp,
                         wrap_angle(pr[:, 2] - unwrapped) / sy]
        best = None
        for lag0 in starts:       # the delay is the one unknown with local minima (one per tick)
            q = np.array(p_init, float)
            q[9] = min(max(lag0, 0.0), MAX_LAG_S)
            s = least_squares(resid, q, bounds=(lo, hi), loss="soft_l1", f_scale=3.0, x_scale="jac")
            if best is None or s.cost < best.cost:
                best = s
        return best.x

    p = solve(0.0, lag_starts, p0)
    sig_t = timing_sigma(log, p, mps, sigma_pos_m, sigma_yaw_rad) if timing_sigma_s is None \
        else float(timing_sigma_s)
    if sig_t > 0.002:
        p = solve(sig_t, (p[9],), p)
    pr = _predict(p, log, mps)[ok]
    e_pos = np.hypot(pr[:, 0] - obs[ok, 0], pr[:, 1] - obs[ok, 1])
    e_yaw = wrap_angle(pr[:, 2] - unwrapped)
    mount = MarkerMount(float(p[3]), float(p[4]), float(wrap_angle(p[5])), float(height_m))
    wheels = WheelCalibration(float(p[6]), float(p[7]), float(p[8]))
    return RobotFit(mount, wheels, (float(p[0]), float(p[1]), float(p[2])),
                    float(1000 * np.sqrt(np.mean(e_pos ** 2))),
                    float(np.degrees(np.sqrt(np.mean(e_yaw ** 2)))), int(ok.sum()), float(p[9]),
                    sig_t)
