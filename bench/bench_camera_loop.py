"""Camera frame -> wheel commands for 20 robots: ArUco tracking, floor poses,
emulated sensing, the GRF controller, wheel mapping and the hand-off of every
robot's command to its link (threaded loopback links to virtual e-pucks, as
on hardware).  Goal: p99 <= 40 ms per frame.  Frames are 1920x1080 renders of
a 20-robot fallback run (rendered before timing).

    python bench/bench_camera_loop.py [--quick]
"""
from __future__ import annotations

import argparse
import sys
import time

import cv2
import numpy as np

from hil.camera_tracking import CameraPoseStream
from hil.fallback import build_plant
from hil.grf_controller import choose_velocities
from hil.link_io import open_fallback_links
from hil.mocap_emulation import sense
from hil.model import outline_segments, transform
from hil.scenarios import get_scenario
from hil.wheel_mapping import holonomic_to_steps

GOAL_P99_MS = 40.0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    scn = get_scenario("real-robot", n_robots=20)
    plant = build_plant(scn, 0)
    cam = CameraPoseStream(plant, scn, seed=0)
    n_frames = 10 if args.quick else 40
    images = []
    rng = np.random.default_rng(0)
    for _ in range(n_frames):               # robots drive about between frames
        plant.set_all_wheel_speeds(rng.integers(-400, 800, (plant.n, 2)))
        plant.step(0.5)
        images.append((plant.time_s, cam.camera.render(plant.frame(cam.names))))
    io = open_fallback_links(plant, "loopback", "epuck1-binary", lockstep=False)
    P = scn.params
    obstacles = scn.arena.obstacle_segments()
    v = np.zeros((plant.n, 2))
    ctrl_rng = np.random.default_rng(1)
    times = []
    reps = 3 if args.quick else 5
    try:
        for _ in range(reps):
            for t, img in images:
                t0 = time.perf_counter()
                frame = cam.tracker.process(img, t)
                pos = np.array([(frame.bodies[n].x, frame.bodies[n].y) for n in cam.names])
                yaw = np.array([frame.bodies[n].yaw for n in cam.names])
                ob = frame.bodies["object"]
                segs = outline_segments(transform(scn.obj.outline, ob.x, ob.y, ob.yaw))
                s = sense(pos, yaw, v, segs, obstacles, scn.goals[0], P.sensing_radius_m)
                v = choose_velocities(s, v, P, ctrl_rng).velocities
                steps = holonomic_to_steps(v, yaw, scn.robot_spec, scn.mapping, P.vmax_mps)
                io.command(steps)
                times.append((time.perf_counter() - t0) * 1e3)
    finally:
        io.close()
    med, p99 = np.median(times), np.percentile(times, 99)
    ok = p99 <= GOAL_P99_MS
    print(f"camera frame -> wheel commands, 20 robots, 1920x1080: median {med:.1f} ms, p99 {p99:.1f} ms "
          f"over {len(times)} frames (goal p99 <= {GOAL_P99_MS:.0f} ms: {'met' if ok else 'MISSED'})")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
