"""Issue 21 item 7: a request body trickled just under the body timeout does
not hold its connection forever: at the connection cap the oldest such
connection is evicted, so an e-stop on a new connection is served as a
normal request (real uvicorn server)."""
from __future__ import annotations

import socket
import time

from test_server_util import Server

CAP = 16


def _slow_body(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port))
    s.sendall(f"PUT /config HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\ncontent-type: application/json\r\n"
              "content-length: 100000\r\n\r\n{".encode())
    return s


def _trickle(socks) -> None:
    for s in socks:
        try:
            s.sendall(b" ")
        except OSError:
            pass


def _closed_by_server(s: socket.socket) -> bool:
    s.setblocking(False)
    try:
        return s.recv(4096) == b""
    except BlockingIOError:
        return False
    except OSError:
        return True


def test_trickled_bodies_are_evicted_at_the_cap(tmp_path):
    with Server(tmp_path / "data", extra=("--max-connections", str(CAP), "--body-timeout", "5")) as srv:
        slow = []
        for _ in range(CAP):
            slow.append(_slow_body(srv.port))
            time.sleep(0.02)
        time.sleep(0.5)
        _trickle(slow)
        c = srv.client()
        answers = []
        for _ in range(5):               # each a new connection beyond the cap
            r = c.post("/estop", headers={"connection": "close"})
            answers.append(r.status_code)
            _trickle(slow)
            time.sleep(0.1)
        # normal requests (not stop-only) are served too: each takes an evicted body's place
        api = []
        for _ in range(5):
            api.append(c.get("/api", headers={"connection": "close"}).status_code)
            _trickle(slow)
        time.sleep(0.3)
        closed = sum(_closed_by_server(s) for s in slow)
        for s in slow:
            s.close()
        assert answers == [200] * 5, answers
        assert api == [200] * 5, api
        assert closed >= 1, f"{closed} of {CAP} trickled bodies were evicted"
