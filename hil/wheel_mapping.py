"""Holonomic velocity -> differential-drive wheel speeds (spec: "Holonomic
velocity -> differential drive"), both variants: ``sim`` and ``epuck``.

Per-robot calibration (wheel speed factors, effective axle) is applied here:
``steps/s = speed_mps / (metres_per_step * factor)``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .model import RobotSpec, wrap_angle

MAPPINGS = ("sim", "epuck")


@dataclass(frozen=True)
class WheelCalibration:
    """Measured per-robot wheel constants (1.0 / nominal axle when uncalibrated)."""

    left_factor: float = 1.0   # actual m/s per nominal m/s of the left wheel
    right_factor: float = 1.0
    axle_m: float | None = None


def unicycle(v: np.ndarray, headings: np.ndarray, mode: str, vmax: float):
    """(linear m/s, angular rad/s) per robot from holonomic velocities (N, 2)."""
    v = np.asarray(v, float).reshape(-1, 2)
    speed = np.hypot(v[:, 0], v[:, 1])
    e = wrap_angle(np.arctan2(v[:, 1], v[:, 0]) - np.asarray(headings, float))
    if mode == "sim":
        linear = np.minimum(speed, vmax)
        angular = 2.0 * e
    elif mode == "epuck":
        # rezeck/grf_transport src/real.cpp update(): |err| > pi/36: linear
        # 0.045, angular 3.6 err / 3; else linear clamp(0.25 |v|, 0.045,
        # 0.075), angular 1.4 err / 3 (the spec rounds it to 0.467).
        big = np.abs(e) > math.pi / 36.0
        linear = np.where(big, 0.045, np.clip(0.25 * speed, 0.045, 0.075))
        angular = np.where(big, 3.6 * e / 3.0, 1.4 * e / 3.0)
    else:
        raise ValueError(f"unknown wheel mapping {mode!r}; choose one of {MAPPINGS}")
    # A zero velocity means "stand still", not "drive at the minimum speed".
    still = speed < 1e-9
    return np.where(still, 0.0, linear), np.where(still, 0.0, angular)


def wheel_speeds_mps(linear, angular, axle_m):
    axle = np.asarray(axle_m, float)
    return linear - angular * axle / 2.0, linear + angular * axle / 2.0


def to_steps(left_mps, right_mps, spec: RobotSpec,
             calib: list[WheelCalibration] | None = None) -> np.ndarray:
    """(N, 2) int wheel commands in steps/s, clamped to the firmware limit."""
    left_mps = np.asarray(left_mps, float)
    right_mps = np.asarray(right_mps, float)
    if calib is not None:
        lf = np.array([c.left_factor for c in calib])
        rf = np.array([c.right_factor for c in calib])
        left_mps, right_mps = left_mps / lf, right_mps / rf
    steps = np.empty(np.broadcast_shapes(left_mps.shape, right_mps.shape) + (2,))
    steps[..., 0] = left_mps
    steps[..., 1] = right_mps
    steps /= spec.metres_per_step
    if not np.isfinite(steps).all():
        bad = ~np.isfinite(steps).all(axis=-1)
        # casting NaN to int gives INT64_MIN (a full-speed command once clamped)
        raise ValueError(f"wheel speeds of robots {np.flatnonzero(bad).tolist()} are not finite")
    lim = spec.max_steps_per_s
    np.rint(steps, out=steps)
    np.maximum(steps, -lim, out=steps)         # (finite: the same as np.clip)
    np.minimum(steps, lim, out=steps)
    return steps.astype(int)


def holonomic_to_steps(v, headings, spec: RobotSpec, mode: str, vmax: float,
                       calib: list[WheelCalibration] | None = None) -> np.ndarray:
    linear, angular = unicycle(v, headings, mode, vmax)
    axle = spec.axle_m
    if calib is not None:
        axle = np.array([c.axle_m or spec.axle_m for c in calib])
    left, right = wheel_speeds_mps(linear, angular, axle)
    return to_steps(left, right, spec, calib)
