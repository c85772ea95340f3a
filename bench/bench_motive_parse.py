"""Motive CSV parse speed on narrow and wide exports.

Times, over repeated runs (median), file -> per-body (x, y, yaw, valid) numpy
arrays streamed in chunks (``MotiveCsvSource.iter_blocks``), on:

* ``narrow``: a synthetic 1.23 export of 10 rigid bodies (82 columns, some
  blank cells), header by :class:`MotiveCsvWriter`;
* ``wide``: a synthetic 1.23 export laid out like a marker-heavy Motive take:
  4 rigid bodies each with 4 rigid-body markers (position + marker quality)
  and 4 labelled markers, plus 10 unlabelled markers that come and go (blank
  cells), 176 columns.  Timed twice: poses only (the default; every column is
  still tokenised) and ``include_points=True`` (every marker parsed too); and
  as a short take (2379 frames, like the real 177-column export of the issue,
  20 passes per run: the cost of opening a file counts);
* ``real``: ../shared/testdata/motive/motive_1_23_decar.csv (a real
  marker-heavy export), when present (repeated to 20 passes per run, it is
  short);
* ``skeleton``: a Motive 1.25 skeleton export of our own writer
  (tests/motive_skeleton_export.py) shaped like a real one: 767 columns, 51
  bones, 54 bone markers, 54 labelled and 28 unlabelled markers, millimetres;
  a long take (10,000 frames; 3,000 with --quick) and a short one of 31 frames
  (the length of the public real export of this shape; 50 passes per run: the
  cost of opening a 767-column header counts), each with bones
  (``include_bones``) and with every marker too (``include_points``);
* and, for reference, file -> ``Frame`` objects on the narrow file, and a raw
  pass over the long skeleton file's bytes (read + count commas: what the
  machine does at C speed right now, to read the figures against).

Goals: the poses figures (narrow, wide, real) >= 100,000 frames/s (median);
the skeleton takes, long and short (31 frames: at 50,000 frames/s the whole open
and parse of the file takes 0.62 ms), >= 50,000 frames/s with bones and >= 20,000
with every marker; the wide file with every marker is reported beside them.  Two figures
per line: by wall clock, and per second of CPU time used by this process (all
its threads: Arrow's and the prefetch worker).  On the shared 2-core machine
wall-clock figures depend on what else runs (the load average is printed);
the CPU figure is what the parse costs, so by default the goal is judged on it
(``--clock wall`` judges the wall-clock figures).  Exits 1 when a goal is missed.

    python bench/bench_motive_parse.py            # 200k frames, 5 runs
    python bench/bench_motive_parse.py --quick    # 40k frames, 3 runs
"""
from __future__ import annotations

import argparse
import io
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hil.sources.motive_csv import MotiveCsvSource, MotiveCsvWriter

GOAL_FPS = 100_000
GOAL_SKELETON = {"skeleton bones": 50_000, "skeleton + points": 20_000,
                 "short skeleton bones": 50_000, "short skeleton + points": 20_000}
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from shared_data import MOTIVE_TESTDATA  # noqa: E402  (../shared, or $HIL_SHARED)

REAL_WIDE = MOTIVE_TESTDATA / "motive_1_23_decar.csv"
from motive_skeleton_export import make_skeleton_export  # noqa: E402  (our own writer)


def make_file(path: Path, n_frames: int, n_bodies: int, seed: int = 0,
              chunk: int = 20_000) -> None:
    """Write the narrow synthetic export: header by :class:`MotiveCsvWriter`,
    data rows vectorised (the same cells ``write_frame`` writes: 6 decimals,
    blank cells for lost bodies, CRLF), ``chunk`` rows at a time."""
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


def wide_layout(n_bodies: int = 4, rb_markers: int = 4, unlabelled: int = 10):
    """(type, name, id, kind, axis) per column after Frame, Time: like a Motive
    1.23 export with markers (rigid bodies, their rigid-body markers with a
    Marker Quality column, their labelled markers, unlabelled markers)."""
    cols = []
    for b in range(n_bodies):
        name, gid = f"Robot{b + 1}", f"{b + 1}"
        cols += [("Rigid Body", name, gid, "Rotation", a) for a in "XYZW"]
        cols += [("Rigid Body", name, gid, "Position", a) for a in "XYZ"]
        cols += [("Rigid Body", name, gid, "Mean Marker Error", "")]
        for m in range(rb_markers):
            mn = f"{name}:Marker{m + 1}"
            cols += [("Rigid Body Marker", mn, gid, "Position", a) for a in "XYZ"]
            cols += [("Rigid Body Marker", mn, gid, "Marker Quality", "")]
    for b in range(n_bodies):
        for m in range(rb_markers):
            cols += [("Marker", f"Robot{b + 1}:Marker{m + 1}", f"{b + 1}", "Position", a) for a in "XYZ"]
    for u in range(unlabelled):
        cols += [("Marker", f"Unlabeled {1000 + u}", f"{1000 + u}", "Position", a) for a in "XYZ"]
    return cols


def make_wide_file(path: Path, n_frames: int, seed: int = 0, block: int = 4000) -> int:
    """Write the wide synthetic export; returns its number of columns.  Values:
    6 decimals; the rigid bodies lost in 0.2 % of rows, each unlabelled marker
    blank in about half of them.  ``block`` distinct rows are repeated with
    fresh frame numbers and times (the parse cost is the same; writing stays fast)."""
    rng = np.random.default_rng(seed)
    cols = wide_layout()
    n = len(cols)
    eol = "\r\n"
    kinds = np.array([c[3] for c in cols])
    types = np.array([c[0] for c in cols])
    vals = rng.uniform(-2.0, 2.0, size=(block, n))
    rot = np.flatnonzero((types == "Rigid Body") & (kinds == "Rotation"))
    q = rng.normal(size=(block, len(rot) // 4, 4))
    q /= np.linalg.norm(q, axis=2, keepdims=True)
    vals[:, rot] = q.reshape(block, -1)
    vals[:, kinds == "Marker Quality"] = rng.uniform(0.9, 1.0, size=(block, int((kinds == "Marker Quality").sum())))
    vals[:, kinds == "Mean Marker Error"] = rng.uniform(0, 1e-3, size=(block, int((kinds == "Mean Marker Error").sum())))
    text = np.char.mod("%.6f", vals).astype(object)
    unl = np.flatnonzero(np.char.startswith(np.array([c[1] for c in cols]), "Unlabeled"))
    for j in range(0, len(unl), 3):                        # a marker is blank as a whole
        gone = rng.random(block) < 0.5
        text[np.ix_(gone, unl[j:j + 3])] = ""
    rb = np.flatnonzero(types == "Rigid Body")
    for j in range(0, len(rb), 8):
        lost = rng.random(block) < 0.002
        text[np.ix_(lost, rb[j:j + 8])] = ""
    rows = [",".join(r) for r in text]
    hdr = [",".join(["Format Version", "1.23", "Take Name", "wide", "Take Notes", "", "Capture Frame Rate",
                     "120.000000", "Export Frame Rate", "120.000000", "Capture Start Time",
                     "2026-01-01 12.00.00.000 PM", "Total Frames in Take", str(n_frames),
                     "Total Exported Frames", str(n_frames), "Rotation Type", "Quaternion", "Length Units",
                     "Meters", "Coordinate Space", "Global"]), "",
           ",Type," + ",".join(c[0] for c in cols),
           ",Name," + ",".join(c[1] for c in cols),
           ",ID," + ",".join(c[2] for c in cols),
           ",," + ",".join(c[3] for c in cols),
           "Frame,Time (Seconds)," + ",".join(c[4] for c in cols)]
    with open(path, "w", newline="") as f:
        f.write(eol.join(hdr) + eol)
        for start in range(0, n_frames, block):
            k = min(block, n_frames - start)
            f.write("".join(f"{start + i},{(start + i) / 120.0:.6f},{rows[i]}{eol}" for i in range(k)))
    return n + 2


def time_blocks(path: Path, include_points: bool = False, passes: int = 1,
                include_bones: bool = False) -> tuple[float, float, int]:
    """(wall s, CPU s of this process (all its threads), frames) of ``passes`` parses."""
    t0, c0 = time.perf_counter(), time.process_time()
    n = 0
    for _ in range(passes):
        with MotiveCsvSource(path, include_points=include_points, include_bones=include_bones) as src:
            for blk in src.iter_blocks():
                n += len(blk)
    return time.perf_counter() - t0, time.process_time() - c0, n


def time_raw(path: Path, frames: int) -> tuple[float, float, int]:
    """A C-speed pass over the file's bytes (the reference): read, count commas."""
    t0, c0 = time.perf_counter(), time.process_time()
    path.read_bytes().count(b",")
    return time.perf_counter() - t0, time.process_time() - c0, frames


def time_frames(path: Path) -> tuple[float, float, int]:
    t0, c0 = time.perf_counter(), time.process_time()
    n = 0
    with MotiveCsvSource(path) as src:
        for _ in src:
            n += 1
    return time.perf_counter() - t0, time.process_time() - c0, n


def measure(label: str, fn, runs: int, expect: int) -> tuple[float, float]:
    """Median frames/s over ``runs`` (after a warm-up run): (by wall clock, by CPU time)."""
    fn()   # warm-up (imports, page cache)
    wall, cpu = [], []
    for _ in range(runs):
        dw, dc, n = fn()
        assert n == expect, (label, n, expect)
        wall.append(n / dw)
        cpu.append(n / max(dc, 1e-9))
    mw, mc = statistics.median(wall), statistics.median(cpu)
    print(f"{label:<34} median {mw:>10,.0f} frames/s wall, {mc:>10,.0f} frames/CPU-s  "
          f"[wall {', '.join(f'{v:,.0f}' for v in wall)}]")
    return mw, mc


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="40k frames, 3 runs")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--bodies", type=int, default=10, help="narrow file: rigid bodies")
    ap.add_argument("--runs", type=int, default=None)
    ap.add_argument("--clock", choices=["cpu", "wall"], default="cpu",
                    help="which figure the goal is judged on (default cpu: see the module docstring)")
    args = ap.parse_args(argv)
    n_frames = args.frames or (40_000 if args.quick else 200_000)
    runs = args.runs or (3 if args.quick else 5)

    results: dict[str, tuple[float, float]] = {}
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory() as d:
        narrow, wide = Path(d) / "narrow.csv", Path(d) / "wide.csv"
        t0 = time.perf_counter()
        make_file(narrow, n_frames, args.bodies)
        ncols = make_wide_file(wide, n_frames)
        print(f"narrow: {n_frames} frames x {args.bodies} rigid bodies, {narrow.stat().st_size / 1e6:.1f} MB; "
              f"wide: {n_frames} frames x {ncols} columns (4 rigid bodies, 16 rigid-body markers, "
              f"26 markers), {wide.stat().st_size / 1e6:.1f} MB; written in {time.perf_counter() - t0:.1f} s")
        short = Path(d) / "short.csv"
        make_wide_file(short, 2379)
        results["narrow blocks"] = measure("narrow blocks (poses)", lambda: time_blocks(narrow), runs, n_frames)
        results["wide blocks"] = measure(f"wide {ncols} cols blocks (poses)", lambda: time_blocks(wide), runs,
                                         n_frames)
        results["wide short take"] = measure(f"wide {ncols} cols, 2379 frames (poses)",
                                             lambda: time_blocks(short, False, 20), runs, 2379 * 20)
        info = {"wide blocks + points": measure(f"wide {ncols} cols blocks (+ points)",
                                                lambda: time_blocks(wide, True), runs, n_frames)}
        if REAL_WIDE.is_file():
            with MotiveCsvSource(REAL_WIDE) as s:
                md = s.metadata
                n_real = sum(len(b) for b in s.iter_blocks())
            passes = 20
            print(f"real: {REAL_WIDE.name}: {n_real} frames x {md.n_columns} columns, "
                  f"{len(md.rigid_bodies)} rigid bodies, {len(md.rigid_body_markers)} rigid-body markers, "
                  f"{len(md.markers)} markers ({passes} passes per run)")
            results["real blocks"] = measure("real blocks (poses)",
                                             lambda: time_blocks(REAL_WIDE, False, passes), runs, n_real * passes)
            info["real blocks + points"] = measure("real blocks (+ points)",
                                                   lambda: time_blocks(REAL_WIDE, True, passes), runs,
                                                   n_real * passes)
        else:
            print(f"real: {REAL_WIDE} not present; skipped")
        measure("narrow frames (objects, reference)", lambda: time_frames(narrow), max(1, runs // 2), n_frames)
        skeleton(Path(d), 3_000 if args.quick else 10_000, runs, results, info)
    k = 0 if args.clock == "wall" else 1
    goals = {name: GOAL_SKELETON.get(name, GOAL_FPS) for name in results}
    missed = [name for name, v in results.items() if v[k] < goals[name]]
    unit = "frames/s (wall clock)" if args.clock == "wall" else "frames per CPU-second"
    print(f"goals ({unit}): " + ", ".join(f"{n} >= {g:,}" for n, g in goals.items()) + " -> "
          + ("MET" if not missed else "MISSED: " + ", ".join(missed))
          + "; reported: " + ", ".join(f"{n} {v[k]:,.0f}" for n, v in info.items()))
    print(f"load average {os.getloadavg()[0]:.1f} at the end")
    return 0 if not missed else 1


def skeleton(d: Path, n_long: int, runs: int, results: dict, info: dict) -> None:
    """The 767-column skeleton export: a long take and a 31-frame one."""
    long_p, short_p = d / "skeleton.csv", d / "skeleton31.csv"
    make_skeleton_export(long_p, n_long)
    make_skeleton_export(short_p, 31)
    print(f"skeleton: 767 columns (51 bones, 54 bone markers, 82 markers); {n_long} frames, "
          f"{long_p.stat().st_size / 1e6:.1f} MB, and 31 frames, {short_p.stat().st_size / 1e3:.0f} kB")
    info["raw bytes pass (reference)"] = measure("skeleton: read + count commas (reference)",
                                                 lambda: time_raw(long_p, n_long), runs, n_long)
    results["skeleton bones"] = measure(f"skeleton {n_long} frames (bones)",
                                        lambda: time_blocks(long_p, False, 1, True), runs, n_long)
    results["skeleton + points"] = measure(f"skeleton {n_long} frames (+ points)",
                                           lambda: time_blocks(long_p, True, 1, True), runs, n_long)
    passes = 50
    for label, pts in (("short skeleton bones", False), ("short skeleton + points", True)):
        mw, mc = measure(f"skeleton 31 frames (bones{' + points' if pts else ''}), {passes} passes",
                         lambda: time_blocks(short_p, pts, passes, True), runs, 31 * passes)
        results[label] = (mw, mc)
        print(f"{'':34} = {31 / mc * 1e3:.2f} ms of CPU per open of a 31-frame take")


if __name__ == "__main__":
    sys.exit(main())
