"""Bench (issue 21 item 5): an e-stop storm against an idle server with the
lab twin's robots: N ``POST /estop`` from 16 keep-alive clients at once.

Figures: e-stop latency p50 / p99 (goal p99 <= 20 ms), the server's peak
threads (goal <= 50) and its open files above the baseline (goal <= 100),
sampled every 2 ms from /proc.  The load average is printed: the latencies
mean little on a loaded machine without it.  Exit status 1 on a miss.

    python bench/bench_estop_storm.py [--requests 1000] [--quick]
"""
from __future__ import annotations

import argparse
import os
import sys
import threading
import time

import httpx
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from lab_server import LabServer, load_average  # noqa: E402


def proc_counts(pid: int) -> tuple[int, int]:
    with open(f"/proc/{pid}/status") as f:
        threads = next(int(ln.split()[1]) for ln in f if ln.startswith("Threads:"))
    return threads, len(os.listdir(f"/proc/{pid}/fd"))


class Sampler(threading.Thread):
    def __init__(self, pid: int):
        super().__init__(daemon=True)
        self.pid, self.stop_ev = pid, threading.Event()
        self.threads, self.fds = proc_counts(pid)

    def run(self):
        while not self.stop_ev.is_set():
            try:
                t, f = proc_counts(self.pid)
                self.threads, self.fds = max(self.threads, t), max(self.fds, f)
            except (OSError, StopIteration):
                pass
            time.sleep(0.002)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--requests", type=int, default=1000)
    ap.add_argument("--clients", type=int, default=16)
    ap.add_argument("--robots", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="200 requests, 3 robots")
    a = ap.parse_args(argv)
    if a.quick:
        a.requests, a.robots = 200, 3
    with LabServer(a.robots, prefix="bench-estop-storm-") as lab:
        pid = lab.procs[1].pid
        clients = [httpx.Client(base_url=lab.url, timeout=10.0) for _ in range(a.clients)]
        for c in clients:
            c.post("/estop")
        time.sleep(1.0)
        base_threads, base_fds = proc_counts(pid)
        lat, fails = [], []
        per = a.requests // a.clients

        def burst(c):
            for _ in range(per):
                t0 = time.perf_counter()
                try:
                    r = c.post("/estop")
                    ok = r.status_code == 200
                except httpx.HTTPError as e:
                    ok, r = False, e
                lat.append(time.perf_counter() - t0)
                if not ok:
                    fails.append(str(r))
        s = Sampler(pid)
        s.start()
        print(f"load before: {load_average()}")
        ts = [threading.Thread(target=burst, args=(c,)) for c in clients]
        for t in ts:
            t.start()
        for t in ts:
            t.join()
        time.sleep(0.5)
        s.stop_ev.set()
        s.join()
        ms = np.array(lat) * 1e3
        p50, p99 = np.percentile(ms, 50), np.percentile(ms, 99)
        extra_fds = s.fds - base_fds
        print(f"e-stop storm: {len(ms)} requests from {a.clients} clients, {a.robots} robots: "
              f"p50 {p50:.1f} ms, p99 {p99:.1f} ms (goal <= 20), failed {len(fails)}; "
              f"threads {base_threads} -> peak {s.threads} (goal <= 50); open files +{extra_fds} "
              f"(goal <= 100); load {load_average()}")
        ok = p99 <= 20.0 and s.threads <= 50 and extra_fds <= 100 and not fails
        print("PASS" if ok else "MISS")
        return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
