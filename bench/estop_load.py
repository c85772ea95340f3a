"""What the e-stop benches share (not a bench itself): a lean HTTP client that
measures the server, not itself.

:func:`run_storm` keeps ``clients`` keep-alive connections, each with one
``POST /estop`` in flight, from ONE thread over a selector, in a child process
of its own (so neither the bench's /proc sampler nor anything else in the
bench shares its GIL).  The request bytes are built once; per request the
client does one ``send`` and one or two ``recv`` calls and finds the status
line and Content-Length: about 20 us of its own CPU, which the bench prints
beside the server's CPU per request.  A latency is the time from the
``send`` to the last byte of the answer (``time.perf_counter_ns``).

:func:`estop_once` is one e-stop on a fresh connection (connect, send, read to
the end of the answer), the way a single button press reaches the server.
"""
from __future__ import annotations

import multiprocessing as mp
import resource
import selectors
import socket
import time


def estop_request(port: int, close: bool = False) -> bytes:
    return (f"POST /estop HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Length: 0\r\n"
            + ("Connection: close\r\n" if close else "") + "\r\n").encode()


def answer_complete(buf: bytes) -> tuple[int, int] | None:
    """(status, bytes used) once ``buf`` holds a whole answer with a Content-Length, else None."""
    end = buf.find(b"\r\n\r\n")
    if end < 0:
        return None
    head = buf[:end].lower()
    i = head.find(b"\r\ncontent-length:")
    n = int(head[i + 17:].split(b"\r\n", 1)[0]) if i >= 0 else 0
    if len(buf) < end + 4 + n:
        return None
    return int(buf[9:12]), end + 4 + n


def estop_once(port: int, timeout_s: float = 5.0) -> tuple[int | str, float]:
    """(status or error name, ms) of one e-stop on a fresh connection (Connection: close)."""
    t0 = time.perf_counter_ns()
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=timeout_s) as s:
            s.sendall(estop_request(port, close=True))
            buf = b""
            while (got := answer_complete(buf)) is None:
                d = s.recv(65536)
                if not d:
                    return "closed", (time.perf_counter_ns() - t0) / 1e6
                buf += d
            return got[0], (time.perf_counter_ns() - t0) / 1e6
    except OSError as e:
        return type(e).__name__, (time.perf_counter_ns() - t0) / 1e6


class _Conn:
    __slots__ = ("sock", "buf", "t0")

    def __init__(self, port: int):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=10.0)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.buf, self.t0 = b"", 0


def _round(conns: list[_Conn], req: bytes, n: int, timeout_s: float) -> tuple[list[float], list[str]]:
    sel = selectors.DefaultSelector()
    lat, fails = [], []
    sent = 0
    for c in conns[:n]:
        c.sock.setblocking(False)
        sel.register(c.sock, selectors.EVENT_READ, c)
        c.t0 = time.perf_counter_ns()
        c.sock.send(req)
        sent += 1
    deadline = time.monotonic() + timeout_s
    while len(lat) + len(fails) < n and time.monotonic() < deadline:
        for key, _ in sel.select(1.0):
            c = key.data
            try:
                d = c.sock.recv(65536)
            except OSError as e:
                d, err = b"", type(e).__name__
            else:
                err = "closed"
            if not d:
                fails.append(err)
                sel.unregister(c.sock)
                continue
            c.buf += d
            got = answer_complete(c.buf)
            if got is None:
                continue
            status, used = got
            lat.append((time.perf_counter_ns() - c.t0) / 1e6)
            if status != 200:
                fails.append(str(status))
            c.buf = c.buf[used:]
            if sent < n:
                c.t0 = time.perf_counter_ns()
                c.sock.send(req)
                sent += 1
    fails += ["timeout"] * (n - len(lat) - len(fails))
    sel.close()
    for c in conns:
        c.sock.setblocking(True)
    return lat, fails


def _storm_child(port: int, clients: int, requests: int, rounds: int, pause_s: float, pipe) -> None:
    req = estop_request(port)
    conns = [_Conn(port) for _ in range(clients)]
    for c in conns:                                # warm up: each connection answered once
        c.sock.sendall(req)
        while answer_complete(c.buf) is None:
            c.buf += c.sock.recv(65536)
        c.buf = b""
    pipe.send("ready")
    pipe.recv()                                    # go
    for _ in range(rounds):
        ru0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        lat, fails = _round(conns, req, requests, timeout_s=60.0)
        ru1, wall = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter() - t0
        cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
        pipe.send({"lat_ms": lat, "fails": fails, "wall_s": wall, "client_cpu_s": cpu})
        time.sleep(pause_s)
    pipe.send("done")
    for c in conns:
        c.sock.close()


class Storm:
    """``with Storm(port, clients, requests, rounds) as s: s.go(); for r in s.rounds(): ...``"""

    def __init__(self, port: int, clients: int = 16, requests: int = 1000, rounds: int = 5, pause_s: float = 0.5):
        ctx = mp.get_context("fork")
        self._pipe, child = ctx.Pipe()
        self.proc = ctx.Process(target=_storm_child, args=(port, clients, requests, rounds, pause_s, child),
                                daemon=True)

    def __enter__(self) -> "Storm":
        self.proc.start()
        if not self._pipe.poll(30) or self._pipe.recv() != "ready":
            raise RuntimeError("the e-stop client did not connect")
        return self

    def go(self) -> None:
        self._pipe.send("go")

    def rounds(self):
        while (msg := self._pipe.recv()) != "done":
            yield msg

    def __exit__(self, *exc) -> None:
        self.proc.join(10)
        if self.proc.is_alive():
            self.proc.kill()
