"""A 5-robot fallback trial (real-robot scenario) in simulated time: simulated
seconds per wall second, median over repeated runs.  Goal: >= 50x real time.

Runs the direct plant path and, when available, the byte path through the
in-process loopback link (same bytes as a real e-puck link).

    python bench/bench_trial.py [--quick] [--link direct|loopback|both]
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from hil.fallback import run_fallback_trial
from hil.scenarios import get_scenario
from hil.trial import TrialOptions

GOAL_X = 50.0


def speed(link: str, seed: int, sim_s: float) -> tuple[float, float]:
    """(sim-s per wall-s, sim-s per CPU-s of this process)."""
    scn = get_scenario("real-robot")
    t, c = time.perf_counter(), time.process_time()
    r = run_fallback_trial(scn, TrialOptions(seed=seed, max_time_s=sim_s, stop_on_delivery=False), link=link)
    return r.sim_time_s / (time.perf_counter() - t), r.sim_time_s / (time.process_time() - c)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--link", default="both", choices=["direct", "loopback", "both"])
    args = ap.parse_args()
    links = ["direct", "loopback"] if args.link == "both" else [args.link]
    runs, sim_s = (3, 60.0) if args.quick else (5, 300.0)
    ok = True
    # Interleaved (seed by seed, link by link) so that every link sees the same
    # phases of a shared machine; the ratio to the direct path is printed too.
    res: dict[str, list] = {link: [] for link in links}
    for seed in range(runs):
        for link in links:
            if res[link] is None:
                continue
            try:
                res[link].append(speed(link, seed, sim_s))
            except (ImportError, ValueError) as e:
                print(f"{link}: not available ({e})")
                res[link] = None
                ok = False
    for link in links:
        if res[link] is None:
            continue
        xs = [b[0] for b in res[link]]
        cpu = float(np.median([b[1] for b in res[link]]))
        med = float(np.median(xs))
        hit = med >= GOAL_X
        ok &= hit
        print(f"5-robot fallback trial, link {link}: median {med:.0f}x real time over {runs} runs of "
              f"{sim_s:.0f} sim-s (min {min(xs):.0f}x, max {max(xs):.0f}x; goal >= {GOAL_X:.0f}x: "
              f"{'met' if hit else 'MISSED'}); per CPU second of this process: {cpu:.0f}x")
        if link != "direct" and res.get("direct"):
            ratio = float(np.median([b[0] / d[0] for b, d in zip(res[link], res["direct"])]))
            print(f"  {link} / direct, same seeds back to back: median {ratio:.2f}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
