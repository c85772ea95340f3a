"""Fallback trials in simulated time: simulated seconds per wall second,
median over repeated runs, in one process after a warm-up (steady state).
Goals over the loopback link (the byte path of a real e-puck link, in
process; issue 25): 5 robots (real-robot scenario) >= 250x real time, 20
robots (scalability-20) >= 80x.  The direct plant path runs beside it,
interleaved seed by seed, and the load average is printed (the machine may
be shared: the per-CPU-second figure is printed too).

``--profile`` also prints, per scenario and link, where a tick's wall time
goes (the loop's calls timed around: control tick, plant, link, ...).

    python bench/bench_trial.py [--quick] [--link direct|loopback|both] [--profile]
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from hil.fallback import run_fallback_trial
from hil.scenarios import get_scenario
from hil.trial import TrialOptions

GOALS_X = {"real-robot": 250.0, "scalability-20": 80.0}   # scenario -> goal over the loopback link


def speed(scenario: str, link: str, seed: int, sim_s: float) -> tuple[float, float]:
    """(sim-s per wall-s, sim-s per CPU-s of this process)."""
    scn = get_scenario(scenario)
    t, c = time.perf_counter(), time.process_time()
    r = run_fallback_trial(scn, TrialOptions(seed=seed, max_time_s=sim_s, stop_on_delivery=False), link=link)
    return r.sim_time_s / (time.perf_counter() - t), r.sim_time_s / (time.process_time() - c)


def tick_shares(scenario: str, link: str, sim_s: float) -> str:
    """Per tick: microseconds and share of the wall time in each of the
    loop's calls (timed by wrapping them; the rest is the loop itself)."""
    import collections
    import hil.fallback as F
    import hil.link_io as LI
    import hil.trial as T
    import sim_fallback.plant as PL
    acc: dict = collections.defaultdict(float)
    saved = []

    def wrap(owner, name, label):
        f = getattr(owner, name)
        saved.append((owner, name, f))

        def timed(*a, **kw):
            t = time.perf_counter()
            try:
                return f(*a, **kw)
            finally:
                acc[label] += time.perf_counter() - t
        setattr(owner, name, timed)
    for owner, name, label in ((T, "control_tick", "sensing + controller"), (T, "holonomic_to_steps", "wheel mapping"),
                               (T, "object_points_distance", "contact test"), (PL.Plant, "step", "plant step"),
                               (PL.Plant, "frame", "plant frame"), (LI.LinkIO, "command", "link command"),
                               (LI.LinkIO, "lost", "link lost"), (F.DirectPlantIO, "command", "direct command")):
        wrap(owner, name, label)
    try:
        t = time.perf_counter()
        r = run_fallback_trial(get_scenario(scenario), TrialOptions(seed=0, max_time_s=sim_s, stop_on_delivery=False),
                               link=link)
        wall = time.perf_counter() - t
    finally:
        for owner, name, f in saved:
            setattr(owner, name, f)
    n = max(1, len(r.ticks))
    parts = sorted(acc.items(), key=lambda kv: -kv[1]) + [("rest of the loop", wall - sum(acc.values()))]
    return (f"  tick {wall / n * 1e6:.0f} us: " +
            ", ".join(f"{k} {v / n * 1e6:.0f} us ({v / wall * 100:.0f} %)" for k, v in parts))


def build_kernels() -> None:
    """The kernels as a trial runs them: the ahead-of-time module built
    first (a no-op when it is), not in the background while timing."""
    import subprocess
    subprocess.run([sys.executable, "-m", "hil.grf_kernel_build", "--aot"], check=False, timeout=1800)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--link", default="both", choices=["direct", "loopback", "both"])
    ap.add_argument("--profile", action="store_true", help="also print where a tick's time goes")
    args = ap.parse_args()
    build_kernels()
    os.environ["HIL_GRF_BUILD"] = "inline"          # steady state: the warm-up compiles what is not cached
    links = ["direct", "loopback"] if args.link == "both" else [args.link]
    runs, sim_s = (3, 60.0) if args.quick else (7, 200.0)
    ok = True
    from hil import grf_kernel
    print(f"kernels: {'ahead-of-time module' if grf_kernel.aot() is not None else 'jit (numba cache)'}")
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())} on {os.cpu_count()} cores")
    speed("real-robot", links[0], 99, 5.0)          # warm up (imports, compiled kernels)
    for scenario, goal in GOALS_X.items():
        # Interleaved (seed by seed, link by link) so that every link sees the
        # same phases of a shared machine; the ratio to the direct path too.
        res: dict[str, list] = {link: [] for link in links}
        for seed in range(runs):
            for link in links:
                if res[link] is None:
                    continue
                try:
                    res[link].append(speed(scenario, link, seed, sim_s))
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
            line = (f"{scenario} ({get_scenario(scenario).n_robots} robots), link {link}: median {med:.0f}x "
                    f"real time over {runs} runs of {sim_s:.0f} sim-s (min {min(xs):.0f}x, max {max(xs):.0f}x); "
                    f"per CPU second of this process: {cpu:.0f}x")
            if link == "loopback":
                hit = med >= goal
                ok &= hit
                line += f"; goal >= {goal:.0f}x: {'met' if hit else 'MISSED'}"
            print(line, flush=True)
            if link != "direct" and res.get("direct"):
                ratio = float(np.median([b[0] / d[0] for b, d in zip(res[link], res["direct"])]))
                print(f"  {link} / direct, same seeds back to back: median {ratio:.2f}")
            if args.profile:
                print(tick_shares(scenario, link, sim_s / 2), flush=True)
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
