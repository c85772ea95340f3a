"""Controller tick (emulated sensing + MH sampling, all robots) at N = 20 and
N = 100 robots.  Goals: <= 5 ms and <= 30 ms (median).  Baseline in the same
run: the plain loop-per-robot oracle of the spec at N = 20 (ratio printed).

    python bench/bench_controller.py [--quick]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from hil.grf_controller import GRFParams, choose_velocities, draw  # noqa: E402
from hil.mocap_emulation import sense  # noqa: E402
from hil.model import Arena, outline_segments, rectangle, transform  # noqa: E402

GOALS_MS = {20: 5.0, 100: 30.0}


def scene(n: int, seed: int = 0):
    """n robots in a ring 0.3-0.8 m around a 0.4 x 0.5 m object in a 4 x 4 m arena."""
    rng = np.random.default_rng(seed)
    arena = Arena(4.0, 4.0)
    obj = transform(rectangle(0.4, 0.5), 0.0, 0.0, 0.3)
    ang = rng.uniform(0, 2 * np.pi, n)
    rad = rng.uniform(0.3, 0.8, n)
    pos = np.c_[rad * np.cos(ang), rad * np.sin(ang)]
    yaw = rng.uniform(-np.pi, np.pi, n)
    vel = rng.uniform(-0.06, 0.06, (n, 2))
    return pos, yaw, vel, outline_segments(obj), arena.obstacle_segments()


def time_ticks(n: int, reps: int, params: GRFParams, choose) -> list[float]:
    """Wall ms of sensing + ``choose(sensing, velocities, draws)`` per tick."""
    pos, yaw, vel, obj, obs = scene(n)
    rng = np.random.default_rng(1)
    out = []
    for _ in range(reps):
        t = time.perf_counter()
        s = sense(pos, yaw, vel, obj, obs, (1.7, 0.0), params.sensing_radius_m)
        choose(s, vel, draw(rng, n, params))
        out.append((time.perf_counter() - t) * 1e3)
    return out


def tick_ms(n: int, reps: int, params: GRFParams) -> list[float]:
    return time_ticks(n, reps, params, lambda s, v, d: choose_velocities(s, v, params, draws=d))


def oracle_ms(n: int, reps: int, params: GRFParams) -> list[float]:
    import grf_oracle
    return time_ticks(n, reps, params, lambda s, v, d: grf_oracle.choose(s, v, params, d.noise, d.uniform))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    params = GRFParams()
    reps = 30 if args.quick else 200
    ok = True
    tick_ms(20, 5, params)  # warm up
    base = np.median(oracle_ms(20, 2 if args.quick else 5, params))
    for n, goal in GOALS_MS.items():
        ts = tick_ms(n, reps if n <= 20 else reps // 4, params)
        med, p90 = np.median(ts), np.percentile(ts, 90)
        hit = med <= goal
        ok &= hit
        extra = f", {base / med:.0f}x faster than the loop oracle ({base:.0f} ms)" if n == 20 else ""
        print(f"controller tick N={n:3d}: median {med:.2f} ms, p90 {p90:.2f} ms "
              f"(goal <= {goal} ms: {'met' if hit else 'MISSED'}){extra}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
