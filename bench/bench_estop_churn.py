"""Bench (issue 21 item 7): e-stop under connection churn.

``hil serve`` (the lab twin's robots) with 750 connections trickling request
bodies just under the body timeout (one byte per second each) filling the connection cap (``--max-connections``
slow + 2, as a 1024-file limit gives for 750), 30 threads
cycling connections (connect, GET /api, close), and N e-stops on fresh
connections meanwhile.  Figures: e-stops failed (reset, timeout or not 200;
goal 0) and their p50 / p99.  Exit status 1 on a miss; the load is printed.

    python bench/bench_estop_churn.py [--slow 750] [--cycling 30] [--estops 500] [--quick]
"""
from __future__ import annotations

import argparse
import os
import socket
import sys
import threading
import time

import httpx
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from lab_server import LabServer, load_average  # noqa: E402


def slow_body(port: int) -> socket.socket | None:
    try:
        s = socket.create_connection(("127.0.0.1", port), timeout=5)
        s.sendall(f"PUT /config HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\ncontent-type: application/json\r\n"
                  "content-length: 1000000\r\n\r\n{".encode())
        return s
    except OSError:
        return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--slow", type=int, default=750)
    ap.add_argument("--cycling", type=int, default=30)
    ap.add_argument("--estops", type=int, default=500)
    ap.add_argument("--quick", action="store_true", help="200 slow bodies, 10 cycling, 100 e-stops")
    a = ap.parse_args(argv)
    if a.quick:
        a.slow, a.cycling, a.estops = 200, 10, 100
    print(f"load before: {load_average()}")
    # the cap a 1024-file limit gives (hil.server_conn.plan_limits): the slow bodies fill it
    cap = a.slow + 2
    with LabServer(3, prefix="bench-estop-churn-", serve_args=("--max-connections", str(cap))) as lab:
        port = lab.http_port
        slow = [s for s in (slow_body(port) for _ in range(a.slow)) if s is not None]
        stop = threading.Event()

        def trickle():
            while not stop.is_set():
                for s in list(slow):
                    try:
                        s.sendall(b" ")
                    except OSError:
                        slow.remove(s)          # evicted by the server (or refused): open another
                        s.close()
                        n = slow_body(port)
                        if n is not None:
                            slow.append(n)
                stop.wait(1.0)

        def cycle():
            while not stop.is_set():
                try:
                    with httpx.Client(base_url=lab.url, timeout=5.0) as c:
                        c.get("/api", headers={"connection": "close"})
                except httpx.HTTPError:
                    pass
        ts = [threading.Thread(target=trickle, daemon=True)] + [
            threading.Thread(target=cycle, daemon=True) for _ in range(a.cycling)]
        for t in ts:
            t.start()
        time.sleep(2.0)
        lat, failed = [], []
        for _ in range(a.estops):
            t0 = time.perf_counter()
            try:
                r = httpx.post(lab.url + "/estop", timeout=5.0, headers={"connection": "close"})
                if r.status_code != 200:
                    failed.append(r.status_code)
            except httpx.HTTPError as e:
                failed.append(type(e).__name__)
            lat.append((time.perf_counter() - t0) * 1e3)
        stop.set()
        for s in slow:
            s.close()
    ms = np.array(lat)
    print(f"e-stop under churn: {a.slow} slow bodies + {a.cycling} cycling connections, {len(ms)} e-stops: "
          f"failed {len(failed)} (goal 0) {sorted(set(map(str, failed)))[:5]}, p50 {np.percentile(ms, 50):.1f} ms, "
          f"p99 {np.percentile(ms, 99):.1f} ms; load {load_average()}")
    print("PASS" if not failed else "MISS")
    return 0 if not failed else 1


if __name__ == "__main__":
    sys.exit(main())
