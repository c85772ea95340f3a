"""Bench: a hardware-mode trial's tick jitter while the server answers status requests.

Starts the lab simulator (virtual e-pucks on ptys, poses over loopback UDP)
and ``hil serve`` as processes on 127.0.0.1 (``lab_server.LabServer``), runs
a hardware trial at 10 Hz, and hits ``GET /trials/{id}`` at ``--rate``
requests per second for ``--seconds`` (bounded: at most rate x seconds
requests, loopback only).  Optionally a fallback trial (simulated time, its
own process) runs beside it.

Target: tick jitter p99 <= 10 ms (lateness of each tick start against its
10 Hz deadline, measured by the trial's WallClock).  Exit status 1 if missed.

    python bench/bench_server_jitter.py [--rate 100] [--seconds 15] [--with-fallback]
"""
from __future__ import annotations

import argparse
import json
import sys
import time

from lab_server import LabServer, load_average


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=100.0, help="status requests per second")
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--robots", type=int, default=5)
    ap.add_argument("--with-fallback", action="store_true", help="run a fallback trial beside the hardware one")
    ap.add_argument("--target-ms", type=float, default=10.0)
    args = ap.parse_args()
    if not (0 < args.rate <= 500 and 0 < args.seconds <= 120):
        ap.error("rate must be in (0, 500] and seconds in (0, 120]")
    with LabServer(args.robots) as lab:
        c = lab.c
        tid = lab.start_hardware([0.65, 0.0])["id"]
        fb = None
        if args.with_fallback:
            fb = c.post("/trials", json={"mode": "fallback", "max_time_s": 3000, "start": True}).json()["id"]
        time.sleep(1.0)
        load0 = load_average()
        n_max = int(args.rate * args.seconds)
        period = 1.0 / args.rate
        lat = []
        t0 = time.monotonic()
        for k in range(n_max):
            delay = t0 + k * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            a = time.perf_counter()
            r = c.get(f"/trials/{tid}")
            lat.append(time.perf_counter() - a)
            if r.status_code != 200:
                print(f"status request {k}: {r.status_code}", file=sys.stderr)
        load_s = time.monotonic() - t0
        if fb:
            c.post(f"/trials/{fb}/stop")
        jit = lab.stop(tid)["summary"]["tick_jitter"]
        lat.sort()
        res = {"requests": len(lat), "achieved_rate_hz": round(len(lat) / load_s, 1),
               "request_ms_p50": round(lat[len(lat) // 2] * 1e3, 2),
               "request_ms_p99": round(lat[int(len(lat) * 0.99)] * 1e3, 2),
               "ticks": jit["n"], "tick_jitter_ms_p50": round(jit["p50_ms"], 3),
               "tick_jitter_ms_p99": round(jit["p99_ms"], 3), "tick_jitter_ms_max": round(jit["max_ms"], 3),
               "with_fallback": bool(fb), "robots": len(lab.ports),
               "load_average": f"{load0} -> {load_average()}"}
        print(json.dumps(res))
        ok = jit["p99_ms"] <= args.target_ms
        print(f"tick jitter p99 {jit['p99_ms']:.2f} ms (target <= {args.target_ms} ms, load average "
              f"{res['load_average']}): {'OK' if ok else 'MISSED'}")
        return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
