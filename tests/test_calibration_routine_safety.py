"""The robot routine (calibration.robots) on a small kinematic rig: a marker
missing from the last pause frame, and the progress total the job divides by."""
from __future__ import annotations

import math

from calibration.robots import RoutinePlan, calibrate_robots
from hil.model import EPUCK1


class KinematicRig:
    """One differential-drive robot, its marker (id 7) on the wheel axis,
    seen perfectly every tick unless ``hide(tick)`` says otherwise."""

    def __init__(self, hide=lambda tick: False):
        self.robot_names, self.candidate_ids = ["r0"], [7]
        self.spec, self.dt_s, self.marker_height_m = EPUCK1, 0.1, 0.05
        self.pose = [0.0, 0.0, 0.3]
        self.t, self.ticks, self.stops, self.hide = 0.0, 0, 0, hide

    def _seen(self):
        return {} if self.hide(self.ticks) else {7: tuple(self.pose)}

    def observe(self):
        return self.t, self._seen()

    def step(self, commands):
        left, right = (v * self.spec.metres_per_step for v in commands.get("r0", (0, 0)))
        x, y, a = self.pose
        v, w = (left + right) / 2, (right - left) / self.spec.axle_m
        self.pose = [x + v * math.cos(a) * self.dt_s, y + v * math.sin(a) * self.dt_s, a + w * self.dt_s]
        self.t += self.dt_s
        self.ticks += 1
        return self.observe()

    def clearance_m(self, p, q, exclude_id=None):
        return 1.0

    def stop(self):
        self.stops += 1


def _ticks(plan=RoutinePlan(), dt=0.1):
    n = lambda s: max(1, int(round(s / dt)))      # noqa: E731
    return n(plan.spin_s), n(plan.pause_s), n(plan.straight_s)


def test_marker_missing_from_the_last_pause_frame_uses_its_last_seen_pose():
    n_spin, n_pause, _ = _ticks()
    rig = KinematicRig(hide=lambda tick: tick == n_spin + n_pause)    # the frame the straight run starts from
    res = calibrate_robots(rig)
    assert [r.marker_id for r in res.robots] == [7]
    assert rig.stops >= 1


def test_progress_total_stays_the_tick_count():
    n_spin, n_pause, n_str = _ticks()
    calls = []
    calibrate_robots(KinematicRig(), on_tick=lambda done, total, robot: calls.append((done, total)))
    totals = {t for _, t in calls}
    assert totals == {n_spin + 3 * n_pause + 2 * n_str}, totals
    assert calls[-1][0] == calls[-1][1]
