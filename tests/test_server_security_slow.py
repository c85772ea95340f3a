"""Stop and e-stop stay reachable: 2000 half-open connections against a real
uvicorn process under a 1024 open-file limit, and stop / e-stop sent chunked
or with a large body.  The latency goal itself is in
bench/bench_estop_slow_clients.py (p99 < 50 ms)."""
from __future__ import annotations

import sys
import time

from test_server_util import ROOT, Server, trial_state, wait_ended, wait_for

sys.path.insert(0, str(ROOT / "bench"))
from bench_estop_slow_clients import LorisProcess, estop_once, serve_cmd  # noqa: E402

HEADER_TIMEOUT_S = 2.0


def _server(tmp_path, nofile=1024) -> Server:
    srv = Server(tmp_path / "data")
    srv.cmd = serve_cmd(srv.port, srv.data, nofile, "--header-timeout", str(HEADER_TIMEOUT_S))
    return srv


def test_estop_answers_through_2000_half_open_connections_at_1024_files(tmp_path):
    with _server(tmp_path) as srv:
        loris = LorisProcess(srv.port, 2000)
        t0 = time.monotonic()
        try:
            answers = []
            for _ in range(50):
                try:
                    answers.append(estop_once(srv.port, timeout_s=2.0)[0])
                except OSError as e:                     # timed out: the e-stop was unreachable
                    answers.append(repr(e))
                time.sleep(0.02)
            assert answers == [200] * 50, answers
            # the half-open connections are closed by the server after the header deadline
            time.sleep(max(0.0, HEADER_TIMEOUT_S + 3.0 - (time.monotonic() - t0)))
        finally:
            counts = loris.finish()
        assert counts["opened"] == 2000 and counts["open"] == 0, counts
        assert srv.client().get("/api").status_code == 200


def _running_trial(c) -> int:
    tid = c.post("/trials", json={"mode": "fallback", "robots": 2, "max_time_s": 600, "realtime_factor": 1,
                                  "record_rrd": False, "start": True}).json()["id"]
    wait_for(lambda: trial_state(c, tid)["state"] == "running", 30, what="running")
    return tid


def test_stop_and_estop_accepted_whatever_the_body_framing(tmp_path):
    with _server(tmp_path, nofile=None) as srv:
        c = srv.client()
        big = b"x" * (1100 * 1024)
        tid = _running_trial(c)
        assert estop_once(srv.port, 5.0, body=b'{"why": 1}', chunked=True, path=f"/trials/{tid}/stop")[0] == 200
        assert wait_ended(c, tid, 20)["state"] == "stopped"
        tid = _running_trial(c)
        assert estop_once(srv.port, 5.0, body=big, path=f"/trials/{tid}/stop")[0] == 200
        assert wait_ended(c, tid, 20)["state"] == "stopped"
        tid = _running_trial(c)
        assert estop_once(srv.port, 5.0, body=big, chunked=True)[0] == 200
        assert wait_ended(c, tid, 20)["state"] == "estopped"
        tid = _running_trial(c)
        assert estop_once(srv.port, 5.0, body=big)[0] == 200
        assert wait_ended(c, tid, 20)["state"] == "estopped"
        # everything else still refuses unbounded bodies
        assert estop_once(srv.port, 5.0, body=big, path="/config/validate")[0] == 413
        assert estop_once(srv.port, 5.0, body=b"{}", chunked=True, path="/config/validate")[0] == 411
        assert c.get("/api").status_code == 200


def test_a_request_head_sent_byte_by_byte_is_cut_at_the_deadline(tmp_path):
    """Slowloris: a head that trickles in never completes; the deadline counts
    from the connection, not from the last byte."""
    import socket
    with _server(tmp_path, nofile=None) as srv:
        s = socket.create_connection(("127.0.0.1", srv.port), timeout=10)
        t0 = time.monotonic()
        closed_at = None
        for ch in b"POST /trials HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Pad: " + b"a" * 200:
            try:
                s.send(bytes([ch]))
            except OSError:
                closed_at = time.monotonic()
                break
            s.settimeout(0.25)
            try:
                if s.recv(1) == b"":
                    closed_at = time.monotonic()
                    break
            except socket.timeout:
                pass
        s.close()
        assert closed_at is not None and closed_at - t0 < HEADER_TIMEOUT_S + 2.0


def test_a_quiet_websocket_is_not_cut_by_the_request_deadlines(tmp_path):
    from websockets.sync.client import connect
    with _server(tmp_path, nofile=None) as srv:
        with connect(f"ws://127.0.0.1:{srv.port}/ws") as ws:
            assert ws.recv(timeout=5)                       # hello
            time.sleep(HEADER_TIMEOUT_S + 1.5)                # nothing to say for longer than the deadline
            ws.ping().wait(5)                               # still open
