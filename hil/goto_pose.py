"""Go-to-pose: drive each robot to a start pose (x, y, heading) before a run,
without touching another robot, the object, an obstacle or a wall.

The controller is a pure function of the poses (:func:`goto_step`): per robot
a unicycle command (forward speed, turn rate), then the wheel speeds of
:func:`goto_wheel_steps`, which go to the robot I/O and through the wheel
choke point (:func:`hil.epuck_codec.check_wheel_steps`) like every other
command.  :func:`drive_to_poses` is its loop on a trial's frames, robot I/O
and clock (the same ones a hardware trial runs on).

Safety: every robot's displacement in one control period is bounded so that
no gap shrinks below ``clearance_m``.  The distance from a point to a convex
set (a segment, another robot's centre) is convex, so after a displacement
``s`` it is at least ``d - s . n`` (``n``: the unit vector towards the
closest point).  A robot's forward speed is capped so that ``s . n`` stays
within the gap's budget: half the spare gap to another robot (each of the two
takes half), the whole spare gap to a wall, obstacle or the object.  A gap
already below the clearance may only grow.  Liveness comes from a
navigation field per robot (:class:`NavGrid`: the shortest way on a grid
round walls, obstacles, the object and the other robots, by Dijkstra), which
has no local minimum to get stuck in; the robot heads for the cell a few
centimetres ahead on that way, straight at its target once close.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .limits import TICK_PERIOD_S
from .model import Arena, Frame, RobotSpec, outline_segments, transform, wrap_angle
from .wheel_mapping import WheelCalibration, to_steps


@dataclass(frozen=True)
class GotoParams:
    max_speed_mps: float = 0.07          # forward speed cap (e-puck top speed ~0.129)
    max_turn_rad_s: float = 2.0
    position_tol_m: float = 0.03         # "at the pose": within 3 cm ...
    heading_tol_rad: float = math.radians(10.0)   # ... and 10 deg
    aim_fraction: float = 0.4            # drive to within this fraction of the tolerances
    clearance_m: float = 0.015           # kept free between any two bodies
    slow_radius_m: float = 0.12          # speed falls off linearly within this of the target
    plan_margin_m: float = 0.01          # paths keep this much more than the clearance
    cell_m: float = 0.03                 # navigation grid cell
    k_heading: float = 3.0               # turn rate per rad of heading error

    def __post_init__(self):
        for k in ("max_speed_mps", "max_turn_rad_s", "position_tol_m", "heading_tol_rad", "slow_radius_m",
                  "cell_m", "k_heading"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{k} must be a positive finite number, got {v!r}")
        if not 0 < self.aim_fraction <= 1:
            raise ValueError("aim_fraction must be in (0, 1]")
        if not (math.isfinite(self.clearance_m) and self.clearance_m >= 0):
            raise ValueError("clearance_m must be >= 0")


@dataclass
class GotoStep:
    linear_mps: np.ndarray      # (N,)
    angular_rad_s: np.ndarray   # (N,)
    at_pose: np.ndarray         # (N,) bool: within the tolerances now
    settled: np.ndarray         # (N,) bool: within the aim (a fraction of the tolerances): nothing to do
    position_error_m: np.ndarray
    heading_error_rad: np.ndarray


def closest_on_segments(p: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """(N, M, 2) closest points of M segments (M, 2, 2) to N points (N, 2)."""
    a, b = segs[:, 0][None], segs[:, 1][None]
    ab = b - a
    den = np.maximum(np.sum(ab * ab, axis=-1), 1e-18)
    t = np.clip(np.sum((p[:, None] - a) * ab, axis=-1) / den, 0.0, 1.0)
    return a + t[..., None] * ab


def _constraint_cap(u_dir_cos: np.ndarray, budget: np.ndarray, dt: float) -> np.ndarray:
    """Largest forward speed per (robot, constraint) with u dt cos <= budget."""
    cap = np.full(budget.shape, np.inf)
    closing = u_dir_cos > 1e-12
    cap[closing] = np.maximum(budget[closing], 0.0) / (dt * u_dir_cos[closing])
    return cap


def goto_step(pos: np.ndarray, yaw: np.ndarray, targets: np.ndarray, radius_m: float,
              segments: np.ndarray, dt_s: float, params: GotoParams,
              grid: "NavGrid", active: np.ndarray | None = None) -> GotoStep:
    """One control period of the go-to-pose controller.

    pos (N, 2), yaw (N,), targets (N, 3) (x, y, heading); ``segments`` (M, 2, 2):
    walls, obstacle edges and the object's outline, everything the robots must
    not touch; ``grid``: the arena's :class:`NavGrid`; ``active`` False: the
    robot stands still (and is an obstacle)."""
    P = params
    pos = np.asarray(pos, float).reshape(-1, 2)
    yaw = np.asarray(yaw, float).reshape(-1)
    tg = np.asarray(targets, float).reshape(-1, 3)
    n = len(pos)
    active = np.ones(n, bool) if active is None else np.asarray(active, bool)
    segs = np.asarray(segments, float).reshape(-1, 2, 2)
    e = tg[:, :2] - pos
    dist = np.hypot(e[:, 0], e[:, 1])
    head_err = wrap_angle(tg[:, 2] - yaw)
    at_pose = (dist <= P.position_tol_m) & (np.abs(head_err) <= P.heading_tol_rad)
    translate = dist > P.aim_fraction * P.position_tol_m
    turn_only = ~translate & (np.abs(head_err) > P.aim_fraction * P.heading_tol_rad)

    # desired direction: down the robot's navigation field (the shortest way
    # round everything), straight at the target once it is close
    unit_e = e / np.maximum(dist, 1e-12)[:, None]
    way = grid.directions(pos, tg[:, :2], radius_m, segs, P.clearance_m + P.plan_margin_m)
    close = dist < P.slow_radius_m / 2
    direction = np.where(close[:, None] | ~np.isfinite(way).all(axis=1)[:, None], unit_e, way)
    sp = np.minimum(P.max_speed_mps, P.max_speed_mps * dist / P.slow_radius_m)
    vd = direction * sp[:, None]
    away_parts, gaps_parts, scale_parts = [], [], []
    if n > 1:
        dv = pos[:, None] - pos[None]                       # from j to i
        dd = np.hypot(dv[..., 0], dv[..., 1])
        np.fill_diagonal(dd, np.inf)
        away_parts.append(dv / np.maximum(dd, 1e-12)[..., None])
        gaps_parts.append(dd - 2 * radius_m)
        scale_parts.append(np.full((n, n), 0.5))             # two robots share a gap
    if len(segs):
        cp = closest_on_segments(pos, segs)
        sv = pos[:, None] - cp
        sd = np.hypot(sv[..., 0], sv[..., 1])
        away_parts.append(sv / np.maximum(sd, 1e-12)[..., None])
        gaps_parts.append(sd - radius_m)
        scale_parts.append(np.ones_like(sd))
    if away_parts:
        away = np.concatenate(away_parts, axis=1)           # (N, K, 2) unit vectors away
        gaps = np.concatenate(gaps_parts, axis=1)           # (N, K)
        share = np.concatenate(scale_parts, axis=1)
    else:
        away, gaps, share = np.zeros((n, 0, 2)), np.zeros((n, 0)), np.zeros((n, 0))
    # out of the clearance band: a robot that the cap holds at a gap below
    # ``2 clearance`` heads away from it
    band = np.clip((2.0 * P.clearance_m - gaps) / max(P.clearance_m, 1e-3), 0.0, 1.0)
    vd = vd + np.sum((0.5 * P.max_speed_mps * band)[..., None] * away, axis=1)
    sp = np.hypot(vd[:, 0], vd[:, 1])
    vd = vd * np.minimum(1.0, P.max_speed_mps / np.maximum(sp, 1e-12))[:, None]
    sp = np.minimum(sp, P.max_speed_mps)

    drive_err = wrap_angle(np.arctan2(vd[:, 1], vd[:, 0]) - yaw)
    ang = np.where(translate, P.k_heading * drive_err, np.where(turn_only, P.k_heading * head_err, 0.0))
    ang = np.clip(ang, -P.max_turn_rad_s, P.max_turn_rad_s)
    lin = np.where(translate, sp * np.clip(np.cos(drive_err), 0.0, 1.0) ** 2, 0.0)

    # the safety cap: along the chord of this period's arc (midpoint heading)
    if gaps.shape[1]:
        mid = yaw + ang * dt_s / 2
        h = np.stack([np.cos(mid), np.sin(mid)], axis=1)
        cos_towards = np.sum(-away * h[:, None], axis=-1)   # displacement towards the body per metre
        budget = (gaps - P.clearance_m) * share
        cap = _constraint_cap(cos_towards, budget, dt_s).min(axis=1)
        lin = np.minimum(lin, cap)
    lin = np.where(active & np.isfinite(lin), lin, 0.0)
    ang = np.where(active & np.isfinite(ang), ang, 0.0)
    return GotoStep(lin, ang, at_pose, at_pose & ~translate & ~turn_only, dist, head_err)


def wheel_limit_steps(spec: RobotSpec, params: GotoParams, axle_m: float | None = None) -> int:
    """The most steps/s a go-to-pose wheel command may ask for."""
    axle = axle_m or spec.axle_m
    mps = params.max_speed_mps + params.max_turn_rad_s * axle / 2
    return int(min(spec.max_steps_per_s, math.ceil(mps / spec.metres_per_step)))


def goto_wheel_steps(linear: np.ndarray, angular: np.ndarray, spec: RobotSpec, params: GotoParams,
                     calibration: list[WheelCalibration] | None = None) -> np.ndarray:
    """(N, 2) wheel steps/s of unicycle commands, within :func:`wheel_limit_steps`."""
    axle = spec.axle_m if calibration is None else np.array([c.axle_m or spec.axle_m for c in calibration])
    lin = np.clip(np.asarray(linear, float), -params.max_speed_mps, params.max_speed_mps)
    ang = np.clip(np.asarray(angular, float), -params.max_turn_rad_s, params.max_turn_rad_s)
    left, right = lin - ang * axle / 2.0, lin + ang * axle / 2.0
    steps = to_steps(left, right, spec, calibration)
    lim = wheel_limit_steps(spec, params)
    if calibration is not None:
        lim = min(spec.max_steps_per_s, int(math.ceil(lim / min(min(c.left_factor, c.right_factor)
                                                                for c in calibration))))
    return np.clip(steps, -lim, lim).astype(int)


def world_segments(arena: Arena, object_outline: np.ndarray | None) -> np.ndarray:
    """Walls, obstacle edges and (when given) the object's outline in the world."""
    parts = [arena.obstacle_segments()]
    if object_outline is not None:
        parts.append(outline_segments(object_outline))
    return np.concatenate(parts, axis=0)


class NavGrid:
    """The arena as a grid of cells (8-connected) for the robots' navigation
    fields: the length of the shortest way from each free cell to a target."""

    def __init__(self, width_m: float, height_m: float, cell_m: float = 0.03):
        self.cell = float(cell_m)
        self.nx, self.ny = max(2, math.ceil(width_m / cell_m)), max(2, math.ceil(height_m / cell_m))
        self.x0, self.y0 = -width_m / 2, -height_m / 2
        ix, iy = np.meshgrid(np.arange(self.nx), np.arange(self.ny))
        self.centres = np.stack([self.x0 + (ix.ravel() + 0.5) * cell_m,
                                 self.y0 + (iy.ravel() + 0.5) * cell_m], axis=1)
        src, dst, w = [], [], []
        iy_all, ix_all = np.divmod(np.arange(self.nx * self.ny), self.nx)
        for dx, dy in ((1, 0), (0, 1), (1, 1), (-1, 1)):      # each undirected edge once
            jx, jy = ix_all + dx, iy_all + dy
            ok = (jx >= 0) & (jx < self.nx) & (jy < self.ny)
            a, b = np.flatnonzero(ok), (jy * self.nx + jx)[ok]
            src += [a, b]
            dst += [b, a]
            w += [np.full(2 * len(a), cell_m * math.hypot(dx, dy))]
        self.src, self.dst, self.w = np.concatenate(src), np.concatenate(dst), np.concatenate(w)

    @classmethod
    def for_arena(cls, arena: Arena, cell_m: float = 0.03) -> "NavGrid":
        """The arena's grid; its walls and obstacles are kept out once for all."""
        g = cls(arena.width_m, arena.height_m, cell_m)
        g.fixed = arena.obstacle_segments()
        return g

    fixed: np.ndarray | None = None       # segments that never move (walls, obstacles)
    _cache: dict | None = None

    def _free_of(self, segments: np.ndarray, keep: float, cache: bool = False) -> np.ndarray:
        """Cells whose centre is at least ``keep`` from every segment."""
        if cache:
            self._cache = self._cache or {}
            if keep in self._cache:
                return self._cache[keep]
        cp = closest_on_segments(self.centres, segments)
        d = np.sqrt(np.min(np.sum((self.centres[:, None] - cp) ** 2, axis=-1), axis=1))
        free = d >= keep
        if cache:
            self._cache[keep] = free
        return free

    def cell_of(self, xy: np.ndarray) -> np.ndarray:
        ix = np.clip(((xy[..., 0] - self.x0) / self.cell).astype(int), 0, self.nx - 1)
        iy = np.clip(((xy[..., 1] - self.y0) / self.cell).astype(int), 0, self.ny - 1)
        return iy * self.nx + ix

    def field(self, free: np.ndarray, target_cell: int) -> np.ndarray:
        from scipy.sparse import csr_matrix
        from scipy.sparse.csgraph import dijkstra
        k = len(self.centres)
        m = free[self.src] & free[self.dst]
        g = csr_matrix((self.w[m], (self.src[m], self.dst[m])), shape=(k, k))
        return dijkstra(g, directed=True, indices=int(target_cell))

    def directions(self, pos: np.ndarray, targets: np.ndarray, radius_m: float, segments: np.ndarray,
                   keep_m: float, look_m: float = 0.08) -> np.ndarray:
        """(N, 2) unit vectors: each robot's way towards its target round the
        segments and the other robots (NaN: no way found)."""
        c = self.centres
        static_free = self._free_of(self.fixed, radius_m + keep_m, cache=True) if self.fixed is not None \
            else np.ones(len(c), bool)
        if len(segments):
            static_free = static_free & self._free_of(segments, radius_m + keep_m)
        d_rob = np.hypot(*(c[:, None] - pos[None]).transpose(2, 0, 1))        # (K, N)
        out = np.full((len(pos), 2), np.nan)
        for i in range(len(pos)):
            others = np.delete(d_rob, i, axis=1)
            free = static_free & (others.min(axis=1, initial=np.inf) >= 2 * radius_m + keep_m)
            tc = int(self.cell_of(targets[i]))
            free[tc] = True
            dist = self.field(free, tc)
            near = np.flatnonzero((d_rob[:, i] <= look_m) & free & np.isfinite(dist))
            if not len(near):
                continue
            score = dist[near] + d_rob[near, i]
            best = c[near[np.argmin(score)]]
            v = best - pos[i]
            nv = math.hypot(*v)
            if nv > 1e-9:
                out[i] = v / nv
        return out


# ---------------------------------------------------------------- the loop
@dataclass
class GotoOutcome:
    reached: bool
    reason: str                    # "reached", "timeout", "stopped", "stale poses", "link lost"
    duration_s: float
    position_error_m: list[float] = field(default_factory=list)
    heading_error_deg: list[float] = field(default_factory=list)

    @property
    def max_position_error_m(self) -> float:
        return max(self.position_error_m, default=math.nan)

    @property
    def max_heading_error_deg(self) -> float:
        return max(self.heading_error_deg, default=math.nan)


def drive_to_poses(frames: Callable[[], Frame | None], io, clock, names: list[str], targets: np.ndarray,
                   arena: Arena, object_outline_local: np.ndarray, object_name: str, spec: RobotSpec,
                   params: GotoParams = GotoParams(), calibration: list[WheelCalibration] | None = None,
                   timeout_s: float = 120.0, stale_after_s: float = 0.5, hold_limit_s: float = 10.0,
                   stopping: Callable[[], bool] = lambda: False, settle_ticks: int = 3,
                   on_tick: Callable[[dict], None] | None = None) -> GotoOutcome:
    """Drive the robots ``names`` to ``targets`` (N, 3) on the trial machinery
    (frames, robot I/O, clock).  Robots whose pose is missing or stale, or whose
    link is lost, are held still (all robots: a stale pose is a guess); held for
    ``hold_limit_s`` it gives up.  Always ends with ``io.stop_all()``."""
    tg = np.asarray(targets, float).reshape(-1, 3)
    n = len(names)
    period = float(getattr(clock, "period_s", TICK_PERIOD_S))
    grid = NavGrid.for_arena(arena, params.cell_m)
    t0 = clock.now()
    last_seen = np.full(n, -np.inf)
    held_since = None
    settled = 0
    pos = np.zeros((n, 2))
    yaw = np.zeros(n)
    st = None
    reason = "timeout"
    try:
        while True:
            t = clock.now()
            if stopping():
                reason = "stopped"
                break
            f = frames()
            ok = f is not None
            ob = f.bodies.get(object_name) if ok else None
            if ok:
                for i, nm in enumerate(names):
                    b = f.bodies.get(nm)
                    if b is not None and b.valid:
                        pos[i], yaw[i], last_seen[i] = (b.x, b.y), b.yaw, f.t
                fresh = (f.t - last_seen <= stale_after_s) & (f.t - last_seen >= 0)
            else:
                fresh = np.zeros(n, bool)
            lost = np.asarray(io.lost(), bool)
            if not fresh.all() or lost.any() or ob is None or not ob.valid:
                io.command(np.zeros((n, 2), int))
                held_since = t if held_since is None else held_since
                if t - held_since >= hold_limit_s:
                    reason = "link lost" if lost.any() else "stale poses"
                    break
            else:
                held_since = None
                outline = transform(object_outline_local, ob.x, ob.y, ob.yaw)
                st = goto_step(pos, yaw, tg, spec.radius_m, world_segments(arena, outline), period, params, grid)
                if st.settled.all():
                    settled += 1
                    io.command(np.zeros((n, 2), int))
                    if settled >= settle_ticks:
                        reason = "reached"
                        break
                else:
                    settled = 0
                    io.command(goto_wheel_steps(st.linear_mps, st.angular_rad_s, spec, params, calibration))
                if on_tick is not None:
                    on_tick({"t": t - t0, "at_pose": int(st.at_pose.sum()), "robots": n,
                             "max_error_m": float(st.position_error_m.max(initial=0.0))})
            if t - t0 >= timeout_s:
                reason = "timeout"
                break
            clock.tick()
    finally:
        io.stop_all()
    e = tg[:, :2] - pos
    perr = np.hypot(e[:, 0], e[:, 1])
    herr = np.degrees(np.abs(wrap_angle(tg[:, 2] - yaw)))
    return GotoOutcome(reason == "reached", reason, round(clock.now() - t0, 6),
                       [round(float(v), 5) for v in perr], [round(float(v), 3) for v in herr])
