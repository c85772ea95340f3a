"""The automated robot calibration routine, through the link and the tracker.

For each robot (by link name), with every other robot stopped:

1. **spin in place** (left wheel back, right wheel forward): the marker that
   turns is this robot's (identification: robot <-> marker id, no prior
   mapping needed); the marker circles around the wheel axis (offset) at a
   rate set by the wheel factors and the axle;
2. **drive straight** out and back along the marker's heading (the side with
   more free room first): direction of travel -> heading offset, speed ->
   mean wheel factor, curvature -> left / right difference.

Then :func:`calibration.robot_fit.fit_robot` fits all unknowns to the whole
track at once.  A robot whose marker does not move (or if several move) is
a :class:`CalibrationError`: the robots are stopped and nothing is written.

Before any robot is driven, every robot in view must have free room around
it (:attr:`RoutinePlan.min_free_m` beyond the clearance margin, from the
other robots, the object and the walls): robots bunched at the object, as a
trial leaves them, are refused with the names of the robots too close.  A
result is then checked (:func:`quality_problems`, bounds from the lab file's
``calibration_checks``): axle within the tolerance of the spec's, wheel
factors inside the band, fit residual under the bound, and no other body
(robot or object) moved while this robot drove (it touched one).  A result
that fails is kept out of :meth:`RobotsCalibration.config_section` and named
by :meth:`RobotsCalibration.failure`: callers write only the others and end
failed.

Timing (10 Hz): spin 2.5 s, straight 1.5 s out + 1.5 s back, a 0.5 s pause
after each (the robot at rest: poses that no timing jitter blurs): ~7.5 s of
driving per robot.  On wall time the rig reports when each command left
(``rig.last_command_t``); the fit times the drive from those, not from when
the frames were read.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hil.model import wrap_angle
from hil.wheel_mapping import WheelCalibration

from .errors import CalibrationError, LinkInterrupted
from .lab_config import mount_to_dict, wheels_to_dict
from .robot_fit import DriveLog, RobotFit, fit_robot

__all__ = ["RoutinePlan", "RobotResult", "RobotsCalibration", "calibrate_robots"]


@dataclass(frozen=True)
class RoutinePlan:
    spin_steps_per_s: int = 300
    spin_s: float = 2.5
    straight_steps_per_s: int = 600
    straight_s: float = 1.5
    pause_s: float = 0.5
    min_turn_deg: float = 20.0      # identification: the driven marker must turn this much
    moved_deg: float = 5.0          # ... and no other marker may turn / move more than
    moved_m: float = 0.01
    min_straight_m: float = 0.04
    min_free_m: float = 0.04        # free room around each robot before driving (beyond the 2 cm margin)


@dataclass
class RobotResult:
    name: str
    marker_id: int | str          # the body that turned: a marker id, or a rigid-body name
    fit: RobotFit
    log: DriveLog = field(repr=False)
    straight_sign: int = 1

    def config_entry(self) -> dict:
        """This robot's part of the lab configuration (:func:`hil.lab_config.with_robot_results`)."""
        cal = wheels_to_dict(self.fit.wheels)
        cal["fit_rms_position_mm"] = round(min(self.fit.rms_position_mm, 1000.0), 3)
        cal["fit_rms_heading_deg"] = round(min(self.fit.rms_heading_deg, 360.0), 3)
        entry = {"marker_mount": mount_to_dict(self.fit.mount), "calibration": cal}
        if isinstance(self.marker_id, (int, np.integer)):
            entry["marker_id"] = int(self.marker_id)
        return entry


@dataclass
class RobotsCalibration:
    robots: list[RobotResult]
    sim_time_s: float
    warnings: list[str] = field(default_factory=list)
    rejected: dict[str, list[str]] = field(default_factory=dict)   # robot -> the checks it failed

    def by_name(self) -> dict[str, RobotResult]:
        return {r.name: r for r in self.robots}

    def config_section(self) -> dict:
        """The results to write: every robot that passed its checks."""
        return {r.name: r.config_entry() for r in self.robots if r.name not in self.rejected}

    def failure(self) -> str | None:
        """One line naming every rejected robot and its failed checks (None: all passed)."""
        if not self.rejected:
            return None
        bad = "; ".join(f"{n}: {', '.join(why)}" for n, why in self.rejected.items())
        kept = [r.name for r in self.robots if r.name not in self.rejected]
        return (f"robot calibration failed its checks, not written for {', '.join(self.rejected)} "
                f"({bad}); {'written for ' + ', '.join(kept) if kept else 'nothing written'}")

    def mounts(self) -> dict:
        return {r.name: r.fit.mount for r in self.robots}

    def wheels(self, names) -> list[WheelCalibration]:
        d = self.by_name()
        return [d[n].fit.wheels if n in d else WheelCalibration() for n in names]

    def report(self) -> str:
        lines = [f"{'robot':6s} {'marker':>6s} {'off x mm':>9s} {'off y mm':>9s} {'head deg':>9s} "
                 f"{'left f':>7s} {'right f':>7s} {'axle mm':>8s} {'fit mm':>7s}"]
        for r in self.robots:
            s = r.fit.summary()
            lines.append(f"{r.name:6s} {str(r.marker_id):>6s} {s['offset_x_mm']:9.2f} {s['offset_y_mm']:9.2f} "
                         f"{s['heading_offset_deg']:9.2f} {s['left_factor']:7.4f} {s['right_factor']:7.4f} "
                         f"{s['axle_mm']:8.2f} {s['fit_rms_position_mm']:7.2f}")
        lines += [f"WARNING: {w}" for w in self.warnings]
        lines += [f"REJECTED {n}: {', '.join(why)}" for n, why in self.rejected.items()]
        return "\n".join(lines)


def quality_problems(fit: RobotFit, spec, checks=None) -> list[str]:
    """The checks ``fit`` fails (empty: it may be written).  ``checks``: the lab
    file's ``calibration_checks`` (default bounds when None)."""
    from hil.lab_config import CalibrationChecksModel
    c = checks if checks is not None else CalibrationChecksModel()
    out = []
    axle, want = fit.wheels.axle_m, spec.axle_m
    if abs(axle / want - 1) > c.axle_tolerance:
        out.append(f"axle {1000 * axle:.1f} mm is {100 * abs(axle / want - 1):.0f} % off the spec's "
                   f"{1000 * want:.1f} mm (limit {100 * c.axle_tolerance:.0f} %)")
    for side, f in (("left", fit.wheels.left_factor), ("right", fit.wheels.right_factor)):
        if not (c.wheel_factor_min <= f <= c.wheel_factor_max):
            out.append(f"{side} wheel factor {f:.3f} outside [{c.wheel_factor_min:g}, {c.wheel_factor_max:g}]")
    if not fit.rms_position_mm <= c.max_fit_rms_mm:
        out.append(f"fit residual {fit.rms_position_mm:.1f} mm RMS over {c.max_fit_rms_mm:g} mm")
    return out


def _object_pose(rig):
    f = getattr(rig, "last_frame", None)
    b = None if f is None else f.bodies.get("object")
    return (b.x, b.y, b.yaw) if b is not None and b.valid else None


def _settled(seq):
    """A body's pose at one end of a run: the median of its first three sightings."""
    seen = [p for p in seq if p is not None][:3]
    if not seen:
        return None
    a = np.array(seen, float)
    return float(np.median(a[:, 0])), float(np.median(a[:, 1])), float(np.median(a[:, 2]))


def touched(track, objects, mid, plan: RoutinePlan) -> list[str]:
    """Bodies other than ``mid`` that moved between the start and the end of
    a robot's run (it touched them, or something else moved them)."""
    out = []
    bodies = {k: [p.get(k) for p in track] for k in set().union(*track) if k != mid}
    bodies["object"] = list(objects)
    for k, seq in sorted(bodies.items(), key=lambda kv: str(kv[0])):
        a, b = _settled(seq), _settled(seq[::-1])
        if _moved(a, b, plan.moved_deg, plan.moved_m):
            out.append(f"{'the object' if k == 'object' else 'body ' + repr(k)} moved "
                       f"{1000 * math.hypot(b[0] - a[0], b[1] - a[1]):.0f} mm")
    return out


def crowded(rig, poses, plan: RoutinePlan) -> list[str]:
    """Robots in view without ``plan.min_free_m`` of room around them (see module doc)."""
    names = {v: k for k, v in (getattr(rig, "expected", None) or {}).items()}
    out = []
    for mid, (x, y, _) in sorted(poses.items(), key=lambda kv: str(kv[0])):
        free = rig.clearance_m((x, y), (x, y), exclude_id=mid)
        if free < plan.min_free_m:
            who = names.get(mid, f"marker {mid}")
            out.append(f"{who} ({max(0.0, 1000 * free):.0f} mm)")
    return out


def _moved(a, b, deg, m):
    """Did the marker pose change between a and b (None = not seen)?"""
    if a is None or b is None:
        return False
    return (abs(math.degrees(float(wrap_angle(b[2] - a[2])))) > deg
            or math.hypot(b[0] - a[0], b[1] - a[1]) > m)


@dataclass
class _Track:
    """What one robot's drive recorded, tick by tick."""
    ts: list
    track: list
    objects: list
    cmds: list = field(default_factory=list)
    sent: list = field(default_factory=list)

    def log(self, mid) -> DriveLog:
        obs = np.array([p.get(mid, (np.nan, np.nan, np.nan)) for p in self.track], float)
        t_cmd = np.array(self.sent, float) if self.sent and None not in self.sent else None
        return DriveLog(np.array(self.ts, float), np.array(self.cmds, float), obs, t_cmd)


class _Routine:
    """One run of the routine over the robots of a rig (see module doc)."""

    def __init__(self, rig, plan: RoutinePlan, names, progress: bool, on_tick):
        self.rig, self.plan, self.on_tick = rig, plan, on_tick
        dt = rig.dt_s
        self.n_spin = max(1, int(round(plan.spin_s / dt)))
        self.n_pause = max(1, int(round(plan.pause_s / dt)))
        self.n_str = max(1, int(round(plan.straight_s / dt)))
        self.total = (self.n_spin + 3 * self.n_pause + 2 * self.n_str) * len(names)
        self.done = 0
        self.bar = None
        if progress:
            from hil.progress import progress_bar
            self.bar = progress_bar(total=self.total, desc="calibrate robots", unit="tick")
        self.t_now, self.poses = rig.observe()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()

    def refuse_crowded(self) -> None:
        tight = crowded(self.rig, self.poses, self.plan)
        if tight:
            gap = 1000 * (2 * getattr(self.rig, "robot_radius_m", 0.035) + 0.02)
            raise CalibrationError(
                f"robots too close to drive the calibration: {', '.join(tight)} of free room, each needs "
                f"{1000 * self.plan.min_free_m:.0f} mm beyond {gap:.0f} mm between robot centres (and from the "
                "object and the walls): spread them out (or reset the lab twin); nothing driven, nothing written")

    def _run(self, rec: _Track, name: str, cmd, n: int) -> None:
        for _ in range(n):
            self.t_now, self.poses = self.rig.step({name: cmd})
            # when the command left (wall-time rigs), on the observations' time base
            rec.sent.append(getattr(self.rig, "last_command_t", None))
            rec.ts.append(self.t_now)
            rec.cmds.append(cmd)
            rec.track.append(dict(self.poses))
            rec.objects.append(_object_pose(self.rig))
            if self.bar is not None:
                self.bar.update(1)
            self.done += 1
            if self.on_tick is not None:
                self.on_tick(self.done, self.total, name)

    def _turned(self, name: str, track, unassigned):
        """The one unassigned marker that turned while ``name`` spun."""
        before = track[0]
        turned = []
        for mid in sorted(unassigned):
            yaws = [p[mid][2] for p in track if mid in p]
            if before.get(mid) is None or len(yaws) < 3:
                continue
            if math.degrees(float(np.sum(np.abs(wrap_angle(np.diff(yaws)))))) >= self.plan.min_turn_deg:
                turned.append(mid)
        if not turned:
            seen = sorted(m for m in unassigned if m in before)
            raise CalibrationError(
                f"robot {name!r} did not move when driven: no unassigned robot marker turned "
                f"(markers in view: {seen}); check that it is switched on, its link, and that "
                "its marker is visible")
        if len(turned) > 1:
            raise CalibrationError(f"driving robot {name!r} turned several markers {turned}; "
                                   "is another robot moving or being pushed?")
        mid = turned[0]
        expected = (getattr(self.rig, "expected", None) or {}).get(name)
        if expected is not None and mid != expected:
            raise CalibrationError(f"driving robot {name!r} turned body {mid!r}, but the configuration "
                                   f"tracks it as {expected!r}: are two links or rigid bodies swapped?")
        return mid

    def _straight(self, name: str, mid, track) -> tuple[int, int]:
        """Which way to drive straight (the freer side) and for how many ticks."""
        # from where the marker was last seen (the last pause frame may miss it)
        last = next((p[mid] for p in reversed(track) if mid in p), None)
        if last is None:
            raise CalibrationError(f"robot {name!r}: its marker {mid!r} was lost from view")
        x, y, yaw = last
        plan = self.plan
        dist = plan.straight_steps_per_s * self.rig.spec.metres_per_step * plan.straight_s
        free = {sg: self.rig.clearance_m((x, y), (x + sg * dist * math.cos(yaw), y + sg * dist * math.sin(yaw)),
                                         exclude_id=mid) for sg in (1, -1)}
        sign = max(free, key=free.get)
        if free[sign] >= 0:
            return sign, self.n_str
        room = dist + free[sign]                 # shorten the run to the room there is
        if room < plan.min_straight_m:
            raise CalibrationError(
                f"robot {name!r}: no room to drive straight ({max(0.0, room) * 1000:.0f} mm "
                f"free, needs {plan.min_straight_m * 1000:.0f}); something moved next to it")
        return sign, max(3, int(self.n_str * room / dist))

    def drive(self, name: str, unassigned: set, checks) -> tuple[RobotResult, list[str]]:
        """Spin, identify, straight out and back, fit; the result and the checks it fails."""
        if self.bar is not None:
            self.bar.set_postfix_str(name)
        rec = _Track([self.t_now], [dict(self.poses)], [_object_pose(self.rig)])
        s, st = self.plan.spin_steps_per_s, self.plan.straight_steps_per_s
        self._run(rec, name, (-s, s), self.n_spin)
        self._run(rec, name, (0, 0), self.n_pause)
        mid = self._turned(name, rec.track, unassigned)
        unassigned.discard(mid)
        sign, n_go = self._straight(name, mid, rec.track)
        for cmd, n in (((sign * st, sign * st), n_go), ((0, 0), self.n_pause),
                       ((-sign * st, -sign * st), n_go), ((0, 0), self.n_pause)):
            self._run(rec, name, cmd, n)
        log = rec.log(mid)
        try:
            fit = fit_robot(log, self.rig.spec, height_m=self.rig.marker_height_m)
        except ValueError as e:
            raise CalibrationError(f"robot {name!r}: {e}") from None
        bad = quality_problems(fit, self.rig.spec, checks)
        hit = touched(rec.track, rec.objects, mid, self.plan)
        if hit:
            bad.append("touched another body while driven (" + "; ".join(hit) + ")")
        return RobotResult(name, mid, fit, log, sign), bad


def calibrate_robots(rig, plan: RoutinePlan = RoutinePlan(), names=None, progress: bool = False,
                     on_tick=None, checks=None) -> RobotsCalibration:
    """Run the routine on every robot of ``rig`` (or ``names``).

    ``on_tick(done, total, robot)`` is called after every tick (a job's
    progress); an exception it raises (e.g. cancelled) ends the routine, with
    every robot stopped.  ``checks``: the lab file's ``calibration_checks``
    (see :func:`quality_problems`)."""
    names = list(names or rig.robot_names)
    routine = _Routine(rig, plan, names, progress, on_tick)
    t_start = routine.t_now
    unassigned = set(rig.candidate_ids)
    results: list[RobotResult] = []
    warnings: list[str] = []
    rejected: dict[str, list[str]] = {}
    try:
        routine.refuse_crowded()
        for name in names:
            retries = int(getattr(rig, "link_retries", 0))
            for attempt in range(retries + 1):
                before_ids = set(unassigned)
                try:
                    result, bad = routine.drive(name, unassigned, checks)
                    results.append(result)
                    if bad:
                        rejected[name] = bad
                    break
                except LinkInterrupted as e:
                    unassigned.clear()
                    unassigned.update(before_ids)
                    if attempt == retries:
                        raise CalibrationError(f"robot {name!r}: {e} (tried {retries + 1} times)") from None
                    warnings.append(f"{name}: {e}; driven again")
                    routine.t_now, routine.poses = rig.recover()
    finally:
        rig.stop()
        routine.close()
    for r in results:
        if r.fit.rms_position_mm > 3.0 and r.name not in rejected:
            warnings.append(f"{r.name}: the drive model fits its track poorly "
                            f"({r.fit.rms_position_mm:.1f} mm RMS): wheel slip or a collision?")
    return RobotsCalibration(results, routine.t_now - t_start, warnings, rejected)
