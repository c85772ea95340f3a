"""Motive CSV parse speed with 10 rigid bodies.

Generates a synthetic Motive 1.23 export (default 200k frames, 10 rigid bodies,
some blank cells) in a temporary directory, then times, over repeated runs:

* blocks: file -> per-body (x, y, yaw, valid) numpy arrays, streamed in chunks
  (``MotiveCsvSource.iter_blocks``) -- the figure the goal applies to;
* frames: file -> ``Frame`` objects with ``BodyPose`` per body (reported; the
  Python object construction costs more than the parse).

Goal: blocks >= 100,000 frames/s (median).  Exits 1 when the goal is missed.

    python bench/bench_motive_parse.py            # 200k frames, 5 runs
    python bench/bench_motive_parse.py --quick    # 20k frames, 3 runs
"""
from __future__ import annotations

import argparse
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hil.model import BodyPose, Frame
from hil.sources.motive_csv import MotiveCsvSource, MotiveCsvWriter

GOAL_FPS = 100_000


def make_file(path: Path, n_frames: int, n_bodies: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    names = [f"robot{k}" for k in range(n_bodies - 1)] + ["object"]
    xy = rng.uniform(-1, 1, size=(n_bodies, 2))
    yaw = rng.uniform(-math.pi, math.pi, size=n_bodies)
    with MotiveCsvWriter(path, names, frame_rate_hz=120.0) as w:
        for i in range(n_frames):
            xy += rng.normal(0, 1e-3, size=xy.shape)
            yaw += rng.normal(0, 1e-2, size=yaw.shape)
            lost = rng.random(n_bodies) < 0.002
            bodies = {n: (BodyPose(math.nan, math.nan, math.nan, False) if lost[k] else
                          BodyPose(float(xy[k, 0]), float(xy[k, 1]), float(yaw[k])))
                      for k, n in enumerate(names)}
            w.write_frame(Frame(i / 120.0, bodies, i))


def time_blocks(path: Path) -> tuple[float, int]:
    t0 = time.perf_counter()
    n = 0
    with MotiveCsvSource(path) as src:
        for blk in src.iter_blocks():
            n += len(blk)
    return time.perf_counter() - t0, n


def time_frames(path: Path) -> tuple[float, int]:
    t0 = time.perf_counter()
    n = 0
    with MotiveCsvSource(path) as src:
        for _ in src:
            n += 1
    return time.perf_counter() - t0, n


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="20k frames, 3 runs")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--bodies", type=int, default=10)
    ap.add_argument("--runs", type=int, default=None)
    args = ap.parse_args(argv)
    n_frames = args.frames or (20_000 if args.quick else 200_000)
    runs = args.runs or (3 if args.quick else 5)

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "bench.csv"
        t0 = time.perf_counter()
        make_file(path, n_frames, args.bodies)
        size_mb = path.stat().st_size / 1e6
        print(f"synthetic export: {n_frames} frames x {args.bodies} rigid bodies, "
              f"{size_mb:.1f} MB, written in {time.perf_counter() - t0:.1f} s")
        blk = []
        for _ in range(runs):
            dt, n = time_blocks(path)
            assert n == n_frames, (n, n_frames)
            blk.append(n / dt)
        frm = []
        for _ in range(max(1, runs // 2)):
            dt, n = time_frames(path)
            assert n == n_frames
            frm.append(n / dt)
    med_b, med_f = statistics.median(blk), statistics.median(frm)
    print(f"blocks (arrays):  median {med_b:,.0f} frames/s  "
          f"[{', '.join(f'{v:,.0f}' for v in blk)}]  ({med_b * size_mb / n_frames:.1f} MB/s)")
    print(f"frames (objects): median {med_f:,.0f} frames/s  "
          f"[{', '.join(f'{v:,.0f}' for v in frm)}]")
    ok = med_b >= GOAL_FPS
    print(f"goal: blocks >= {GOAL_FPS:,} frames/s -> {'MET' if ok else 'MISSED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
