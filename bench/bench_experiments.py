"""Sweep throughput and overhead: runs/s of a tiny real-robot sweep, serial
against the local process pool, and the per-run overhead of the sweep
(results row + 1 Hz trace + resume bookkeeping) over the bare trial.

Goal, for runs of a realistic length (default 100 sim-s, ~3 s wall each):
with W workers on W free cores the pool reaches >= 0.7 x W x the serial rate
(each spawned worker pays ~1-2 s of imports once, so very short runs cannot
reach it), and the sweep's overhead per run is < 5 % of a trial.  Best of
--repeat interleaved measurements; exits 1 when a goal is missed.

    python bench/bench_experiments.py                      # 8 runs of 100 sim-s, workers 1 and cpu_count
    python bench/bench_experiments.py --runs 4 --max-time 20 --repeat 1   # quick, goals not meaningful
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time

from hil.experiments import backends, plan_jobs, parse_settings, run_job, run_sweep


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--max-time", type=float, default=100.0)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    jobs = plan_jobs("real-robot", a.runs, parse_settings([f"max_time_s={a.max_time}"]))

    def bare_s():
        t0 = time.perf_counter()
        for j in jobs:
            run_job(j)
        return time.perf_counter() - t0

    def sweep_s(w):
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            run_sweep(jobs, d, backends.LocalBackend(w), progress=False)
            return time.perf_counter() - t0

    # best of `repeat`, interleaved: the machine may be shared
    best = {"bare": math.inf} | {w: math.inf for w in {1, a.workers}}
    for _ in range(a.repeat):
        best["bare"] = min(best["bare"], bare_s())
        for w in sorted({1, a.workers}):
            best[w] = min(best[w], sweep_s(w))
    bare = best["bare"]
    rates = {w: len(jobs) / best[w] for w in {1, a.workers}}
    serial_s = len(jobs) / rates[1]
    overhead = (serial_s - bare) / bare
    print(f"bare trials: {len(jobs) / bare:.2f} runs/s; sweep, 1 worker: {rates[1]:.2f} runs/s "
          f"(overhead {100 * overhead:+.1f} %)")
    ok = overhead < 0.05
    if a.workers > 1:
        eff = rates[a.workers] / (a.workers * rates[1])
        print(f"sweep, {a.workers} workers: {rates[a.workers]:.2f} runs/s (efficiency {100 * eff:.0f} %; "
              "on a shared machine this is a lower bound)")
        ok &= eff >= 0.7
    print("goal met" if ok else "goal missed")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
