"""Bench (issue 21 item 5): an e-stop storm against an idle server with the
lab twin's robots: N ``POST /estop`` from 16 keep-alive clients at once, each
with one request in flight, repeated ``--rounds`` times.

How it measures: the clients are one thread over a selector in a child
process of their own (bench/estop_load.py): one send and one or two recvs per
request, the latency from the send to the answer's last byte.  The bench
prints the client's CPU per request beside the server's (from /proc), so the
figure is seen to be the server's.  ``--client httpx`` runs the former client
(16 httpx threads in one process) for comparison; its own CPU is then a
large part of the figure on 2 cores.

Figures: per round p50 / p99 / max; the goal figure is the median over the
rounds of the round's p99 (goal <= 20 ms); the server's peak threads (goal
<= 50) and its open files above the baseline (goal <= 100), sampled every
2 ms from /proc; failed requests (goal 0).  The load average is printed:
the latencies mean little on a loaded machine without it.  Exit status 1 on
a miss.

    python bench/bench_estop_storm.py [--requests 1000] [--rounds 5] [--quick]
"""
from __future__ import annotations

import argparse
import os
import sys
import threading
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from estop_load import Storm  # noqa: E402
from lab_server import LabServer, load_average, proc_cpu_s  # noqa: E402

GOAL_P99_MS, GOAL_THREADS, GOAL_EXTRA_FILES = 20.0, 50, 100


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


def httpx_rounds(url: str, clients: int, requests: int, rounds: int):
    """The former client: ``clients`` httpx threads in this process."""
    import resource

    import httpx
    cs = [httpx.Client(base_url=url, timeout=10.0) for _ in range(clients)]
    for c in cs:
        c.post("/estop")
    for _ in range(rounds):
        lat, fails = [], []
        per = [requests // clients + (i < requests % clients) for i in range(clients)]

        def burst(c, n):
            for _ in range(n):
                t0 = time.perf_counter_ns()
                try:
                    why = str(c.post("/estop").status_code)
                except httpx.HTTPError as e:
                    why = type(e).__name__
                lat.append((time.perf_counter_ns() - t0) / 1e6)
                if why != "200":
                    fails.append(why)
        ru0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        ts = [threading.Thread(target=burst, args=(c, n)) for c, n in zip(cs, per)]
        for t in ts:
            t.start()
        for t in ts:
            t.join()
        ru1 = resource.getrusage(resource.RUSAGE_SELF)
        yield {"lat_ms": lat, "fails": fails, "wall_s": time.perf_counter() - t0,
               "client_cpu_s": ru1.ru_utime - ru0.ru_utime + ru1.ru_stime - ru0.ru_stime}
        time.sleep(0.5)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--requests", type=int, default=1000, help="e-stops per round")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--clients", type=int, default=16)
    ap.add_argument("--robots", type=int, default=5)
    ap.add_argument("--client", choices=("lean", "httpx"), default="lean")
    ap.add_argument("--quick", action="store_true", help="200 requests x 3 rounds, 3 robots")
    a = ap.parse_args(argv)
    if a.quick:
        a.requests, a.rounds, a.robots = 200, 3, 3
    print(f"load before: {load_average()}", flush=True)
    with LabServer(a.robots, prefix="bench-estop-storm-") as lab:
        pid = lab.procs[1].pid
        storm = Storm(lab.http_port, a.clients, a.requests, a.rounds) if a.client == "lean" else None
        if storm is not None:
            storm.__enter__()                    # connections open (and answered once) before the baseline
        time.sleep(1.0)
        base_threads, base_fds = proc_counts(pid)
        s = Sampler(pid)
        s.start()
        p99s, fails, total = [], [], 0
        try:
            if storm is not None:
                storm.go()
            rounds = storm.rounds() if storm is not None else httpx_rounds(lab.url, a.clients, a.requests, a.rounds)
            cpu0 = proc_cpu_s(pid)
            for i, r in enumerate(rounds):
                cpu1 = proc_cpu_s(pid)
                ms = np.array(r["lat_ms"])
                n = len(ms)
                p99s.append(float(np.percentile(ms, 99)) if n else float("inf"))
                fails += r["fails"]
                total += n
                print(f"  round {i + 1}: {n} e-stops in {r['wall_s']:.2f} s ({n / r['wall_s']:.0f}/s): "
                      f"p50 {np.percentile(ms, 50):.1f} ms, p99 {p99s[-1]:.1f} ms, max {ms.max():.1f} ms, "
                      f"failed {len(r['fails'])}; CPU per request: server {(cpu1 - cpu0) / max(n, 1) * 1e3:.2f} ms "
                      f"(incl. the pause), client {r['client_cpu_s'] / max(n, 1) * 1e3:.3f} ms; "
                      f"load {load_average()}", flush=True)
                cpu0 = proc_cpu_s(pid)
        finally:
            if storm is not None:
                storm.__exit__()
            time.sleep(0.5)
            s.stop_ev.set()
            s.join()
        extra_fds = s.fds - base_fds
        p99 = float(np.median(p99s))
        print(f"e-stop storm ({a.client} client): {a.rounds} x {a.requests} requests from {a.clients} clients, "
              f"{a.robots} robots: p99 {p99:.1f} ms (median of the rounds' p99; goal <= {GOAL_P99_MS:.0f}), "
              f"failed {len(fails)} of {total} (goal 0) {sorted(set(fails))[:5]}; threads {base_threads} -> "
              f"peak {s.threads} (goal <= {GOAL_THREADS}); open files +{extra_fds} (goal <= {GOAL_EXTRA_FILES}); "
              f"load {load_average()}")
        ok = p99 <= GOAL_P99_MS and s.threads <= GOAL_THREADS and extra_fds <= GOAL_EXTRA_FILES and not fails
        print("PASS" if ok else "MISS")
        return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
