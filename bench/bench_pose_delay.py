"""Benchmark: how often the paper's controller stalls when its poses are old.

The camera end-to-end test (tests/test_lab_end_to_end.py::
test_camera_trial_after_a_delivered_one_starts_from_the_reset) timed out now
and then: its trials stalled about 0.2 m beside the goal.  The trial steers on
camera poses one camera latency plus up to a frame and a tick old; given poses
0.4 s old or more, the controller now and then pushes the object past the
goal's side, and the robots stay there.  This runs that test's scene (the lab
twin's default world: 5 robots, the 0.14 x 0.48 m object, goal 0.55 m ahead,
120 s) in the fallback, seeded, with every frame handed to the trial a fixed
number of ticks late, and counts the trials not delivered.

Goal: no stall with poses 0.2 s old (the test's camera latency; the frame and
the tick on top keep its poses under 0.4 s).  Exit status 1 when one stalls.

    python bench/bench_pose_delay.py [--quick] [--seeds N] [--delays-s 0,0.2,0.3,0.4,0.5,1.0]
"""
from __future__ import annotations

import argparse
import collections
import os
import sys
import time
from dataclasses import replace

import numpy as np

from hil.builder import ServedFrames, build_fallback
from hil.scenarios import get_scenario
from hil.trial import TrialOptions
from sim_fallback.lab_sim import default_world

GOAL = (0.1, 0.0)          # the test's goal: 0.55 m ahead of the object's start
MAX_TIME_S = 120.0
GOAL_DELAY_S = 0.2


def delayed(frames, ticks: int):
    """``frames`` handed out ``ticks`` calls late (the first ones repeat the first frame)."""
    q = collections.deque(maxlen=ticks + 1)

    def get():
        q.append(frames())
        return q[0]
    return get


def run(delay_s: float, seeds) -> list[tuple[int, str, float]]:
    scn = replace(get_scenario("real-robot"), goals=(GOAL,), max_time_s=MAX_TIME_S)
    world = default_world(5, 0)
    out = []
    for s in seeds:
        parts = build_fallback(scn, TrialOptions(seed=s, max_time_s=MAX_TIME_S), world=world)
        ticks = int(round(delay_s / parts.period_s))
        plant, names = parts.plant, parts.robot_names
        parts.frames = ServedFrames(delayed(lambda: plant.frame(names), ticks))
        with parts:
            r = parts.runner().run()
        out.append((s, r.ended_by, round(r.final_distance_m, 3)))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="20 seeds, delays 0.2 and 0.5 s")
    ap.add_argument("--seeds", type=int, default=60)
    ap.add_argument("--delays-s", default="0,0.2,0.3,0.4,0.5,1.0")
    a = ap.parse_args(argv)
    delays = [0.2, 0.5] if a.quick else [float(v) for v in a.delays_s.split(",")]
    seeds = range(20 if a.quick else a.seeds)
    load = os.getloadavg()[0]
    print(f"pose delay vs stalls: {len(seeds)} seeded fallback trials each, goal {GOAL}, "
          f"{MAX_TIME_S:.0f} s (load {load:.1f})")
    stalls_at_goal = None
    for d in delays:
        t0 = time.perf_counter()
        res = run(d, seeds)
        bad = [x for x in res if x[1] != "delivered"]
        far = [x[2] for x in bad]
        print(f"  poses {d:.1f} s old: {len(bad)}/{len(res)} not delivered"
              + (f" (final distance {min(far):.2f}-{max(far):.2f} m)" if far else "")
              + f"  [{time.perf_counter() - t0:.0f} s]")
        if abs(d - GOAL_DELAY_S) < 1e-9:
            stalls_at_goal = len(bad)
    if stalls_at_goal is None:
        print(f"goal: no stall with poses {GOAL_DELAY_S} s old -- not measured (add it to --delays-s)")
        return 0
    ok = stalls_at_goal == 0
    print(f"goal: no stall with poses {GOAL_DELAY_S} s old: {stalls_at_goal} -- {'met' if ok else 'MISSED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
