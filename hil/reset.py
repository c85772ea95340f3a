"""Reset before a campaign run: the object back at the run's start pose, then
the robots at the run's seeded start poses; measured.

(a) the object: by the swarm (``by="swarm"``, the default: the GRF controller
    taking the object to its start pose, a trial of its own on the same
    frames, robot I/O and clock; the task delivers within 0.1 m of a goal, so
    each pass aims 0.1 m beyond the start pose on the line from the object to
    it, and a further pass (at most ``return_passes``) pushes again while the
    object is more than 5 cm off; when the swarm gives up, the operator is
    asked, as below, and ``object_returned_by_swarm`` is False) or by an
    operator (``by="operator"``: the robots stand still and the reset waits
    until the poses show the object within 5 cm of its start pose);
(b) the robots: :func:`hil.goto_pose.drive_to_poses` to within 3 cm and 10 deg.

Pushing does not set the object's yaw: it is measured, with no tolerance.
A reset that does not reach its tolerance in its bounded time raises
:class:`ResetFailed` with the reason (the campaign pauses on it).  Every way
out leaves the robots stopped (the trial runner and the go-to-pose loop end
in ``io.stop_all()``; the operator wait commands zeros).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .goto_pose import GotoParams, drive_to_poses
from .model import Frame, wrap_angle
from .task import DELIVERY_RADIUS_M

RESET_BY = ("swarm", "operator")
OPERATOR_TOLERANCE_M = 0.05
SWARM_TOLERANCE_M = OPERATOR_TOLERANCE_M
PROGRESS_M = 0.03          # a swarm pass makes progress when the object comes this much closer to its goal
ESCAPE_M = 0.35            # an escape pass's goal: this far from the object


def _object_pose(frame: Frame | None) -> np.ndarray | None:
    ob = frame.bodies.get("object") if frame is not None else None
    return np.array([ob.x, ob.y, ob.yaw]) if ob is not None and ob.valid else None


def _poses_now(frame: Frame | None, names: list[str]) -> dict:
    """Every tracked pose now, rounded (x, y, yaw; None: not seen)."""
    out = {}
    for nm in [*names, "object"]:
        b = frame.bodies.get(nm) if frame is not None else None
        out[nm] = [round(float(b.x), 4), round(float(b.y), 4), round(float(b.yaw), 4)] if b is not None and b.valid else None
    return out


def _who(by: str, rec: dict) -> str:
    if by != "swarm":
        return "waiting for the operator"
    op = rec.get("operator_after_swarm_s")
    return "the swarm" if op is None else f"the swarm, then {op:.0f} s waiting for the operator"


def _inside_arena(p: np.ndarray, arena, margin_m: float) -> np.ndarray:
    """``p`` clipped to the arena (centred on the origin) less ``margin_m``."""
    hx, hy = arena.width_m / 2 - margin_m, arena.height_m / 2 - margin_m
    return np.array([min(max(float(p[0]), -hx), hx), min(max(float(p[1]), -hy), hy)])


class ResetFailed(RuntimeError):
    """The reset did not reach its tolerance (or could not go on): the reason,
    and what was measured so far (``record``)."""

    def __init__(self, reason: str, record: dict | None = None):
        super().__init__(reason)
        self.reason, self.record = reason, record or {}


@dataclass(frozen=True)
class ResetSettings:
    by: str = "swarm"
    object_timeout_s: float = 600.0       # the swarm's return, or the operator's wait
    robots_timeout_s: float = 180.0
    hold_limit_s: float = 10.0            # stale poses / lost links this long: give up
    operator_fallback: bool = True        # the swarm did not bring it back: wait for the operator (bounded)
    return_aim_m: float = DELIVERY_RADIUS_M   # each swarm pass aims this far beyond the start pose
    return_passes: int = 6                # swarm passes at most (within object_timeout_s)
    stall_s: float = 150.0                # a return pass that brings the object no closer this long ends
    escape_s: float = 90.0                # an escape pass's length
    goto: GotoParams = GotoParams()

    def __post_init__(self):
        if self.by not in RESET_BY:
            raise ValueError(f"reset by must be one of {RESET_BY}, got {self.by!r}")
        for k in ("object_timeout_s", "robots_timeout_s", "hold_limit_s", "stall_s", "escape_s"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{k} must be a positive number of seconds, got {v!r}")
        if not (math.isfinite(self.return_aim_m) and 0 <= self.return_aim_m <= 2 * DELIVERY_RADIUS_M):
            raise ValueError(f"return_aim_m must be in [0, {2 * DELIVERY_RADIUS_M}] m, got {self.return_aim_m!r}")
        if not (isinstance(self.return_passes, int) and 1 <= self.return_passes <= 20):
            raise ValueError(f"return_passes must be an integer in [1, 20], got {self.return_passes!r}")


def object_error(frame: Frame | None, start: tuple[float, float, float]) -> tuple[float, float]:
    """(distance m, |yaw difference| deg) of the tracked object from ``start``; NaN when unseen."""
    ob = frame.bodies.get("object") if frame is not None else None
    if ob is None or not ob.valid:
        return math.nan, math.nan
    d = math.hypot(ob.x - start[0], ob.y - start[1])
    return d, abs(math.degrees(float(wrap_angle(ob.yaw - start[2]))))


def _rounded(x: float, nd: int) -> float | None:
    return round(float(x), nd) if math.isfinite(x) else None


def clear_of_object(targets: np.ndarray, outline: np.ndarray, radius_m: float,
                    margin_m: float = 0.03) -> tuple[np.ndarray, float]:
    """Start poses moved (heading kept) just clear of the object where it is
    now: the swarm returns it to within 0.1 m, so a seeded start pose placed
    0.05 m from its outline at the exact start pose can lie under it.  Each
    blocked pose moves straight out from the object's nearest edge; (poses,
    the largest move in m)."""
    from .goto_pose import closest_on_segments
    from .model import outline_segments
    tg = np.array(targets, float).reshape(-1, 3)
    segs = outline_segments(outline)
    need = radius_m + margin_m
    cp = closest_on_segments(tg[:, :2], segs)
    d = np.hypot(*(tg[:, None, :2] - cp).transpose(2, 0, 1))
    k = np.argmin(d, axis=1)
    near = cp[np.arange(len(tg)), k]
    a, b = segs[:, 0], segs[:, 1]
    inside = np.all((b[None, :, 0] - a[None, :, 0]) * (tg[:, None, 1] - a[None, :, 1])
                    - (b[None, :, 1] - a[None, :, 1]) * (tg[:, None, 0] - a[None, :, 0]) >= 0, axis=1)
    shift = 0.0
    for i in range(len(tg)):
        di = float(d[i, k[i]])
        if di >= need and not inside[i]:
            continue
        out = tg[i, :2] - near[i]
        if inside[i] or np.hypot(*out) < 1e-9:       # from inside: out through the nearest edge
            e = b[k[i]] - a[k[i]]
            out = np.array([e[1], -e[0]])           # the outward normal of a ccw edge
        out = out / np.hypot(*out)
        new = near[i] + out * need
        shift = max(shift, float(np.hypot(*(new - tg[i, :2]))))
        tg[i, :2] = new
    return tg, shift


class Reset:
    """One reset on a trial's parts: ``frames`` (the pose source),
    ``io`` (robot I/O), ``new_clock()`` (a fresh clock per phase: the runner's
    time starts at 0), the trial's scenario ``scn`` (arena, object, robot spec,
    controller) and the robots' ``names``."""

    def __init__(self, frames: Callable[[], Frame | None], io, new_clock: Callable[[], object], scn,
                 names: list[str], settings: ResetSettings = ResetSettings(), calibration=None,
                 stale_after_s: float = 0.5, on_status: Callable[[dict], None] | None = None,
                 stopping: Callable[[], bool] = lambda: False):
        self.frames, self.io, self.new_clock, self.scn, self.names = frames, io, new_clock, scn, list(names)
        self.settings, self.calibration, self.stale_after_s = settings, calibration, stale_after_s
        self.on_status = on_status or (lambda st: None)
        self.stopping = stopping
        self.runner = None       # the swarm's return trial while it runs (stop / e-stop reach it)

    # ------------------------------------------------------------ object
    def _swarm_pass(self, goal, seed: int, timeout_s: float, stall_s: float | None = None,
                    step: str = "object by the swarm") -> tuple[float, str]:
        """One GRF trial with ``goal`` as the object's goal (delivered within
        the task's radius of it), at most ``timeout_s``; with ``stall_s``, it
        ends ("stalled") once the object has come no closer to the goal by
        ``PROGRESS_M`` for that long.  (seconds, ended by)."""
        from .builder import make_runner
        from .trial import TrialOptions
        back = dataclasses.replace(self.scn, goals=((float(goal[0]), float(goal[1])),), goal_change=None,
                                   failures=None, max_time_s=timeout_s)
        opts = TrialOptions(seed=seed, max_time_s=timeout_s, stale_after_s=self.stale_after_s)
        clock = self.new_clock()               # a wall clock starts at its first reading, after the warm-up
        runner = self.runner = make_runner(back, self.frames, self.io, clock, opts, self.names, self.calibration)
        best = {"d": math.inf, "t": 0.0}

        def tick(st):
            self.on_status(dict(st, phase="reset", step=step))
            d, t = st.get("distance_to_goal_m"), st.get("t", 0.0)
            if d is not None and d < best["d"] - PROGRESS_M:
                best.update(d=d, t=t)
            if stall_s is not None and t - best["t"] >= stall_s:
                runner.stop("stalled")
        runner.on_tick = tick
        if self.stopping():
            runner.stop("stopped")
        runner.warm_up()
        try:
            res = runner.run()
        finally:
            self.runner = None
        return float(clock.now()), res.ended_by

    def _swarm_return(self, start, seed: int) -> tuple[float, str, list[dict]]:
        """The object back by the swarm in up to ``return_passes`` passes
        within ``object_timeout_s`` in all.  A return pass aims
        ``return_aim_m`` beyond the start pose, on the line from the object
        to it, so that the task's delivery (within 0.1 m of its goal, reached
        from the object's side) stops the object at the start pose rather
        than 0.1 m short of it; a further pass only while the object is off by
        more than the tolerance.  A return pass that stalls (``stall_s``: the
        object's end against a wall, one robot pushing it alone while the
        others circle) is followed by an escape pass: a goal ``ESCAPE_M`` off
        at 45 deg to either side of the way back (alternately), which turns
        the object off the wall.  (seconds, how the last pass ended, the passes)."""
        s = self.settings
        t, how, passes, escapes = 0.0, "timeout", [], 0
        for k in range(s.return_passes):
            ob = _object_pose(self.frames())
            if ob is None:
                return t, "object not seen", passes
            off = np.array(start[:2]) - ob[:2]
            d = float(np.hypot(*off))
            left = s.object_timeout_s - t
            if d <= SWARM_TOLERANCE_M or left < 1.0:
                break
            u = off / max(d, 1e-9)
            escape = how == "stalled"
            if escape:
                a = math.radians(45.0) * (1 if escapes % 2 == 0 else -1)
                escapes += 1
                goal = ob[:2] + ESCAPE_M * np.array([u[0] * math.cos(a) - u[1] * math.sin(a),
                                                     u[0] * math.sin(a) + u[1] * math.cos(a)])
            else:
                goal = np.array(start[:2]) + u * s.return_aim_m
            goal = _inside_arena(goal, self.scn.arena, margin_m=DELIVERY_RADIUS_M)
            kind = "escape" if escape else "return"
            dt, how = self._swarm_pass(goal, (seed + k) % 2 ** 32, min(left, s.escape_s) if escape else left,
                                       None if escape else s.stall_s,
                                       step=f"object by the swarm ({kind} pass {k + 1})")
            t += dt
            e, _ = object_error(self.frames(), start)
            passes.append({"kind": kind, "goal": [round(float(v), 4) for v in goal],
                           "duration_s": round(dt, 3), "ended_by": how, "object_error_m": _rounded(e, 4)})
            if escape and how == "timeout":
                how = "escaped"             # an escape's end is its time: the next pass returns
            if how not in ("delivered", "stalled", "escaped"):
                break
        return t, how, passes

    def _operator_wait(self, start) -> tuple[float, str]:
        clock = self.new_clock()
        n = len(self.names)
        self.on_status({"phase": "waiting", "step": "object by the operator",
                        "waiting_for": f"the operator: put the object at x={start[0]:.3f} m, "
                                       f"y={start[1]:.3f} m, yaw={math.degrees(start[2]):.0f} deg "
                                       f"(within {OPERATOR_TOLERANCE_M * 100:.0f} cm)"})
        try:
            while True:
                if self.stopping():
                    return float(clock.now()), "stopped"
                d, _ = object_error(self.frames(), start)
                if math.isfinite(d) and d <= OPERATOR_TOLERANCE_M:
                    return float(clock.now()), "placed"
                if clock.now() >= self.settings.object_timeout_s:
                    return float(clock.now()), "timeout"
                self.io.command(np.zeros((n, 2), int))     # robots stay still while hands are in
                clock.tick()
        finally:
            self.io.stop_all()

    def _robots_to(self, robot_starts: np.ndarray, step: str):
        """The robots to ``robot_starts``, each moved just clear of the object
        where it is now: (the go-to-pose outcome, the largest such move, m)."""
        s = self.settings
        ob = _object_pose(self.frames())
        shift = 0.0
        if ob is not None:
            from .model import transform
            robot_starts, shift = clear_of_object(robot_starts, transform(self.scn.obj.outline, *ob),
                                                  self.scn.robot_spec.radius_m)
        out = drive_to_poses(self.frames, self.io, self.new_clock(), self.names, robot_starts, self.scn.arena,
                             self.scn.obj.outline, "object", self.scn.robot_spec, s.goto, self.calibration,
                             timeout_s=s.robots_timeout_s, stale_after_s=self.stale_after_s,
                             hold_limit_s=s.hold_limit_s, stopping=self.stopping,
                             on_tick=lambda st: self.on_status(dict(st, phase="reset", step=step)))
        return out, round(shift, 4)

    # --------------------------------------------------------------- run
    def run(self, object_start, robot_starts: np.ndarray, seed: int = 0) -> dict:
        """Reset for a run; the ``reset`` record of the run (ResetFailed when
        a tolerance is not reached in time)."""
        s = self.settings
        start = tuple(float(v) for v in object_start)
        tol = SWARM_TOLERANCE_M if s.by == "swarm" else OPERATOR_TOLERANCE_M
        rec = {"by": s.by, "object_tolerance_m": tol, "object_returned_by_swarm": None}
        d0, _ = object_error(self.frames(), start)
        rec["object_error_before_m"] = _rounded(d0, 4)
        t_obj, how = 0.0, "already there"
        if not (math.isfinite(d0) and d0 <= min(tol, OPERATOR_TOLERANCE_M)):
            if s.by == "swarm":
                t_obj, how, rec["swarm_passes"] = self._swarm_return(start, seed)
            else:
                t_obj, how = self._operator_wait(start)
        if self.stopping() or how in ("stopped", "estop"):
            raise ResetFailed("stopped during the reset", rec)
        d, yaw_deg = object_error(self.frames(), start)
        rec.update(object_error_m=_rounded(d, 4), object_yaw_error_deg=_rounded(yaw_deg, 2),
                   object_duration_s=round(t_obj, 3))
        if s.by == "swarm" and how != "already there":
            rec["object_returned_by_swarm"] = bool(math.isfinite(d) and d <= tol)
            if not rec["object_returned_by_swarm"]:
                rec["after_swarm"] = _poses_now(self.frames(), self.names)   # to replay the return
            if not rec["object_returned_by_swarm"] and s.operator_fallback and not self.stopping():
                # the swarm gave up: the robots first make way (to their start poses, which
                # are clear of the object's start), then a person is asked (page / CLI)
                park, _ = self._robots_to(robot_starts, "robots out of the operator's way")
                rec["parked_s"] = park.duration_s
                t_op, how = self._operator_wait(start)
                rec["operator_after_swarm_s"] = round(t_op, 3)
                t_obj += park.duration_s + t_op
                d, yaw_deg = object_error(self.frames(), start)
                rec.update(object_error_m=_rounded(d, 4), object_yaw_error_deg=_rounded(yaw_deg, 2),
                           object_duration_s=round(t_obj, 3))
        if not (math.isfinite(d) and d <= tol):
            where = f"{d:.3f} m" if math.isfinite(d) else "not seen"
            raise ResetFailed(f"reset: the object is {where} from its start pose after {t_obj:.0f} s "
                              f"({_who(s.by, rec)}; "
                              f"tolerance {tol:.2f} m)", rec)
        # (b) the robots to their seeded start poses (clear of the object where it is)
        out, rec["start_pose_shift_m"] = self._robots_to(robot_starts, "robots to their start poses")
        d, yaw_deg = object_error(self.frames(), start)    # the robots may have nudged it
        rec.update(robots_max_error_m=_rounded(out.max_position_error_m, 4),
                   robots_max_heading_error_deg=_rounded(out.max_heading_error_deg, 2),
                   robots_duration_s=out.duration_s, object_error_m=_rounded(d, 4),
                   object_yaw_error_deg=_rounded(yaw_deg, 2),
                   duration_s=round(t_obj + out.duration_s, 3))
        if not out.reached:
            worst = int(np.argmax(out.position_error_m)) if out.position_error_m else 0
            raise ResetFailed(f"reset: the robots did not reach their start poses ({out.reason} after "
                              f"{out.duration_s:.0f} s; {self.names[worst]} is "
                              f"{out.position_error_m[worst]:.3f} m / {out.heading_error_deg[worst]:.0f} deg "
                              f"off; tolerance {s.goto.position_tol_m * 100:.0f} cm, "
                              f"{math.degrees(s.goto.heading_tol_rad):.0f} deg)", rec)
        return rec

    def stop(self, reason: str = "stopped") -> None:
        r = self.runner
        if r is not None:
            r.stop(reason)

    def estop(self) -> None:
        r = self.runner
        if r is not None:
            r.estop()
