"""``hil serve`` answers a plain ``POST /estop`` at the connection (the e-stop
door, hil/server_conn.py + hil/routes/estop.py): the same answer as the app's
route, on a connection that goes on serving as before, and never ahead of a
request the app was handed first.  Real uvicorn server, raw sockets; the
ordering case drives the connection protocol directly, so that two requests
fall in one turn of the event loop."""
from __future__ import annotations

import asyncio
import json
import socket

from test_server_util import Server, wait_for

from hil.server_conn import ConnectionGuard


def _read_answer(s: socket.socket, buf: bytes = b"") -> tuple[int, dict, bytes, bytes]:
    """(status, headers, body, the bytes after it) of one answer with a Content-Length."""
    while b"\r\n\r\n" not in buf:
        d = s.recv(65536)
        assert d, f"closed before an answer: {buf!r}"
        buf += d
    head, rest = buf.split(b"\r\n\r\n", 1)
    lines = head.decode("latin-1").split("\r\n")
    headers = [tuple(x.strip() for x in ln.split(":", 1)) for ln in lines[1:]]
    n = int(dict((k.lower(), v) for k, v in headers)["content-length"])
    while len(rest) < n:
        d = s.recv(65536)
        assert d, "closed inside a body"
        rest += d
    return int(lines[0].split()[1]), headers, rest[:n], rest[n:]


def _closed(s: socket.socket, timeout_s: float = 3.0) -> bool:
    s.settimeout(timeout_s)
    try:
        return s.recv(1) == b""
    except OSError:
        return True


def test_the_door_answers_as_the_route_does(tmp_path):
    """Door (``/estop``) and route (``/estop?via=app``, which the door leaves to
    the app): same status, header names in the same order, same values but the
    date, same body fields and types; any Host and Origin; one access-log line each."""
    data = tmp_path / "data"
    with Server(data) as srv:
        answers = []
        for target in ("/estop", "/estop?via=app"):
            with socket.create_connection(("127.0.0.1", srv.port)) as s:
                s.sendall(f"POST {target} HTTP/1.1\r\nHost: rebind.attacker.example\r\n"
                          "Origin: http://evil.example\r\nContent-Length: 0\r\n\r\n".encode())
                answers.append(_read_answer(s)[:3])
        lines = wait_for(lambda: (lambda t: t if len(t) >= 2 else None)(
            (data / "access.log").read_text().splitlines() if (data / "access.log").exists() else []),
            5, what="access log lines")
    (st_door, h_door, b_door), (st_app, h_app, b_app) = answers
    assert st_door == st_app == 200
    assert [k.lower() for k, _ in h_door] == [k.lower() for k, _ in h_app]
    same = lambda h: [(k.lower(), v) for k, v in h if k.lower() not in ("date", "content-length")]  # noqa: E731
    assert same(h_door) == same(h_app)
    assert ("x-frame-options", "DENY") in same(h_door)
    door, app = json.loads(b_door), json.loads(b_app)
    assert list(door) == list(app) == ["trials", "calibrations", "configured_robots_stop_sent", "handled_in_ms"]
    assert {k: type(v) for k, v in door.items()} == {k: type(v) for k, v in app.items()}
    assert [ln.split()[2:] for ln in lines] == [["POST", "/estop", "200", "token=none", "trial=-"]] * 2


def test_a_kept_alive_connection_goes_on_after_an_estop(tmp_path):
    """An e-stop with a body (Content-Length or chunked, never read) and a request
    pipelined behind it on one connection: both answered, in order; ``Connection:
    close`` and HTTP/1.0 close the connection after the e-stop's answer."""
    with Server(tmp_path / "data") as srv:
        host = f"Host: 127.0.0.1:{srv.port}\r\n"
        with socket.create_connection(("127.0.0.1", srv.port)) as s:
            s.sendall(f"POST /estop HTTP/1.1\r\n{host}Content-Length: 5\r\n\r\nhello"
                      f"GET /api HTTP/1.1\r\n{host}\r\n".encode())
            st1, _, body1, rest = _read_answer(s)
            st2, _, body2, rest = _read_answer(s, rest)
            assert (st1, st2) == (200, 200) and "trials" in json.loads(body1) and json.loads(body2)
            s.sendall(f"POST /estop HTTP/1.1\r\n{host}Transfer-Encoding: chunked\r\n\r\n"
                      f"3\r\nabc\r\n0\r\n\r\nPOST /estop HTTP/1.1\r\n{host}Content-Length: 0\r\n\r\n".encode())
            st3, _, _, rest = _read_answer(s, rest)
            st4, _, _, rest = _read_answer(s, rest)
            assert (st3, st4) == (200, 200) and rest == b""
            s.sendall(f"GET /api HTTP/1.1\r\n{host}\r\n".encode())
            assert _read_answer(s)[0] == 200
        for req in (f"POST /estop HTTP/1.1\r\n{host}Connection: close\r\nContent-Length: 0\r\n\r\n",
                    f"POST /estop HTTP/1.0\r\n{host}Content-Length: 0\r\n\r\n"):
            with socket.create_connection(("127.0.0.1", srv.port)) as s:
                s.sendall(req.encode())
                status, headers, _, rest = _read_answer(s)
                assert status == 200 and rest == b"" and _closed(s), req
                if "1.1" in req:
                    assert ("connection", "close") in [(k.lower(), v) for k, v in headers]


# ------------------------------------------------ ordering, one loop turn
class _Transport(asyncio.Transport):
    def __init__(self, port: int):
        super().__init__()
        self.out, self.closed, self.port = bytearray(), False, port

    def get_extra_info(self, name, default=None):
        return {"sockname": ("127.0.0.1", 8000), "peername": ("127.0.0.1", self.port)}.get(name, default)

    def write(self, data):
        self.out += data

    def is_closing(self):
        return self.closed

    def close(self):
        self.closed = True

    def pause_reading(self):
        pass

    def resume_reading(self):
        pass


def test_a_request_the_app_got_first_is_seen_before_the_estop():
    """A trial's start handed to the app, then an e-stop parsed in the same turn
    of the event loop: the app's handler runs first (it reads the e-stop
    generation on arrival, so the e-stop stops that trial), then the door."""
    import uvicorn
    from uvicorn.server import ServerState
    order = []

    async def app(scope, receive, send):
        order.append(f"app {scope['method']} {scope['path']}")
        await send({"type": "http.response.start", "status": 201, "headers": [(b"content-length", b"2")]})
        await send({"type": "http.response.body", "body": b"{}"})

    class Door:
        def answer(self, client, headers):
            order.append("e-stop")
            return 200, [(b"content-length", b"2"), (b"content-type", b"application/json")], b"{}"

    async def main():
        config = uvicorn.Config(app, log_level="warning", lifespan="off")
        config.load()
        guard = ConnectionGuard(100)
        guard.estop = Door()
        proto_class, state = guard.protocol_class(), ServerState()
        a, b = (proto_class(config=config, server_state=state, app_state={}) for _ in range(2))
        ta, tb = _Transport(50001), _Transport(50002)
        a.connection_made(ta)
        b.connection_made(tb)
        a.data_received(b"POST /trials HTTP/1.1\r\nHost: x\r\nContent-Length: 2\r\n\r\n{}")
        b.data_received(b"POST /estop HTTP/1.1\r\nHost: x\r\nContent-Length: 0\r\n\r\n")
        for _ in range(20):
            await asyncio.sleep(0)
        return ta, tb
    ta, tb = asyncio.run(main())
    assert order == ["app POST /trials", "e-stop"], order
    assert tb.out.startswith(b"HTTP/1.1 200 ") and tb.out.endswith(b"\r\n\r\n{}") and not tb.closed
    assert ta.out.startswith(b"HTTP/1.1 201 ")
