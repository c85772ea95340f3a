"""One robot's calibration from its marker's track while it is driven with
known wheel commands: a least-squares fit of a differential-drive model.

Unknowns: the command latency (a command sent at t acts from t + lag; the
fallback plant's robots follow their drive one physics step late, real
robots have radio and motor delays), the start pose (x0, y0, theta0) of the wheel-axis centre, the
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

    ``cmd_steps`` (K, 2): wheel command (steps/s) held over
    ``[t[k], t[k+1])``; ``obs`` (K+1, 3): marker floor pose (x, y, yaw) at
    ``t[k]``, NaN where the marker was not seen."""

    t: np.ndarray
    cmd_steps: np.ndarray
    obs: np.ndarray


@dataclass
class RobotFit:
    mount: MarkerMount
    wheels: WheelCalibration
    start_pose: tuple[float, float, float]
    rms_position_mm: float
    rms_heading_deg: float
    n_obs: int
    latency_s: float = 0.0      # command -> motion delay (fitted)

    def summary(self) -> dict:
        return {"offset_x_mm": 1000 * self.mount.offset_x_m, "offset_y_mm": 1000 * self.mount.offset_y_m,
                "heading_offset_deg": math.degrees(self.mount.heading_offset_rad),
                "left_factor": self.wheels.left_factor, "right_factor": self.wheels.right_factor,
                "axle_mm": 1000 * self.wheels.axle_m, "fit_rms_position_mm": self.rms_position_mm,
                "fit_rms_heading_deg": self.rms_heading_deg, "observations": self.n_obs,
                "latency_ms": 1000 * self.latency_s}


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
    x0, y0, th0, ox, oy, phi, fl, fr, axle, lag = p
    dt = np.diff(log.t)
    cmd = np.asarray(log.cmd_steps, float)
    prev = np.r_[np.zeros((1, 2)), cmd[:-1]]
    # each tick: the previous command for ``lag`` s, then this one (command latency)
    lag = np.minimum(lag, dt)
    dts = np.c_[lag, dt - lag].ravel()
    c2 = np.stack([prev, cmd], axis=1).reshape(-1, 2)
    vl = c2[:, 0] * mps * fl
    vr = c2[:, 1] * mps * fr
    poses = integrate((x0, y0, th0), dts, (vl + vr) / 2, (vr - vl) / axle)[::2]
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    mx = poses[:, 0] + c * ox - s * oy
    my = poses[:, 1] + s * ox + c * oy
    return np.c_[mx, my, poses[:, 2] + phi]


def fit_robot(log: DriveLog, spec: RobotSpec, sigma_pos_m: float = 0.001,
              sigma_yaw_rad: float = math.radians(0.5), height_m: float = 0.0) -> RobotFit:
    """Fit the model to ``log``; ``height_m`` is stored in the mount."""
    ok = np.all(np.isfinite(log.obs), axis=1)
    if ok.sum() < 10:
        raise ValueError(f"only {int(ok.sum())} observations of the marker")
    first = int(np.argmax(ok))
    obs = log.obs
    # start guess: the first seen pose (marker on the axis, aligned)
    p0 = np.array([obs[first, 0], obs[first, 1], obs[first, 2], 0, 0, 0, 1.0, 1.0, spec.axle_m, 0.01])
    mps = spec.metres_per_step
    unwrapped = obs[ok, 2]

    def resid(p):
        pr = _predict(p, log, mps)[ok]
        return np.r_[(pr[:, 0] - obs[ok, 0]) / sigma_pos_m, (pr[:, 1] - obs[ok, 1]) / sigma_pos_m,
                     wrap_angle(pr[:, 2] - unwrapped) / sigma_yaw_rad]

    max_lag = 0.9 * float(np.min(np.diff(log.t)))
    p0[9] = min(p0[9], 0.5 * max_lag)          # wall-time ticks may be short (a late tick)
    lo = [-np.inf, -np.inf, -np.inf, -0.05, -0.05, -math.pi, 0.3, 0.3, 0.5 * spec.axle_m, 0.0]
    hi = [np.inf, np.inf, np.inf, 0.05, 0.05, math.pi, 3.0, 3.0, 2.0 * spec.axle_m, max_lag]
    sol = least_squares(resid, p0, bounds=(lo, hi), loss="soft_l1", f_scale=3.0, x_scale="jac")
    p = sol.x
    pr = _predict(p, log, mps)[ok]
    e_pos = np.hypot(pr[:, 0] - obs[ok, 0], pr[:, 1] - obs[ok, 1])
    e_yaw = wrap_angle(pr[:, 2] - unwrapped)
    mount = MarkerMount(float(p[3]), float(p[4]), float(wrap_angle(p[5])), float(height_m))
    wheels = WheelCalibration(float(p[6]), float(p[7]), float(p[8]))
    return RobotFit(mount, wheels, (float(p[0]), float(p[1]), float(p[2])),
                    float(1000 * np.sqrt(np.mean(e_pos ** 2))),
                    float(np.degrees(np.sqrt(np.mean(e_yaw ** 2)))), int(ok.sum()), float(p[9]))
