"""Issue 21 item 8: one health message per beat, built and encoded once for
every status page (real uvicorn server); a client that never reads stalls nobody."""
from __future__ import annotations

import json
import socket
import threading
import time

from websockets.sync.client import connect

from test_server_util import Server


def _collect(url: str, for_s: float, out: list, ready: threading.Barrier) -> None:
    with connect(url) as ws:
        ready.wait(10)
        end = time.monotonic() + for_s
        while time.monotonic() < end:
            try:
                m = ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            d = json.loads(m)
            if d.get("type") == "health":
                out.append((time.monotonic(), m))


def test_health_message_is_built_once_for_every_page(tmp_path):
    with Server(tmp_path / "data") as srv:
        url = f"ws://127.0.0.1:{srv.port}/ws?health=1"
        # a page that never reads (its socket's buffers fill): nobody waits for it
        stuck = socket.create_connection(("127.0.0.1", srv.port))
        stuck.sendall(f"GET /ws?health=1 HTTP/1.1\r\nHost: 127.0.0.1:{srv.port}\r\nUpgrade: websocket\r\n"
                      "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                      "Sec-WebSocket-Version: 13\r\n\r\n".encode())
        n = 6
        got = [[] for _ in range(n)]
        ready = threading.Barrier(n)
        ts = [threading.Thread(target=_collect, args=(url, 3.0, got[i], ready)) for i in range(n)]
        for t in ts:
            t.start()
        for t in ts:
            t.join(30)
        stuck.close()
        texts = [[m for _, m in g] for g in got]
        assert all(len(t) >= 4 for t in texts), [len(t) for t in texts]
        # built once: a beat (its wall_time) is the very same text on every page that got it ...
        by_beat: dict[float, set[str]] = {}
        for t in texts:
            for m in t:
                by_beat.setdefault(json.loads(m)["wall_time"], set()).add(m)
        assert all(len(v) == 1 for v in by_beat.values()), [sorted(v) for v in by_beat.values() if len(v) > 1]
        # ... and the pages got the same beats: of the middle of client 0's messages, each other
        # page has most (a page whose queue filled under load drops its oldest, by design; a
        # message built per page would share none)
        mid = texts[0][1:-1]
        for other in texts[1:]:
            shared = sum(m in set(other) for m in mid)
            assert shared >= max(2, len(mid) // 2), (shared, len(mid))
