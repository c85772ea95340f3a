"""One full controller tick (emulated sensing + MH sampling, all robots) at
N = 5, 20, 100, 1000 robots, compiled kernel and numpy reference interleaved
in one run (tick by tick, same scenes, same draws).

Scene set of issue 15: robots clustered round a 0.5 x 0.4 m box at yaw 0.3
(centre distances 0.3-1.5 m, uniform over the annulus' area), three small box
obstacles, a 4 x 4 m walled arena, goal (1.7, 0), spec simulation constants.
Goals (kernel median): <= 0.15 / 0.7 / 4 / 85 ms, the authors' C++ core
(g++ -O2, one thread) on this machine kind.  Prints the medians, the spread
(p10-p90), the kernel / numpy ratio per N with its spread over scenes, and
the ticking thread's CPU time (what a tick costs when the machine is shared);
exits 1 when a goal (on the wall-clock median) is missed.

    python bench/bench_controller.py [--quick]
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from hil import grf_kernel
from hil.grf_controller import GRFParams, choose_velocities, draw
from hil.mocap_emulation import sense
from hil.model import Arena, outline_segments, rectangle, transform

GOALS_MS = {5: 0.15, 20: 0.7, 100: 4.0, 1000: 85.0}
GOAL = (1.7, 0.0)
OBSTACLES = ((-1.2, 1.1, 0.4), (1.0, -1.2, 1.1), (1.3, 1.2, -0.5))   # (x, y, yaw) of 0.2 x 0.2 m boxes


def scene(n: int, seed: int):
    rng = np.random.default_rng(seed)
    arena = Arena(4.0, 4.0, tuple(transform(rectangle(0.2, 0.2), *o) for o in OBSTACLES))
    obj = transform(rectangle(0.5, 0.4), 0.0, 0.0, 0.3)
    ang = rng.uniform(0, 2 * np.pi, n)
    rad = np.sqrt(rng.uniform(0.3 ** 2, 1.5 ** 2, n))
    pos = np.c_[rad * np.cos(ang), rad * np.sin(ang)]
    yaw = rng.uniform(-np.pi, np.pi, n)
    vel = rng.uniform(-0.06, 0.06, (n, 2))
    return pos, yaw, vel, outline_segments(obj), arena.obstacle_segments()


def one_tick(backend, sc, params, d):
    """(wall ms, CPU ms of this thread, chosen velocities) of one tick."""
    pos, yaw, vel, obj, obs = sc
    t, c = time.perf_counter(), time.thread_time()
    s = sense(pos, yaw, vel, obj, obs, GOAL, params.sensing_radius_m, backend=backend)
    dec = choose_velocities(s, vel, params, draws=d, backend=backend)
    return (time.perf_counter() - t) * 1e3, (time.thread_time() - c) * 1e3, dec.velocities


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    if not grf_kernel.available():
        print("bench_controller: numba is not importable, no kernel to time", file=sys.stderr)
        return 1
    params = GRFParams()
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())} on {os.cpu_count()} cores")
    ok = True
    for n, goal in GOALS_MS.items():
        n_scenes = 5 if n == 1000 else 20
        reps = (2 if n == 1000 else 10) if args.quick else (6 if n == 1000 else 40)
        scenes = [scene(n, seed) for seed in range(n_scenes)]
        rng = np.random.default_rng(1)
        one_tick("kernel", scenes[0], params, draw(rng, n, params))      # compile / load the cache
        tk, tn, ck, cn, ratio, same = [], [], [], [], [], True
        for sc in scenes:
            ks, ns = [], []
            for r in range(reps):
                d = draw(rng, n, params)
                # alternate the order so that neither path always runs first
                order = ("kernel", "numpy") if r % 2 == 0 else ("numpy", "kernel")
                out = {b: one_tick(b, sc, params, d) for b in order}
                ks.append(out["kernel"][0])
                ns.append(out["numpy"][0])
                ck.append(out["kernel"][1])
                cn.append(out["numpy"][1])
                same &= bool(np.abs(out["kernel"][2] - out["numpy"][2]).max() <= 1e-12)
            tk += ks
            tn += ns
            ratio.append(np.median(ks) / np.median(ns))
        med = float(np.median(tk))
        hit = med <= goal
        ok &= hit and same
        print(f"N={n:4d}: kernel median {med:7.3f} ms (p10 {np.percentile(tk, 10):.3f}, p90 "
              f"{np.percentile(tk, 90):.3f}); numpy median {np.median(tn):7.3f} ms (p10 "
              f"{np.percentile(tn, 10):.3f}, p90 {np.percentile(tn, 90):.3f}); kernel/numpy "
              f"{np.median(ratio):.3f} (scenes: {min(ratio):.3f}-{max(ratio):.3f}); "
              f"{len(tk)} ticks on {n_scenes} scenes; velocities equal: {same}; "
              f"goal <= {goal} ms: {'met' if hit else 'MISSED'}", flush=True)
        print(f"        CPU time of the ticking thread: kernel median {np.median(ck):.3f} ms "
              f"(p90 {np.percentile(ck, 90):.3f}), numpy {np.median(cn):.3f} ms; ratio "
              f"{np.median(ck) / np.median(cn):.3f}", flush=True)
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
