"""Task success of the spine in the fallback plant.

Goals: real-robot scenario, seeds 0-9: >= 9 of 10 delivered within 900 s
simulated; scalability with 10 robots, seeds 0-9: >= 9 of 10 within 1200 s.
Mean transport times are printed next to the paper's (448 s and 324 s).

    python bench/bench_task.py [--quick] [--workers N]
"""
from __future__ import annotations

import argparse
import os
import sys
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from hil.fallback import run_fallback_trial
from hil.scenarios import get_scenario
from hil.trial import TrialOptions

CHECKS = (("real-robot", 900.0, 9), ("scalability-10", 1200.0, 9))


def one(args):
    name, seed, max_time = args
    r = run_fallback_trial(get_scenario(name), TrialOptions(seed=seed, max_time_s=max_time))
    return name, seed, r.delivered, r.transport_time_s, r.wall_time_s, r.sim_time_s


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="3 seeds per check (goal scaled: all 3)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args()
    n = 3 if args.quick else 10
    jobs = [(name, s, t) for name, t, _ in CHECKS for s in range(n)]
    with ProcessPoolExecutor(args.workers) as ex:
        res = list(ex.map(one, jobs))
    ok = True
    for name, max_time, need in CHECKS:
        rows = [r for r in res if r[0] == name]
        done = [r for r in rows if r[2]]
        need_n = need if n == 10 else n
        hit = len(done) >= need_n
        ok &= hit
        times = [r[3] for r in done]
        paper = get_scenario(name).paper_transport_time_s
        speed = sum(r[5] for r in rows) / sum(r[4] for r in rows)
        print(f"{name}: delivered {len(done)}/{len(rows)} within {max_time:.0f} s "
              f"(goal >= {need_n}: {'met' if hit else 'MISSED'}); transport time mean "
              f"{np.mean(times) if times else float('nan'):.0f} s, median "
              f"{np.median(times) if times else float('nan'):.0f} s (paper {paper} s); "
              f"per seed {[round(t) if t else None for t in (r[3] for r in rows)]}; "
              f"{speed:.0f} sim-s per wall-s per worker")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
