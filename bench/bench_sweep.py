"""The whole set of the paper's experiments, as a user runs them: one
``hil experiment NAME --runs R --workers W --out OUT/NAME`` per experiment, in
a row.  Prints each experiment's wall time and simulated seconds per wall
second, the total, and exits 1 when the total misses the goal (<= 20 min for
30 runs each on this 2-core machine).

    python bench/bench_sweep.py --out out/sweep                  # 30 runs each, all cores
    python bench/bench_sweep.py --runs 2 --out /tmp/sweep-quick  # quick: goal scaled to 2/30

An interrupted sweep resumes (the experiments skip the runs already recorded);
use a fresh --out for a timing.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

EXPERIMENTS = ["real-robot", "scalability", "adaptability", "waypoints", "robustness"]
GOAL_S_FOR_30 = 1200.0  # issue 15: the whole set, 30 runs each, 2 workers, <= 20 min


def sim_seconds(folder: Path) -> tuple[float, int]:
    runs = folder / "runs.jsonl"
    if not runs.exists():
        return 0.0, 0
    rows = [json.loads(line) for line in runs.read_text().splitlines() if line.strip()]
    return sum(r["sim_time_s"] for r in rows), len(rows)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--only", nargs="*", default=EXPERIMENTS, choices=EXPERIMENTS)
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    lines, total_wall, total_sim = [], 0.0, 0.0
    for name in a.only:
        t0 = time.perf_counter()
        rc = subprocess.call(["hil", "experiment", name, "--runs", str(a.runs), "--workers",
                              str(a.workers), "--out", str(a.out / name)])
        wall = time.perf_counter() - t0
        sim, n = sim_seconds(a.out / name)
        total_wall += wall
        total_sim += sim
        line = (f"{name}: rc={rc} {n} runs, {wall:.0f} s wall, {sim:.0f} sim-s, "
                f"{sim / wall:.0f} sim-s per wall-s ({a.workers} workers)")
        print(line, flush=True)
        lines.append(line)
        if rc != 0:
            print(f"{name} failed (exit {rc})", file=sys.stderr)
            return 1
    goal = GOAL_S_FOR_30 * a.runs / 30
    hit = total_wall <= goal
    summary = (f"total: {total_wall:.0f} s wall ({total_wall / 60:.1f} min), {total_sim:.0f} sim-s, "
               f"{total_sim / total_wall:.0f} sim-s per wall-s; goal <= {goal:.0f} s "
               f"for {a.runs} runs each: {'met' if hit else 'MISSED'}")
    print(summary)
    lines.append(summary)
    (a.out / "sweep_wall_times.txt").write_text("\n".join(lines) + "\n")
    return 0 if hit else 1


if __name__ == "__main__":
    sys.exit(main())
