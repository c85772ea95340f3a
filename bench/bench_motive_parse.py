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
import io
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hil.sources.motive_csv import MotiveCsvSource, MotiveCsvWriter

GOAL_FPS = 100_000


def make_file(path: Path, n_frames: int, n_bodies: int, seed: int = 0,
              chunk: int = 20_000) -> None:
    """Write the synthetic export: header by :class:`MotiveCsvWriter`, data rows
    vectorised (the same cells ``write_frame`` writes: 6 decimals, blank cells for
    lost bodies, CRLF), ``chunk`` rows at a time."""
    rng = np.random.default_rng(seed)
    names = [f"robot{k}" for k in range(n_bodies - 1)] + ["object"]
    xy = rng.uniform(-1, 1, size=(n_bodies, 2))
    yaw = rng.uniform(-math.pi, math.pi, size=n_bodies)
    w = MotiveCsvWriter(path, names, frame_rate_hz=120.0)
    tf, eol = w.transform, w.eol
    per = 8
    fmt = ",".join(["%d", "%.6f"] + ["%.6f"] * (per * n_bodies))
    try:
        for start in range(0, n_frames, chunk):
            n = min(chunk, n_frames - start)
            # random walk, continued across chunks
            xs = xy + np.cumsum(rng.normal(0, 1e-3, size=(n, n_bodies, 2)), axis=0)
            yaws = yaw + np.cumsum(rng.normal(0, 1e-2, size=(n, n_bodies)), axis=0)
            xy, yaw = xs[-1].copy(), yaws[-1].copy()
            lost = rng.random((n, n_bodies)) < 0.002
            X, Y, Z, yaw_up = tf.from_floor(xs[..., 0], xs[..., 1], yaws, w.height_m)
            s, c = np.sin(yaw_up / 2.0), np.cos(yaw_up / 2.0)
            zero = np.zeros_like(s)
            if tf.up_axis == "Y":
                q = (zero, s, zero, c)
            else:
                q = (zero, zero, s, c)
            cells = np.stack([*q, X + zero, Y + zero, Z + zero, zero], axis=2) + 0.0  # (n, k, 8)
            cells[lost] = np.nan          # written as "nan", then blanked below
            idx = np.arange(start, start + n)
            table = np.column_stack([idx, idx / 120.0, cells.reshape(n, -1)])
            buf = io.StringIO()
            np.savetxt(buf, table, fmt=fmt, delimiter=",", newline=eol)
            w._f.write(buf.getvalue().replace("nan", "").encode("ascii"))
        w.frames_written = n_frames  # row 1's frame counts are patched on close
    finally:
        w.close()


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
