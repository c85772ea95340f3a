"""Bench: a hardware-mode trial's tick jitter while the server answers status requests.

Starts the lab simulator (virtual e-pucks on ptys, poses over loopback UDP)
and ``hil serve`` as processes on 127.0.0.1, runs a hardware trial at 10 Hz,
and hits ``GET /trials/{id}`` at ``--rate`` requests per second for
``--seconds`` (bounded: at most rate x seconds requests, loopback only).
Optionally a fallback trial (simulated time, its own process) runs beside it.

Target: tick jitter p99 <= 10 ms (lateness of each tick start against its
10 Hz deadline, measured by the trial's WallClock).  Exit status 1 if missed.

    python bench/bench_server_jitter.py [--rate 100] [--seconds 15] [--with-fallback]
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
    tmp = Path(tempfile.mkdtemp(prefix="bench-server-"))
    pose_port, http_port = free_port(socket.SOCK_DGRAM), free_port()
    lab_yaml = tmp / "lab.yaml"
    procs = []
    try:
        sim = subprocess.Popen([sys.executable, "-m", "sim_fallback.lab_sim", "--robots", str(args.robots),
                                "--pose-port", str(pose_port), "--write-lab", str(lab_yaml)],
                               cwd=ROOT, stdout=subprocess.PIPE, text=True)
        procs.append(sim)
        ports = json.loads(sim.stdout.readline())["ports"]
        srv = subprocess.Popen([sys.executable, "-m", "hil.cli", "serve", "--port", str(http_port),
                                "--data", str(tmp / "data"), "--config", str(lab_yaml)], cwd=ROOT)
        procs.append(srv)
        url = f"http://127.0.0.1:{http_port}"
        c = httpx.Client(base_url=url, timeout=5.0)
        for _ in range(300):
            try:
                if c.get("/api").status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.1)
        tid = c.post("/trials", json={"mode": "hardware", "goal": [0.65, 0.0], "max_time_s": 600,
                                      "start": True}).json()["id"]
        while c.get(f"/trials/{tid}").json()["state"] != "running":
            time.sleep(0.05)
        fb = None
        if args.with_fallback:
            fb = c.post("/trials", json={"mode": "fallback", "max_time_s": 3000, "start": True}).json()["id"]
        time.sleep(1.0)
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
        c.post(f"/trials/{tid}/stop")
        if fb:
            c.post(f"/trials/{fb}/stop")
        while (st := c.get(f"/trials/{tid}").json())["state"] in ("starting", "running"):
            time.sleep(0.05)
        jit = st["summary"]["tick_jitter"]
        lat.sort()
        res = {"requests": len(lat), "achieved_rate_hz": round(len(lat) / load_s, 1),
               "request_ms_p50": round(lat[len(lat) // 2] * 1e3, 2),
               "request_ms_p99": round(lat[int(len(lat) * 0.99)] * 1e3, 2),
               "ticks": jit["n"], "tick_jitter_ms_p50": round(jit["p50_ms"], 3),
               "tick_jitter_ms_p99": round(jit["p99_ms"], 3), "tick_jitter_ms_max": round(jit["max_ms"], 3),
               "with_fallback": bool(fb), "robots": len(ports)}
        print(json.dumps(res))
        ok = jit["p99_ms"] <= args.target_ms
        print(f"tick jitter p99 {jit['p99_ms']:.2f} ms (target <= {args.target_ms} ms): {'OK' if ok else 'MISSED'}")
        return 0 if ok else 1
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()


if __name__ == "__main__":
    sys.exit(main())
