"""The virtual 0.3 m sensor: what each robot would sense, emulated from poses.

Exactly as ``grf_controller_spec.md`` ("Sensing") says, vectorised over robots
and beams:

* 63 beams per robot at ``heading + k * 0.1`` rad (k = 0..62), each of length
  ``sensing_radius``; each beam keeps its closest hit on the object outline
  (object points) and, separately, on obstacle outlines (walls and fixed
  obstacles).  A beam that hits nothing gives no point.
* neighbours: every other robot within the sensing radius whose line of sight
  crosses no outline (walls, obstacles or the object);
* the compiled kernel (:mod:`hil.grf_kernel`) computes the same where numba
  is available; this module's numpy code is the reference and the fallback;
* neighbour velocities: by default the velocity the controller last chose for
  that robot (``velocities`` passed in); :class:`VelocityEstimator` estimates
  them from the pose history instead.

This module makes no control decision.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import grf_kernel

N_BEAMS = 63
BEAM_STEP_RAD = 0.1
# real.cpp getObstaclesPoints(): laser_res 0.2 -> beams at 0, 0.2, .., 6.2 rad
# (32) from the heading; getObjectPoints() uses LASER_RESOLUTION 0.1 (63).
N_OBSTACLE_BEAMS_REAL = 32
OBSTACLE_BEAM_STEP_REAL = 0.2


@dataclass
class Sensing:
    """Emulated sensing of all robots at one tick (world frame).

    ``object_points[i, k]`` is beam k's hit on the object (NaN where
    ``object_hit[i, k]`` is False); likewise for obstacles.  ``neighbours[i, j]``
    says robot i senses robot j.
    """

    positions: np.ndarray        # (N, 2)
    headings: np.ndarray         # (N,)
    object_points: np.ndarray    # (N, B, 2)
    object_hit: np.ndarray       # (N, B) bool
    obstacle_points: np.ndarray  # (N, B, 2)
    obstacle_hit: np.ndarray     # (N, B) bool
    neighbours: np.ndarray       # (N, N) bool
    neighbour_velocities: np.ndarray  # (N, 2): velocity of each robot as others see it
    goal: np.ndarray             # (2,)
    # The object's centre, for controller options that use it (the spec's
    # robot does not); None when not given.
    object_centre: np.ndarray | None = None
    # The outlines the beams were cast on, world frame (M, 2, 2): the
    # ``paper-real`` controller profile casts its beams again from each
    # sample's predicted position (real.cpp fof_Ut / fof_Us).
    object_segments: np.ndarray | None = None
    obstacle_segments: np.ndarray | None = None
    # The beams' unit vectors (N, B, 2) (:func:`beam_directions` of the
    # headings): beam 0 is the heading, which the controller reuses.
    beam_directions: np.ndarray | None = None

    @property
    def n_robots(self) -> int:
        return len(self.positions)


_BEAM_OFFSETS = BEAM_STEP_RAD * np.arange(N_BEAMS)


def beam_directions(headings: np.ndarray, n_beams: int = N_BEAMS, step: float = BEAM_STEP_RAD) -> np.ndarray:
    """(N, B, 2) unit vectors of every robot's beams (``heading + k * step``)."""
    offsets = _BEAM_OFFSETS if (n_beams, step) == (N_BEAMS, BEAM_STEP_RAD) else step * np.arange(n_beams)
    ang = np.asarray(headings, float)[:, None] + offsets[None, :]
    out = np.empty(ang.shape + (2,))
    out[..., 0] = np.cos(ang)
    out[..., 1] = np.sin(ang)
    return out


def beam_params(origins: np.ndarray, directions: np.ndarray, length: float,
                segments: np.ndarray) -> np.ndarray:
    """Distance along each beam to each segment: (N, B, M), +inf where it misses."""
    a = segments[:, 0, :]                     # (M, 2)
    e = segments[:, 1, :] - a                 # (M, 2)
    dx, dy = directions[..., 0:1], directions[..., 1:2]           # (N, B, 1)
    wx = a[None, :, 0] - origins[:, None, 0]                       # (N, M)
    wy = a[None, :, 1] - origins[:, None, 1]
    # Solve origin + t d = a + s e  ->  t = (w x e) / (d x e), s = (w x d) / (d x e)
    denom = dx * e[:, 1] - dy * e[:, 0]                            # (N, B, M)
    wxe = (wx * e[:, 1] - wy * e[:, 0])[:, None, :]                # (N, 1, M)
    wxd = wx[:, None, :] * dy - wy[:, None, :] * dx                # (N, B, M)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        t = wxe / denom
        sp = wxd / denom
    ok = (np.abs(denom) > 1e-12) & (t >= 0.0) & (t <= length) & (sp >= 0.0) & (sp <= 1.0)
    return np.where(ok, t, np.inf)


def _closest(origins, directions, t):
    tmin = t.min(axis=2) if t.shape[2] else np.full(t.shape[:2], np.inf)
    hit = np.isfinite(tmin)
    pts = origins[:, None, :] + directions * np.where(hit, tmin, np.nan)[..., None]
    return pts, hit


def cast_beams(origins: np.ndarray, directions: np.ndarray, length: float,
               segments: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest hit of each beam on a set of segments.

    origins (N, 2), directions (N, B, 2) unit, segments (M, 2, 2).
    Returns (points (N, B, 2) with NaN where no hit, hit mask (N, B)).
    """
    if len(segments) == 0:
        n, b = directions.shape[:2]
        return np.full((n, b, 2), np.nan), np.zeros((n, b), bool)
    return _closest(origins, directions, beam_params(origins, directions, length, segments))


def segments_cross(p: np.ndarray, q: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Whether segment p->q crosses any of ``segments``.

    p, q (..., 2); segments (M, 2, 2).  Returns (...) bool.  Touching counts as
    crossing (a line of sight grazing a corner is blocked).
    """
    if len(segments) == 0:
        return np.zeros(p.shape[:-1], bool)
    a = segments[:, 0, :]
    b = segments[:, 1, :]
    p = p[..., None, :]
    q = q[..., None, :]

    def orient(u, v, w):
        return (v[..., 0] - u[..., 0]) * (w[..., 1] - u[..., 1]) - (v[..., 1] - u[..., 1]) * (w[..., 0] - u[..., 0])

    d1 = orient(a, b, p)
    d2 = orient(a, b, q)
    d3 = orient(p, q, a)
    d4 = orient(p, q, b)
    cross = (d1 * d2 <= 0) & (d3 * d4 <= 0)
    # Exclude collinear non-overlapping cases (all four orientations zero).
    collinear = (d1 == 0) & (d2 == 0)
    if collinear.any():
        lo = np.minimum(p, q)
        hi = np.maximum(p, q)
        overlap = ((np.minimum(a, b) <= hi) & (np.maximum(a, b) >= lo)).all(axis=-1)
        cross = np.where(collinear, overlap, cross)
    return cross.any(axis=-1)


def sense_inputs(positions, headings, velocities, object_segments, obstacle_segments, goal, object_centre):
    """:func:`sense`'s arguments as the kernels take them: (positions (N, 2)
    C-contiguous, headings (N,), beam directions (N, B, 2), object then
    obstacle segments (M, 2, 2), the number of object segments, neighbour
    velocities (N, 2), goal (2,), centre (2,) or None)."""
    positions = np.ascontiguousarray(positions, float).reshape(-1, 2)
    headings = np.asarray(headings, float).reshape(-1)
    obj_seg = np.asarray(object_segments, float).reshape(-1, 2, 2)
    all_segments = np.concatenate([obj_seg, np.asarray(obstacle_segments, float).reshape(-1, 2, 2)])
    velocities = np.ascontiguousarray(velocities, float).reshape(len(positions), 2)
    centre = None if object_centre is None else np.asarray(object_centre, float).reshape(2)
    return (positions, headings, beam_directions(headings), all_segments, len(obj_seg), velocities,
            np.asarray(goal, float), centre)


def sense_outputs(n: int):
    """The sensing kernel's outputs: points (2, N, B, 2) and hits (2, N, B),
    object then obstacles; neighbours (N, N)."""
    return np.empty((2, n, N_BEAMS, 2)), np.empty((2, n, N_BEAMS), bool), np.empty((n, n), bool)


def sense(positions: np.ndarray, headings: np.ndarray, velocities: np.ndarray,
          object_segments: np.ndarray, obstacle_segments: np.ndarray,
          goal, sensing_radius: float, object_centre=None, backend: str | None = None) -> Sensing:
    """Emulate every robot's sensing.

    ``object_segments`` are the pushed object's outline edges in the world frame
    (empty once the object is delivered and counts as an obstacle: pass its edges
    in ``obstacle_segments`` then).  ``velocities`` are what neighbours report.
    ``backend``: "auto" (default: the compiled kernel where numba is
    available), "kernel" or "numpy" (the reference); both give the same result.
    """
    positions, headings, dirs, all_segments, n_obj, velocities, goal, centre = sense_inputs(
        positions, headings, velocities, object_segments, obstacle_segments, goal, object_centre)
    n = len(positions)
    if grf_kernel.use_kernel(backend):
        pts, hits, neighbours = sense_outputs(n)
        if grf_kernel.run("sense_kernel", backend, positions, dirs, all_segments, n_obj, float(sensing_radius),
                          pts[0], hits[0], pts[1], hits[1], neighbours):
            return Sensing(positions, headings, pts[0], hits[0], pts[1], hits[1], neighbours,
                           velocities, goal, centre, all_segments[:n_obj], all_segments[n_obj:], dirs)
    if len(all_segments):
        t = beam_params(positions, dirs, sensing_radius, all_segments)   # one batch for both kinds
    else:
        t = np.full((n, N_BEAMS, 0), np.inf)
    obj_pts, obj_hit = _closest(positions, dirs, t[..., :n_obj])
    obs_pts, obs_hit = _closest(positions, dirs, t[..., n_obj:])

    diff = positions[None, :, :] - positions[:, None, :]
    # the C++ euclidean(): sqrt(dx^2 + dy^2) + 1e-9, neighbour when <= lambda
    dist = np.sqrt(diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1]) + 1e-9
    near = (dist <= sensing_radius) & ~np.eye(n, dtype=bool)
    neighbours = np.zeros((n, n), bool)
    if near.any():
        ii, jj = np.nonzero(np.triu(near))
        blocked = segments_cross(positions[ii], positions[jj], all_segments)
        vis = ~blocked
        neighbours[ii[vis], jj[vis]] = True
        neighbours[jj[vis], ii[vis]] = True
    return Sensing(positions, headings, obj_pts, obj_hit, obs_pts, obs_hit, neighbours,
                   velocities, goal, centre, all_segments[:n_obj], all_segments[n_obj:], dirs)


class VelocityEstimator:
    """Neighbour velocities estimated from the pose history (an option).

    A first-order low-pass of finite differences of positions; the time step
    comes from the frames' timestamps.
    """

    def __init__(self, n_robots: int, smoothing: float = 0.5):
        self.smoothing = float(smoothing)
        self._last_p: np.ndarray | None = None
        self._last_t: float | None = None
        self.velocities = np.zeros((n_robots, 2))

    def update(self, t: float, positions: np.ndarray) -> np.ndarray:
        positions = np.asarray(positions, float)
        if self._last_p is not None and t > self._last_t:
            raw = (positions - self._last_p) / (t - self._last_t)
            a = self.smoothing
            self.velocities = a * self.velocities + (1 - a) * raw
        self._last_p, self._last_t = positions.copy(), t
        return self.velocities
