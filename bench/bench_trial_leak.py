"""Bench (issue 21 item 9): the server's threads and RSS after N trials.

``hil serve`` on the lab twin (3 robots) runs N short trials one after
another: every ``--hardware-every``-th a hardware trial (rerun recording on,
stopped after a few ticks), the others fallback trials (simulated time,
seeded); default 200 trials, half of each.  Baseline: after ``--warmup``
trials (default 20, alternating like the run; printed): the first trials
load the remaining imports, compile the first kernels and fill the bounded
caches (~5 MB, once per server life), which is start-up cost, not growth per
trial.  Each figure is read
from the idle server: 1.5 s after the trial, the median of 10 readings
(right after a trial its rerun stream's buffers are still held: +-5 MB).  Goal: at most +1
thread and +5 MB RSS after all of them.  Exit status 1 on a miss; the load is
printed.

    python bench/bench_trial_leak.py [--trials 200] [--hardware-every 2] [--quick]
"""
from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
from lab_server import LabServer, load_average  # noqa: E402


def settled(pid: int, wait_s: float = 1.5, samples: int = 10) -> tuple[int, float]:
    """(threads, RSS MB) of the idle server: after ``wait_s`` (a trial's rerun
    stream and writer let go of their buffers), the median of ``samples`` readings 0.1 s apart."""
    time.sleep(wait_s)
    got = []
    for _ in range(samples):
        got.append(threads_rss(pid))
        time.sleep(0.1)
    return max(t for t, _ in got), sorted(r for _, r in got)[samples // 2]


def threads_rss(pid: int) -> tuple[int, float]:
    th = rss = 0
    with open(f"/proc/{pid}/status") as f:
        for ln in f:
            if ln.startswith("Threads:"):
                th = int(ln.split()[1])
            elif ln.startswith("VmRSS:"):
                rss = int(ln.split()[1]) / 1024
    return th, rss


def run_one(c, mode: str, seed: int) -> str:
    req = {"mode": mode, "seed": seed, "start": True, "record_rrd": mode == "hardware"}
    if mode == "fallback":
        req.update(scenario=None, max_time_s=3.0)
    else:
        req.update(goal=[0.65, 0.0])
    tid = c.post("/trials", json=req).json()["id"]
    t0 = time.monotonic()
    while (st := c.get(f"/trials/{tid}").json())["state"] in ("created", "starting", "running"):
        if mode == "hardware" and st["ticks"] > 5:
            c.post(f"/trials/{tid}/stop")
        if time.monotonic() - t0 > 60:
            c.post(f"/trials/{tid}/stop")
        time.sleep(0.05)
    return st["state"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--hardware-every", type=int, default=2, metavar="K",
                    help="every K-th trial on the robots (0: fallback only)")
    ap.add_argument("--warmup", type=int, default=20, metavar="N",
                    help="trials run before the baseline is read (at least one of each kind)")
    ap.add_argument("--quick", action="store_true", help="30 trials")
    a = ap.parse_args(argv)
    if a.quick:
        a.trials = 30
    print(f"load before: {load_average()}")
    with LabServer(3, prefix="bench-trial-leak-") as lab:
        pid = lab.procs[1].pid
        kinds = ["fallback", "hardware"] if a.hardware_every else ["fallback"]
        for i in range(max(a.warmup, len(kinds))):
            mode = kinds[i % len(kinds)] if i < len(kinds) else (
                "hardware" if a.hardware_every and (i + 1) % a.hardware_every == 0 else "fallback")
            run_one(lab.c, mode, 10_000 + i)
        th0, rss0 = settled(pid)
        print(f"baseline after {max(a.warmup, len(kinds))} warm-up trials: threads {th0}, RSS {rss0:.1f} MB; "
              f"load {load_average()}", flush=True)
        states = {}
        for i in range(a.trials):
            mode = "hardware" if a.hardware_every and (i + 1) % a.hardware_every == 0 else "fallback"
            s = run_one(lab.c, mode, i + 1)
            key = f"{mode} {s}"
            states[key] = states.get(key, 0) + 1
            if (i + 1) % 25 == 0:
                th, rss = threads_rss(pid)
                print(f"  {i + 1} trials: threads {th}, RSS {rss:.1f} MB; load {load_average()}", flush=True)
        th1, rss1 = settled(pid)
    ok = th1 <= th0 + 1 and rss1 <= rss0 + 5.0
    print(f"after {a.trials} trials {states}: threads {th0} -> {th1} (goal <= +1), "
          f"RSS {rss0:.1f} -> {rss1:.1f} MB (+{rss1 - rss0:.1f}, goal <= +5); load {load_average()}")
    print("PASS" if ok else "MISS")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
