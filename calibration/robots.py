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

    def by_name(self) -> dict[str, RobotResult]:
        return {r.name: r for r in self.robots}

    def config_section(self) -> dict:
        return {r.name: r.config_entry() for r in self.robots}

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
        return "\n".join(lines)


def _moved(a, b, deg, m):
    """Did the marker pose change between a and b (None = not seen)?"""
    if a is None or b is None:
        return False
    return (abs(math.degrees(float(wrap_angle(b[2] - a[2])))) > deg
            or math.hypot(b[0] - a[0], b[1] - a[1]) > m)


def calibrate_robots(rig, plan: RoutinePlan = RoutinePlan(), names=None, progress: bool = False,
                     on_tick=None) -> RobotsCalibration:
    """Run the routine on every robot of ``rig`` (or ``names``).

    ``on_tick(done, total, robot)`` is called after every tick (a job's
    progress); an exception it raises (e.g. cancelled) ends the routine, with
    every robot stopped."""
    names = list(names or rig.robot_names)
    dt = rig.dt_s
    n_spin = max(1, int(round(plan.spin_s / dt)))
    n_pause = max(1, int(round(plan.pause_s / dt)))
    n_str = max(1, int(round(plan.straight_s / dt)))
    ticks_per_robot = n_spin + 3 * n_pause + 2 * n_str
    bar = None
    if progress:
        from hil.progress import progress_bar
        bar = progress_bar(total=ticks_per_robot * len(names), desc="calibrate robots", unit="tick")
    unassigned = set(rig.candidate_ids)
    results: list[RobotResult] = []
    warnings: list[str] = []
    t_start, poses = rig.observe()
    t_now = t_start
    done = [0]
    total = ticks_per_robot * len(names)
    try:
        for name in names:
            retries = int(getattr(rig, "link_retries", 0))
            for attempt in range(retries + 1):
                before_ids = set(unassigned)
                try:
                    if bar is not None:
                        bar.set_postfix_str(name)
                    ts, cmds, track, sent = [t_now], [], [dict(poses)], []

                    def run(cmd, n):
                        nonlocal t_now, poses
                        for _ in range(n):
                            t_now, poses = rig.step({name: cmd})
                            # when the command left (wall-time rigs), on the observations' time base
                            sent.append(getattr(rig, "last_command_t", None))
                            ts.append(t_now)
                            cmds.append(cmd)
                            track.append(dict(poses))
                            if bar is not None:
                                bar.update(1)
                            done[0] += 1
                            if on_tick is not None:
                                on_tick(done[0], total, name)

                    s = plan.spin_steps_per_s
                    run((-s, s), n_spin)
                    run((0, 0), n_pause)
                    # which marker turned?
                    before, after = track[0], track[-1]
                    turned, others = [], []
                    for mid in sorted(unassigned):
                        a = before.get(mid)
                        yaws = [p[mid][2] for p in track if mid in p]
                        if a is None or len(yaws) < 3:
                            continue
                        turned_rad = float(np.sum(np.abs(wrap_angle(np.diff(yaws)))))
                        if math.degrees(turned_rad) >= plan.min_turn_deg:
                            turned.append(mid)
                        elif _moved(a, after.get(mid), plan.moved_deg, plan.moved_m):
                            others.append(mid)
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
                    expected = (getattr(rig, "expected", None) or {}).get(name)
                    if expected is not None and mid != expected:
                        raise CalibrationError(f"driving robot {name!r} turned body {mid!r}, but the configuration "
                                               f"tracks it as {expected!r}: are two links or rigid bodies swapped?")
                    if others:
                        warnings.append(f"while {name} spun, markers {others} moved too")
                    unassigned.discard(mid)
                    # straight out and back, towards the freer side, from where
                    # the marker was last seen (the last pause frame may miss it)
                    last = next((p[mid] for p in reversed(track) if mid in p), None)
                    if last is None:
                        raise CalibrationError(f"robot {name!r}: its marker {mid!r} was lost from view")
                    x, y, yaw = last
                    dist = plan.straight_steps_per_s * rig.spec.metres_per_step * plan.straight_s
                    free = {sg: rig.clearance_m((x, y), (x + sg * dist * math.cos(yaw), y + sg * dist * math.sin(yaw)),
                                                exclude_id=mid) for sg in (1, -1)}
                    sign = max(free, key=free.get)
                    st = plan.straight_steps_per_s
                    n_go = n_str
                    if free[sign] < 0:
                        # shorten the run to the room there is
                        room = dist + free[sign]
                        if room < plan.min_straight_m:
                            warnings.append(f"{name}: little free room to drive straight ({room * 1000:.0f} mm)")
                            room = plan.min_straight_m
                        n_go = max(3, int(n_str * room / dist))
                    run((sign * st, sign * st), n_go)
                    run((0, 0), n_pause)
                    run((-sign * st, -sign * st), n_go)
                    run((0, 0), n_pause)
                    obs = np.array([p.get(mid, (np.nan, np.nan, np.nan)) for p in track], float)
                    t_cmd = np.array(sent, float) if sent and None not in sent else None
                    log = DriveLog(np.array(ts, float), np.array(cmds, float), obs, t_cmd)
                    try:
                        fit = fit_robot(log, rig.spec, height_m=rig.marker_height_m)
                    except ValueError as e:
                        raise CalibrationError(f"robot {name!r}: {e}") from None
                    results.append(RobotResult(name, mid, fit, log, sign))
                    break
                except LinkInterrupted as e:
                    unassigned = before_ids
                    if attempt == retries:
                        raise CalibrationError(f"robot {name!r}: {e} (tried {retries + 1} times)") from None
                    warnings.append(f"{name}: {e}; driven again")
                    t_now, poses = rig.recover()
    finally:
        rig.stop()
        if bar is not None:
            bar.close()
    for r in results:
        if r.fit.rms_position_mm > 3.0:
            warnings.append(f"{r.name}: the drive model fits its track poorly "
                            f"({r.fit.rms_position_mm:.1f} mm RMS): wheel slip or a collision?")
    return RobotsCalibration(results, t_now - t_start, warnings)
