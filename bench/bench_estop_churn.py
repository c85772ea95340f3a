"""Bench (issue 21 item 7): e-stop under connection churn.

``hil serve`` (the lab twin's robots) with 750 connections trickling request
bodies just under the body timeout (one byte per second each) filling the
connection cap (``--max-connections`` slow + 2, as a 1024-file limit gives
for 750), 30 threads cycling connections (connect, GET /api, close), and N
e-stops on fresh connections meanwhile, one after another.

How it measures: the slow bodies and the cycling connections run in a child
process of their own (raw sockets; a trickled body the server evicts is
reopened as soon as the server closes it, so the cap stays full); the e-stops are sent from this
process, each on a new connection (connect, one send, read to the end of the
answer), timed from the connect to the answer's last byte.  Figures:
e-stops failed (reset, timeout or not 200; goal 0) and their p50 / p99 / max,
with the churn's own figures (cycles per second, bodies reopened after an
eviction).  Exit status 1 on a miss; the load is printed.

    python bench/bench_estop_churn.py [--slow 750] [--cycling 30] [--estops 500] [--quick]
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import selectors
import socket
import sys
import threading
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from estop_load import answer_complete, estop_once  # noqa: E402
from lab_server import LabServer, load_average  # noqa: E402


def slow_body(port: int) -> socket.socket | None:
    try:
        s = socket.create_connection(("127.0.0.1", port), timeout=5)
        s.sendall(f"PUT /config HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\ncontent-type: application/json\r\n"
                  "content-length: 1000000\r\n\r\n{".encode())
        return s
    except OSError:
        return None


def cycle_once(port: int) -> bool:
    """connect, GET /api (Connection: close), read the answer, close; True when answered."""
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
            s.sendall(f"GET /api HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\n\r\n".encode())
            buf = b""
            while answer_complete(buf) is None:
                d = s.recv(65536)
                if not d:
                    return False
                buf += d
            return True
    except OSError:
        return False


def churn(port: int, n_slow: int, n_cycling: int, pipe) -> None:
    """The child process: slow bodies (trickled, reopened when evicted) and cycling connections."""
    slow = [s for s in (slow_body(port) for _ in range(n_slow)) if s is not None]
    stop = threading.Event()
    counts = {"cycles": 0, "cycles_failed": 0, "reopened": 0}

    def trickle():
        sel = selectors.DefaultSelector()
        for s in slow:
            sel.register(s, selectors.EVENT_READ)
        next_byte = time.monotonic() + 1.0
        while not stop.is_set():
            for key, _ in sel.select(max(0.0, next_byte - time.monotonic())):
                sel.unregister(key.fileobj)       # the server closed it (evicted): open another at once
                key.fileobj.close()
                slow.remove(key.fileobj)
                counts["reopened"] += 1
                n = slow_body(port)
                if n is not None:
                    slow.append(n)
                    sel.register(n, selectors.EVENT_READ)
            if time.monotonic() >= next_byte:
                next_byte += 1.0
                for s in list(slow):
                    try:
                        s.sendall(b" ")
                    except OSError:
                        pass                      # seen closed by the selector
        sel.close()

    def cycle():
        while not stop.is_set():
            counts["cycles" if cycle_once(port) else "cycles_failed"] += 1
    ts = [threading.Thread(target=trickle, daemon=True)] + [
        threading.Thread(target=cycle, daemon=True) for _ in range(n_cycling)]
    for t in ts:
        t.start()
    pipe.send(len(slow))
    pipe.recv()                               # stop
    stop.set()
    for t in ts:
        t.join(10)
    for s in slow:
        s.close()
    pipe.send(counts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--slow", type=int, default=750)
    ap.add_argument("--cycling", type=int, default=30)
    ap.add_argument("--estops", type=int, default=500)
    ap.add_argument("--quick", action="store_true", help="200 slow bodies, 10 cycling, 100 e-stops")
    a = ap.parse_args(argv)
    if a.quick:
        a.slow, a.cycling, a.estops = 200, 10, 100
    print(f"load before: {load_average()}", flush=True)
    # the cap a 1024-file limit gives (hil.server_conn.plan_limits): the slow bodies fill it
    cap = a.slow + 2
    with LabServer(3, prefix="bench-estop-churn-", serve_args=("--max-connections", str(cap))) as lab:
        ctx = mp.get_context("fork")
        pipe, child_end = ctx.Pipe()
        child = ctx.Process(target=churn, args=(lab.http_port, a.slow, a.cycling, child_end), daemon=True)
        child.start()
        opened = pipe.recv()
        time.sleep(2.0)
        lat, failed = [], []
        t0 = time.monotonic()
        for _ in range(a.estops):
            status, ms = estop_once(lab.http_port, timeout_s=5.0)
            lat.append(ms)
            if status != 200:
                failed.append(status)
        took = time.monotonic() - t0
        pipe.send("stop")
        counts = pipe.recv() if pipe.poll(30) else {}
        child.join(10)
    ms = np.array(lat)
    print(f"  churn: {opened} slow bodies opened, {counts.get('reopened', '?')} reopened after an eviction; "
          f"{counts.get('cycles', 0) / took:.0f} cycles/s answered, {counts.get('cycles_failed', '?')} not")
    print(f"e-stop under churn: {a.slow} slow bodies + {a.cycling} cycling connections, {len(ms)} e-stops: "
          f"failed {len(failed)} (goal 0) {sorted(set(map(str, failed)))[:5]}, p50 {np.percentile(ms, 50):.1f} ms, "
          f"p99 {np.percentile(ms, 99):.1f} ms, max {ms.max():.1f} ms; load {load_average()}")
    print("PASS" if not failed else "MISS")
    return 0 if not failed else 1


if __name__ == "__main__":
    sys.exit(main())
