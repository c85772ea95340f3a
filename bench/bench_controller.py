"""One full controller tick (emulated sensing + MH sampling, all robots, one
``control_tick`` call) at N = 5, 20, 100, 1000 robots: the compiled kernel
against the authors' C++ core, and the numpy reference on the same scenes
and draws (the chosen velocities must be equal).

Scene set of issue 15: robots clustered round a 0.5 x 0.4 m box at yaw 0.3
(centre distances 0.3-1.5 m, uniform over the annulus' area), three small box
obstacles, a 4 x 4 m walled arena, goal (1.7, 0), spec simulation constants.

The ratio printed is **our time / the C++ time** (below 1: faster than the
C++; the goal of issue 25 is <= 0.40 at every N).  The C++ time is, by
default, the committed figure of the authors' core (g++ -O2, one thread) on
this machine kind: 0.15 / 0.7 / 4 / 85 ms (``CPP_MS``).  With ``--cpp PATH``
the bench runs that binary on the same scenes instead, in the same run: it is
called as ``PATH SCENES_FILE REPS`` and must print one line per scene, its
median milliseconds per tick.  SCENES_FILE is text: per scene a line
``n_robots n_segments goal_x goal_y``, then n_robots lines ``x y yaw vx vy``,
then n_segments lines ``ax ay bx by`` (the object's 4 edges first, then the
walls and obstacles).  No such binary is part of the project.

Per scene the kernel ticks run back to back (as a C++ loop would), then the
numpy ticks, the order alternating from scene to scene; wall-clock medians,
the spread (p10-p90) and the ticking thread's CPU time are printed with the
load average; exits 1 when a ratio exceeds the goal or velocities differ.

    python bench/bench_controller.py [--quick] [--cpp PATH]
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from hil import grf_kernel
from hil.grf_controller import GRFParams, draw
from hil.grf_tick import control_tick
from hil.model import Arena, outline_segments, rectangle, transform

CPP_MS = {5: 0.15, 20: 0.7, 100: 4.0, 1000: 85.0}   # the authors' C++ core, committed figures
GOAL_RATIO = 0.40                                   # our time / C++ time, at most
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
    _, dec = control_tick(pos, yaw, vel, obj, obs, GOAL, vel, params, draws=d, backend=backend)
    return (time.perf_counter() - t) * 1e3, (time.thread_time() - c) * 1e3, dec.velocities


def write_scenes(path: str, scenes) -> None:
    with open(path, "w") as f:
        for pos, yaw, vel, obj, obs in scenes:
            segs = np.concatenate([obj, obs])
            f.write(f"{len(pos)} {len(segs)} {GOAL[0]!r} {GOAL[1]!r}\n")
            for (x, y), h, (vx, vy) in zip(pos.tolist(), yaw.tolist(), vel.tolist()):
                f.write(f"{x!r} {y!r} {h!r} {vx!r} {vy!r}\n")
            for (a, b) in segs.tolist():
                f.write(f"{a[0]!r} {a[1]!r} {b[0]!r} {b[1]!r}\n")


def cpp_ms(binary: str, scenes, reps: int) -> float:
    """Median over scenes of the binary's median ms per tick."""
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "scenes.txt")
        write_scenes(path, scenes)
        p = subprocess.run([binary, path, str(reps)], capture_output=True, text=True, timeout=3600)
    if p.returncode != 0:
        raise RuntimeError(f"{binary} exited {p.returncode}: {p.stderr.strip()[-300:]}")
    per_scene = [float(x) for x in p.stdout.split()]
    if len(per_scene) != len(scenes):
        raise RuntimeError(f"{binary} printed {len(per_scene)} figures for {len(scenes)} scenes")
    return float(np.median(per_scene))


def build_kernels() -> None:
    """The kernels as a trial runs them: the ahead-of-time module built
    first (a no-op when it is), not in the background while timing."""
    import subprocess
    subprocess.run([sys.executable, "-m", "hil.grf_kernel_build", "--aot"], check=False, timeout=1800)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--cpp", metavar="PATH", default=None,
                    help="a binary of the authors' C++ core to run on the same scenes (see the docstring)")
    args = ap.parse_args()
    build_kernels()
    if not grf_kernel.available():
        print("bench_controller: numba is not importable, no kernel to time", file=sys.stderr)
        return 1
    if args.cpp is not None and not os.access(args.cpp, os.X_OK):
        print(f"bench_controller: --cpp {args.cpp}: not an executable file", file=sys.stderr)
        return 2
    params = GRFParams()
    print(f"kernels: {'ahead-of-time module' if grf_kernel.aot() is not None else 'jit (numba cache)'}")
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())} on {os.cpu_count()} cores")
    print(f"ratio = our kernel's median time / the C++ core's ({'measured now: ' + args.cpp if args.cpp else 'committed figures'}); "
          f"lower is faster; goal <= {GOAL_RATIO:.2f}")
    ok = True
    for n, cpp_committed in CPP_MS.items():
        n_scenes = 5 if n == 1000 else 20
        reps = (2 if n == 1000 else 10) if args.quick else (6 if n == 1000 else 40)
        scenes = [scene(n, seed) for seed in range(n_scenes)]
        rng = np.random.default_rng(1)
        one_tick("kernel", scenes[0], params, draw(rng, n, params))      # compile / load the cache
        tk, tn, ck, cn, ratio, same = [], [], [], [], [], True
        for k, sc in enumerate(scenes):
            draws = [draw(rng, n, params) for _ in range(reps)]
            order = ("kernel", "numpy") if k % 2 == 0 else ("numpy", "kernel")
            out = {b: [one_tick(b, sc, params, d) for d in draws] for b in order}
            tk += [o[0] for o in out["kernel"]]
            tn += [o[0] for o in out["numpy"]]
            ck += [o[1] for o in out["kernel"]]
            cn += [o[1] for o in out["numpy"]]
            same &= all(bool(np.array_equal(a[2], b[2])) for a, b in zip(out["kernel"], out["numpy"]))
            ratio.append(np.median([o[0] for o in out["kernel"]]) / np.median([o[0] for o in out["numpy"]]))
        med = float(np.median(tk))
        cpp = cpp_ms(args.cpp, scenes, reps) if args.cpp else cpp_committed
        r = med / cpp
        hit = r <= GOAL_RATIO
        ok &= hit and same
        print(f"N={n:4d}: kernel median {med:7.3f} ms (p10 {np.percentile(tk, 10):.3f}, p90 "
              f"{np.percentile(tk, 90):.3f}); C++ {cpp:.3f} ms; ours / C++ {r:.2f} "
              f"(goal <= {GOAL_RATIO:.2f}: {'met' if hit else 'MISSED'}); numpy median {np.median(tn):7.3f} ms, "
              f"kernel/numpy {np.median(ratio):.3f} (scenes {min(ratio):.3f}-{max(ratio):.3f}); "
              f"{len(tk)} ticks on {n_scenes} scenes; velocities equal: {same}", flush=True)
        print(f"        CPU time of the ticking thread: kernel median {np.median(ck):.3f} ms "
              f"(p90 {np.percentile(ck, 90):.3f}; ours / C++ {np.median(ck) / cpp:.2f}), numpy {np.median(cn):.3f} ms",
              flush=True)
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
