"""Plain data types shared by the whole stack: poses, frames, outlines, arena,
objects and robot specs.  No I/O here.

Conventions: metres, seconds, radians; world frame x right, y up, yaw
counter-clockwise from +x (floor plane).  The arena is centred on the origin.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


# --------------------------------------------------------------------- poses
@dataclass(frozen=True)
class BodyPose:
    """Floor pose of one tracked body.  ``valid`` is False when tracking lost it."""

    x: float
    y: float
    yaw: float
    valid: bool = True


@dataclass(frozen=True)
class Frame:
    """All tracked bodies at one instant.  ``t`` is the source's time in seconds."""

    t: float
    bodies: dict[str, BodyPose]
    index: int | None = None  # source frame number, if the source has one


# ------------------------------------------------------------------ outlines
def as_outline(vertices) -> np.ndarray:
    """Vertices as a float (N, 2) array, counter-clockwise."""
    v = np.asarray(vertices, dtype=float).reshape(-1, 2)
    if len(v) < 3:
        raise ValueError(f"an outline needs at least 3 vertices, got {len(v)}")
    area2 = np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1])
    if abs(area2) < 1e-12:
        raise ValueError("outline has zero area")
    return v if area2 > 0 else v[::-1].copy()


def rectangle(width: float, height: float) -> np.ndarray:
    w, h = width / 2.0, height / 2.0
    return as_outline([(-w, -h), (w, -h), (w, h), (-w, h)])


def regular_polygon(n: int, circumradius: float, phase: float = 0.0) -> np.ndarray:
    a = phase + 2 * np.pi * np.arange(n) / n
    return as_outline(np.c_[circumradius * np.cos(a), circumradius * np.sin(a)])


def polygon_centroid(vertices: np.ndarray) -> np.ndarray:
    v = np.asarray(vertices, float)
    x, y = v[:, 0], v[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    c = x * yn - xn * y
    a = c.sum() / 2.0
    return np.array([((x + xn) * c).sum() / (6 * a), ((y + yn) * c).sum() / (6 * a)])


def outline_segments(vertices: np.ndarray) -> np.ndarray:
    """Closed outline -> (N, 2, 2) segments."""
    v = np.asarray(vertices, float)
    out = np.empty((len(v), 2, 2))
    out[:, 0] = v
    out[:-1, 1] = v[1:]            # each vertex to the next, the last back to the first
    out[-1:, 1] = v[:1]
    return out


def transform(vertices: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    v = np.asarray(vertices, float)
    out = np.empty((len(v), 2))
    out[:, 0] = c * v[:, 0] - s * v[:, 1] + x
    out[:, 1] = s * v[:, 0] + c * v[:, 1] + y
    return out


# ----------------------------------------------------------- arena / object
@dataclass(frozen=True)
class Arena:
    """A rectangular walled arena centred on the origin, with fixed obstacles."""

    width_m: float
    height_m: float
    obstacles: tuple[np.ndarray, ...] = ()  # world-frame outlines

    def wall_segments(self) -> np.ndarray:
        return outline_segments(rectangle(self.width_m, self.height_m))

    def obstacle_segments(self) -> np.ndarray:
        """All walls and obstacle edges as one (M, 2, 2) array."""
        parts = [self.wall_segments()] + [outline_segments(o) for o in self.obstacles]
        return np.concatenate(parts, axis=0)

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        return abs(x) <= self.width_m / 2 - margin and abs(y) <= self.height_m / 2 - margin


@dataclass(frozen=True)
class ObjectSpec:
    """The pushed object: outline in its own frame (centroid at origin)."""

    shape: str
    outline: np.ndarray
    mass_kg: float
    friction: float = 0.5  # ground friction coefficient mu

    @staticmethod
    def make(shape: str, size, mass_kg: float, friction: float = 0.5,
             vertices=None) -> "ObjectSpec":
        """shape: rectangle (size = (w, h)), octagon / triangle (size = circumradius,
        or (w, h) bounding extent for the triangle), polygon (vertices)."""
        if shape == "rectangle":
            w, h = size
            out = rectangle(w, h)
        elif shape == "octagon":
            r = float(size if np.isscalar(size) else size[0])
            out = regular_polygon(8, r, phase=np.pi / 8)
        elif shape == "triangle":
            r = float(size if np.isscalar(size) else size[0])
            out = regular_polygon(3, r, phase=np.pi / 2)
        elif shape == "polygon":
            if vertices is None:
                raise ValueError("shape 'polygon' needs vertices")
            out = as_outline(vertices)
        else:
            raise ValueError(f"unknown object shape {shape!r} "
                             "(rectangle, octagon, triangle, polygon)")
        if mass_kg <= 0:
            raise ValueError(f"object mass must be positive, got {mass_kg}")
        out = out - polygon_centroid(out)
        return ObjectSpec(shape, out, float(mass_kg), float(friction))


# -------------------------------------------------------------------- robots
@dataclass(frozen=True)
class RobotSpec:
    """Differential-drive e-puck constants (../reference/epuck_protocol.md)."""

    radius_m: float = 0.035
    wheel_diameter_m: float = 0.041
    axle_m: float = 0.053
    steps_per_rev: int = 1000
    max_steps_per_s: int = 1000  # e-puck1 firmware clamp (e-puck2: 1100)
    mass_kg: float = 0.2

    @property
    def metres_per_step(self) -> float:
        return math.pi * self.wheel_diameter_m / self.steps_per_rev

    @property
    def top_speed_mps(self) -> float:
        return self.max_steps_per_s * self.metres_per_step


EPUCK1 = RobotSpec()
EPUCK2 = RobotSpec(max_steps_per_s=1100)


def wrap_angle(a):
    """Wrap to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, float), 2 * np.pi)
