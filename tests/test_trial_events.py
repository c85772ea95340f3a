"""Events in every trial record (link_lost, link_restored, pose_stale,
pose_restored, held, released) with their times, and every tick recorded,
including the ticks where robots are held for a missing object pose."""
from __future__ import annotations

import dataclasses

import numpy as np

from hil.clock import SimClock
from hil.fallback import DirectPlantIO, build_plant, run_fallback_trial
from hil.scenarios import get_scenario
from hil.trial import TrialOptions, TrialRunner


class FlakyIO(DirectPlantIO):
    """Direct plant I/O whose robot 1 reports a lost link for a while."""

    def __init__(self, plant, clock, lost_from, lost_to):
        super().__init__(plant)
        self.clock, self.lost_from, self.lost_to = clock, lost_from, lost_to

    def lost(self):
        out = np.zeros(self.plant.n, bool)
        out[1] = self.lost_from <= self.clock.now() < self.lost_to
        return out


def runner(scn, frames=None, io_factory=None, max_time_s=8.0):
    plant = build_plant(scn, 0)
    clock = SimClock(0.1, plant.step)
    io = io_factory(plant, clock) if io_factory else DirectPlantIO(plant)
    r = TrialRunner(scn, frames(plant, clock) if frames else plant.frame, io, clock,
                    TrialOptions(seed=0, max_time_s=max_time_s))
    return r


def hide_object(plant, clock, t0=4.5, t1=5.1):
    def frames():
        f = plant.frame()
        if t0 <= clock.now() < t1 - 1e-9:
            f = dataclasses.replace(f, bodies={k: v for k, v in f.bodies.items() if k != "object"})
        return f
    return frames


def test_every_tick_is_recorded_while_the_object_pose_is_missing():
    scn = get_scenario("real-robot")
    r = runner(scn, frames=hide_object)
    statuses = []
    r.on_tick = lambda st: statuses.append(dict(st))
    res = r.run()
    ts = [round(m.t, 6) for m in res.ticks]
    # no jump from 4.5 to 5.1: a row every 0.1 s
    assert np.allclose(np.diff(ts), 0.1), ts
    assert [round(s["t"], 6) for s in statuses] == ts
    held = [s for s in statuses if s["object"] is None]
    assert [round(s["t"], 1) for s in held] == [4.5, 4.6, 4.7, 4.8, 4.9, 5.0]
    assert all(set(s["states"]) == {"held"} for s in held)
    assert all(np.isnan(m.distance_to_goal_m) for m in res.ticks if 4.45 < m.t < 5.05)
    kinds = [(e["kind"], e["robots"], e["why"], e["t"]) for e in res.events]
    names = [f"r{i}" for i in range(scn.n_robots)]
    assert kinds == [("pose_stale", ["object"], "", 4.5), ("held", names, "object pose missing", 4.5),
                     ("pose_restored", ["object"], "", 5.1), ("released", names, "", 5.1)]
    # the events travel with their tick's status (the trial record writes them)
    with_events = [s for s in statuses if s.get("events")]
    assert [round(s["t"], 1) for s in with_events] == [4.5, 5.1]


def test_link_loss_and_restore_are_events_with_times_and_the_robot_is_held():
    scn = get_scenario("real-robot")
    r = runner(scn, io_factory=lambda p, c: FlakyIO(p, c, 2.0, 4.0))
    res = r.run()
    ev = [(e["kind"], e["robots"], e["why"], e["t"]) for e in res.events]
    assert ev == [("link_lost", ["r1"], "", 2.0), ("held", ["r1"], "link lost", 2.0),
                  ("link_restored", ["r1"], "", 4.0), ("released", ["r1"], "", 4.0)]
    assert TrialRunner.event_text(res.events[1]) == "held: r1 (link lost)"
    assert res.summary() and "events" not in res.summary()


def test_fallback_results_unchanged_and_no_events():
    scn = get_scenario("real-robot")
    a = run_fallback_trial(scn, TrialOptions(seed=2, max_time_s=20))
    assert a.events == []
    b = run_fallback_trial(scn, TrialOptions(seed=2, max_time_s=20))
    sa, sb = a.summary(), b.summary()
    sa.pop("wall_time_s"), sb.pop("wall_time_s")
    assert sa == sb
