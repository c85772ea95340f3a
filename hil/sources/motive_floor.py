"""Motive coordinates -> the arena floor: :class:`FloorTransform` and yaw from rotations.

See :mod:`hil.sources.motive_csv` ("Floor frame") for the conventions.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_UNIT_SCALE = {"meters": 1.0, "metres": 1.0, "m": 1.0, "centimeters": 0.01,
               "centimetres": 0.01, "cm": 0.01, "millimeters": 0.001,
               "millimetres": 0.001, "mm": 0.001}


@dataclass(frozen=True)
class FloorTransform:
    """Motive coordinates -> arena floor frame (see the module docstring)."""

    up_axis: str = "Y"
    offset_x_m: float = 0.0
    offset_y_m: float = 0.0
    rotation_rad: float = 0.0
    scale: float = 1.0

    def __post_init__(self):
        if self.up_axis not in ("Y", "Z"):
            raise ValueError(f"up_axis must be 'Y' or 'Z', got {self.up_axis!r}")
        if not (self.scale > 0 and math.isfinite(self.scale)):
            raise ValueError(f"scale must be positive, got {self.scale}")

    @classmethod
    def from_dict(cls, d: dict | None) -> "FloorTransform":
        return cls(**(d or {}))

    def floor_xy_h(self, X, Y, Z):
        """Motive position (metres) -> floor (x, y) before offset/rotation, and height."""
        if self.up_axis == "Y":
            return X, -Z, Y
        return X, Y, Z

    def to_floor(self, X, Y, Z, yaw_up):
        """Motive position (metres) and yaw about the up axis -> arena (x, y, yaw, height)."""
        # mirrored, compiled, by motive_rows.pose_terms for quaternion blocks (a test compares the two to the bit)
        fx, fy, h = self.floor_xy_h(X, Y, Z)
        c, s, k = math.cos(self.rotation_rad), math.sin(self.rotation_rad), self.scale
        x = self.offset_x_m + k * (c * fx - s * fy)
        y = self.offset_y_m + k * (s * fx + c * fy)
        return x, y, yaw_up + self.rotation_rad, h

    def from_floor(self, x, y, yaw, height=0.0):
        """Inverse of :meth:`to_floor`: arena pose -> Motive (X, Y, Z, yaw about up)."""
        c, s, k = math.cos(self.rotation_rad), math.sin(self.rotation_rad), self.scale
        dx, dy = x - self.offset_x_m, y - self.offset_y_m
        fx = (c * dx + s * dy) / k
        fy = (-s * dx + c * dy) / k
        yaw_up = yaw - self.rotation_rad
        if self.up_axis == "Y":
            return fx, height, -fy, yaw_up
        return fx, fy, height, yaw_up

    def quaternion_for_yaw(self, yaw_up):
        """Quaternion (x, y, z, w) of a pure rotation by ``yaw_up`` about the up axis."""
        s, c = math.sin(yaw_up / 2.0), math.cos(yaw_up / 2.0)
        return (0.0, s, 0.0, c) if self.up_axis == "Y" else (0.0, 0.0, s, c)


def yaw_from_quaternion(qx, qy, qz, qw, up_axis: str = "Y"):
    """Yaw about the up axis of the body's local +X axis (vectorised, scale-invariant)."""
    r00 = qw * qw + qx * qx - qy * qy - qz * qz
    if up_axis == "Y":
        r20 = 2.0 * (qx * qz - qw * qy)
        return np.arctan2(-r20, r00)
    r10 = 2.0 * (qx * qy + qw * qz)
    return np.arctan2(r10, r00)


def _axis_rot(axis: str, a):
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    if axis == "X":
        m = [[o, z, z], [z, c, -s], [z, s, c]]
    elif axis == "Y":
        m = [[c, z, s], [z, o, z], [-s, z, c]]
    else:
        m = [[c, -s, z], [s, c, z], [z, z, o]]
    return np.moveaxis(np.array(m, dtype=float), (0, 1), (-2, -1))


def yaw_from_euler(ex_deg, ey_deg, ez_deg, order: str = "XYZ", up_axis: str = "Y"):
    """Yaw from Euler angles in degrees about X, Y, Z, composed as R = R_a R_b R_c for
    ``order`` = "abc" (intrinsic rotations in that order)."""
    ang = {"X": np.radians(np.asarray(ex_deg, float)),
           "Y": np.radians(np.asarray(ey_deg, float)),
           "Z": np.radians(np.asarray(ez_deg, float))}
    r = _axis_rot(order[0], ang[order[0]]) @ _axis_rot(order[1], ang[order[1]]) \
        @ _axis_rot(order[2], ang[order[2]])
    if up_axis == "Y":
        return np.arctan2(-r[..., 2, 0], r[..., 0, 0])
    return np.arctan2(r[..., 1, 0], r[..., 0, 0])
