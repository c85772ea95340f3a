"""Bench (issue 21 item 9): the server's threads and RSS after N trials.

``hil serve`` (no lab) runs N short fallback trials one after another
(simulated time, seeded), plus ``--hardware`` short hardware trials on the
lab twin when given.  Baseline: after the first trial.  Goal: at most +1
thread and +5 MB RSS after all of them.  Exit status 1 on a miss; the load is
printed.

    python bench/bench_trial_leak.py [--trials 200] [--hardware 0] [--quick]
"""
from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
from lab_server import LabServer, load_average  # noqa: E402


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
    ap.add_argument("--hardware", type=int, default=0, help="hardware trials after the fallback ones")
    ap.add_argument("--quick", action="store_true", help="30 fallback trials, 5 hardware")
    a = ap.parse_args(argv)
    if a.quick:
        a.trials, a.hardware = 30, 5
    print(f"load before: {load_average()}")
    with LabServer(3, prefix="bench-trial-leak-") as lab:
        pid = lab.procs[1].pid
        run_one(lab.c, "fallback", 0)
        if a.hardware:
            run_one(lab.c, "hardware", 0)
        time.sleep(1.0)
        th0, rss0 = threads_rss(pid)
        states = {}
        for i in range(a.trials):
            s = run_one(lab.c, "fallback", i + 1)
            states[s] = states.get(s, 0) + 1
            if (i + 1) % 50 == 0:
                print(f"  {i + 1} fallback trials: threads {threads_rss(pid)[0]}, RSS {threads_rss(pid)[1]:.1f} MB; "
                      f"load {load_average()}", flush=True)
        for i in range(a.hardware):
            s = run_one(lab.c, "hardware", i + 1)
            states["hw " + s] = states.get("hw " + s, 0) + 1
        time.sleep(1.5)
        th1, rss1 = threads_rss(pid)
    ok = th1 <= th0 + 1 and rss1 <= rss0 + 5.0
    print(f"after {a.trials} fallback + {a.hardware} hardware trials {states}: threads {th0} -> {th1} "
          f"(goal <= +1), RSS {rss0:.1f} -> {rss1:.1f} MB (+{rss1 - rss0:.1f}, goal <= +5); load {load_average()}")
    print("PASS" if ok else "MISS")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
