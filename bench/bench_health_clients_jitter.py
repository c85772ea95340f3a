"""Bench (issue 21 item 8): 64 status pages (``/ws?health=1``, each reading
every message) against a hardware trial's tick jitter.

Hardware trials at the lab's 10 Hz alternate (without, with, with, without,
...); tick jitter = each tick's lateness against its deadline, from the
recorded ticks, the first ``--warmup-s`` of each trial left out.  Figure:
the median over a kind's trials of each trial's p99.  Goal: with <= without
+ 1 ms.  Exit status 1 on a miss; the load is printed beside every trial.

    python bench/bench_health_clients_jitter.py [--clients 64] [--seconds 12] [--rounds 2] [--quick]
"""
from __future__ import annotations

import argparse
import os
import sys
import threading
import time

import numpy as np
from websockets.sync.client import connect

sys.path.insert(0, os.path.dirname(__file__))
from lab_server import LabServer, load_average  # noqa: E402


def page(url: str, stop: threading.Event, counts: list, i: int) -> None:
    try:
        with connect(url, max_size=None) as ws:
            while not stop.is_set():
                try:
                    ws.recv(timeout=0.5)
                    counts[i] += 1
                except TimeoutError:
                    pass
    except Exception:
        pass


def trial(lab: LabServer, seconds: float, warmup_s: float) -> float:
    tid = lab.start_hardware((0.65, 0.0), record_rrd=False)["id"]
    time.sleep(seconds)
    lab.stop(tid)
    late = lab.tick_lateness_ms(tid)
    late = late[int(warmup_s * 10):]
    return float(np.percentile(late, 99)) if late.size else float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, default=64)
    ap.add_argument("--seconds", type=float, default=12.0)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--warmup-s", type=float, default=2.0)
    ap.add_argument("--budget-ms", type=float, default=1.0)
    ap.add_argument("--quick", action="store_true", help="1 round of 6 s trials")
    a = ap.parse_args(argv)
    if a.quick:
        a.rounds, a.seconds = 1, 6.0
    res = {"without": [], "with": []}
    with LabServer(3, prefix="bench-health-jitter-") as lab:
        trial(lab, 3.0, 0.0)                       # warm-up trial (kernels, links)
        url = f"ws://127.0.0.1:{lab.http_port}/ws?health=1"
        for rnd in range(a.rounds):
            for kind in (("without", "with") if rnd % 2 == 0 else ("with", "without")):
                stop, counts, ts = threading.Event(), [0] * a.clients, []
                if kind == "with":
                    ts = [threading.Thread(target=page, args=(url, stop, counts, i), daemon=True)
                          for i in range(a.clients)]
                    for t in ts:
                        t.start()
                    time.sleep(1.0)
                p99 = trial(lab, a.seconds, a.warmup_s)
                stop.set()
                for t in ts:
                    t.join(5)
                res[kind].append(p99)
                print(f"  {kind:7s} p99 {p99:.2f} ms" + (f" ({sum(counts)} messages to {a.clients} pages)"
                                                       if kind == "with" else "") + f"; load {load_average()}",
                      flush=True)
    wo, wi = float(np.median(res["without"])), float(np.median(res["with"]))
    ok = wi <= wo + a.budget_ms
    print(f"tick jitter p99: without {wo:.2f} ms, with {a.clients} health clients {wi:.2f} ms "
          f"(+{wi - wo:.2f} ms, goal <= +{a.budget_ms:.0f} ms); load {load_average()}")
    print("PASS" if ok else "MISS")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
