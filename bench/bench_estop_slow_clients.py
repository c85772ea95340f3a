"""Bench: /estop latency while thousands of half-open connections sit on the server.

Starts ``hil serve`` on 127.0.0.1 under a lowered open-file limit
(``--nofile``, soft = hard, so the server cannot raise it), opens ``--clients``
connections that send half a request head (or nothing) and then hang, and
times ``--estops`` fresh ``POST /estop`` requests (connect -> status line), one
every 10 ms, while the hanging connections are kept up: each one the server
closes is reopened at once (slowloris).  Loopback only, bounded in time.

Target: /estop p99 < 50 ms.  Exit status 1 if missed (or any e-stop failed).

    python bench/bench_estop_slow_clients.py [--clients 2000] [--estops 200] [--nofile 1024]
"""
from __future__ import annotations

import argparse
import errno
import os
import selectors
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
GOAL_P99_MS = 50.0
_WRAP = ("import resource, runpy, sys; n = int(sys.argv[1]); "
         "resource.setrlimit(resource.RLIMIT_NOFILE, (n, n)); "
         "sys.argv = ['hil'] + sys.argv[2:]; runpy.run_module('hil.cli', run_name='__main__')")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve_cmd(port: int, data: Path, nofile: int | None, *extra: str) -> list[str]:
    args = ["serve", "--port", str(port), "--data", str(data), *extra]
    if nofile is None:
        return [sys.executable, "-m", "hil.cli", *args]
    return [sys.executable, "-c", _WRAP, str(nofile), *args]


class Slowloris:
    """Keeps ``n`` connections open that never finish their request head."""

    def __init__(self, port: int, n: int, reopen: bool = True):
        self.port, self.n, self.reopen = port, n, reopen
        self.sel = selectors.DefaultSelector()
        self.closed_by_server = 0
        self.opened = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _open(self, k: int) -> None:
        s = socket.socket()
        s.setblocking(False)
        try:
            s.connect(("127.0.0.1", self.port))
        except BlockingIOError:
            pass
        except OSError:
            s.close()
            return
        self.opened += 1
        # half the clients send part of a head, the rest nothing at all
        self.sel.register(s, selectors.EVENT_WRITE | selectors.EVENT_READ, k % 2 == 0)

    def start(self) -> "Slowloris":
        for k in range(self.n):
            self._open(k)
        self._thread.start()
        return self

    def open_now(self) -> int:
        return len(self.sel.get_map())

    def _run(self) -> None:
        k = self.n
        while not self._stop.is_set():
            for key, ev in self.sel.select(0.05):
                s = key.fileobj
                if ev & selectors.EVENT_WRITE:
                    if key.data:
                        try:
                            s.send(b"POST /trials HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: app")
                        except OSError:
                            pass
                    self.sel.modify(s, selectors.EVENT_READ, key.data)
                    continue
                try:
                    got = s.recv(4096)
                except BlockingIOError:
                    continue
                except OSError:
                    got = b""
                if not got:                       # the server closed it
                    self.closed_by_server += 1
                    self.sel.unregister(s)
                    s.close()
                    if self.reopen and not self._stop.is_set():
                        k += 1
                        self._open(k)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        for key in list(self.sel.get_map().values()):
            key.fileobj.close()
        self.sel.close()


def run_loris(port: int, n: int, reopen: bool) -> None:
    """Child-process entry: hold the slow connections until stdin closes
    (in its own process, so the timed client never waits for its GIL)."""
    loris = Slowloris(port, n, reopen).start()
    print(f"ready {loris.opened}", flush=True)
    sys.stdin.read()
    print(f"closed_by_server {loris.closed_by_server} opened {loris.opened} open {loris.open_now()}", flush=True)
    loris.close()


class LorisProcess:
    """``Slowloris`` in a child process."""

    def __init__(self, port: int, n: int, reopen: bool = False):
        self.proc = subprocess.Popen([sys.executable, __file__, "--as-loris", str(port), str(n), str(int(reopen))],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if not line.startswith("ready"):
            raise RuntimeError(f"slow clients did not start: {line!r}")
        self.opened = int(line.split()[1])

    def finish(self) -> dict:
        out, _ = self.proc.communicate("", timeout=30)
        words = out.split()
        return {words[i]: int(words[i + 1]) for i in range(0, len(words) - 1, 2)}


def estop_once(port: int, timeout_s: float = 2.0, body: bytes | None = None, chunked: bool = False,
               path: str = "/estop") -> tuple[int, float]:
    """One fresh connection, ``POST path``; returns (status, ms to the status line)."""
    head = f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\n"
    if chunked:
        head += "Transfer-Encoding: chunked\r\n\r\n"
        payload = b"".join(b"%x\r\n%s\r\n" % (len(c), c) for c in [body or b"{}"] * 4) + b"0\r\n\r\n"
    else:
        payload = body or b""
        head += f"Content-Length: {len(payload)}\r\n\r\n"
    t0 = time.perf_counter()
    with socket.create_connection(("127.0.0.1", port), timeout=timeout_s) as s:
        s.sendall(head.encode())
        try:
            s.sendall(payload)
        except OSError:
            pass                                  # the answer may already be on its way
        buf = b""
        while b"\r\n" not in buf:
            chunk = s.recv(4096)
            if not chunk:
                break
            buf += chunk
    ms = (time.perf_counter() - t0) * 1e3
    status = int(buf.split(b" ", 2)[1]) if buf.startswith(b"HTTP/") else 0
    return status, ms


def wait_up(url: str, proc, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError("server exited")
        try:
            if httpx.get(url + "/api", timeout=0.5).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise RuntimeError("server did not come up")


def pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q / 100 * (len(xs) - 1))))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, default=2000, help="half-open connections kept up")
    ap.add_argument("--estops", type=int, default=200, help="timed POST /estop requests")
    ap.add_argument("--reopen", action="store_true",
                    help="reopen every slow connection the server closes at once (a flood, not a fixed set)")
    ap.add_argument("--nofile", type=int, default=1024, help="server's RLIMIT_NOFILE (soft = hard); 0: unchanged")
    args = ap.parse_args()
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        cmd = serve_cmd(port, Path(tmp) / "data", args.nofile or None)
        env = dict(os.environ, PYTHONPATH=os.environ.get("PYTHONPATH", str(ROOT)))
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        loris = None
        try:
            wait_up(f"http://127.0.0.1:{port}", proc)
            loris = LorisProcess(port, args.clients, reopen=args.reopen)
            time.sleep(1.0)
            lat, bad = [], 0
            for _ in range(args.estops):
                try:
                    st, ms = estop_once(port)
                except OSError:
                    st, ms = 0, 2000.0
                bad += st != 200
                lat.append(ms)
                time.sleep(0.01)
            counts = loris.finish()
            loris = None
        finally:
            if loris is not None:
                loris.proc.kill()
            proc.terminate()
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
    p50, p99, mx = pct(lat, 50), pct(lat, 99), max(lat)
    worst = sorted(range(len(lat)), key=lambda i: -lat[i])[:3]
    print("slowest: " + ", ".join(f"#{i} {lat[i]:.1f} ms" for i in worst))
    print(f"/estop with {args.clients} half-open clients (server RLIMIT_NOFILE {args.nofile or 'unchanged'}): "
          f"{len(lat)} requests, {bad} failed, p50 {p50:.2f} ms, p99 {p99:.2f} ms, max {mx:.2f} ms; "
          f"{counts.get('opened')} slow connections opened, {counts.get('closed_by_server')} closed by the "
          f"server, {counts.get('open')} open at the end; goal p99 < {GOAL_P99_MS:.0f} ms")
    return 0 if (bad == 0 and p99 < GOAL_P99_MS) else 1


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--as-loris":
        run_loris(int(sys.argv[2]), int(sys.argv[3]), bool(int(sys.argv[4])))
        sys.exit(0)
    sys.exit(main())
