"""Server security against a real uvicorn process: Host allow-list (DNS
rebinding), Origin and token on the WebSocket, one server per data folder,
the access log."""
from __future__ import annotations

import base64
import os
import socket
import subprocess
import sys
import time

import pytest

from test_server_util import ROOT, Server, free_port, lab_twin, robots_moving, trial_state, wait_for

TOKEN = "tok-5f1e0c2a9b7d-secret"
EVIL = "rebind.attacker.example"


def ws_handshake(port: int, host: str, origin: str | None = None, extra: dict | None = None) -> int:
    """Raw WebSocket opening handshake; returns the HTTP status (101 = accepted)."""
    key = base64.b64encode(os.urandom(16)).decode()
    lines = ["GET /ws HTTP/1.1", f"Host: {host}", "Upgrade: websocket", "Connection: Upgrade",
             f"Sec-WebSocket-Key: {key}", "Sec-WebSocket-Version: 13"]
    if origin:
        lines.append(f"Origin: {origin}")
    lines += [f"{k}: {v}" for k, v in (extra or {}).items()]
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        head = s.recv(4096).decode("latin-1")
    return int(head.split(" ", 2)[1])


def test_dns_rebinding_page_cannot_start_trials_replace_config_or_open_ws(tmp_path):
    """A page on rebind.attacker.example resolving to 127.0.0.1: Host and Origin
    match each other but name no host the server answers to."""
    with Server(tmp_path / "data") as srv:
        evil = {"Host": f"{EVIL}:{srv.port}", "Origin": f"http://{EVIL}:{srv.port}"}
        c = srv.client()
        r = c.post("/trials", json={"mode": "fallback", "robots": 2, "start": True}, headers=evil)
        assert r.status_code == 421, r.text
        r = c.put("/config", json={"arena": {"width_m": 3, "height_m": 3}}, headers=evil)
        assert r.status_code == 421, r.text
        assert c.get("/config", headers=evil).status_code == 421          # nothing to read either
        assert ws_handshake(srv.port, evil["Host"], evil["Origin"]) != 101
        # nothing was created or replaced
        assert c.get("/trials").json() == []
        assert c.get("/config").json()["arena"]["width_m"] != 3
        # the loopback names with the server's port pass (the status page's own requests)
        for host in (f"127.0.0.1:{srv.port}", f"localhost:{srv.port}"):
            own = {"Host": host, "Origin": f"http://{host}"}
            assert c.post("/config/validate", json={}, headers=own).status_code == 200
            assert ws_handshake(srv.port, host, own["Origin"]) == 101
        assert c.get("/api", headers={"Host": f"localhost:{srv.port + 1}"}).status_code == 421
        # a rebinding page may stop, never start: stop and e-stop stay open
        assert c.post("/estop", headers=evil).status_code == 200
        tid = c.post("/trials", json={"mode": "fallback", "robots": 2}).json()["id"]
        assert c.post(f"/trials/{tid}/stop", headers=evil).status_code == 200
        assert trial_state(c, tid)["state"] == "stopped"


def test_allowed_host_option_and_beyond_loopback_needs_it(tmp_path):
    with Server(tmp_path / "data", extra=["--allowed-host", "lab-pc.local"]) as srv:
        c = srv.client()
        h = {"Host": f"lab-pc.local:{srv.port}", "Origin": f"http://lab-pc.local:{srv.port}"}
        assert c.post("/config/validate", json={}, headers=h).status_code == 200
        assert c.post("/config/validate", json={}, headers={"Host": f"{EVIL}:{srv.port}"}).status_code == 421
        # an allowed Host with another site's Origin is still cross-origin
        r = c.post("/config/validate", json={}, headers={"Host": h["Host"], "Origin": f"http://{EVIL}"})
        assert r.status_code == 403


@pytest.mark.parametrize("args,token,says", [
    (["--host", "0.0.0.0"], TOKEN, "--allowed-host"),
    (["--require-token"], None, "token is required"),
    (["--host", "0.0.0.0", "--allowed-host", "lab-pc"], None, "token is required"),
    (["--allowed-host", "lab pc"], None, "--allowed-host"),
    (["--header-timeout", "nan"], None, "--header-timeout"),
    (["--max-connections", "3"], None, "--max-connections"),
])
def test_bad_serve_arguments_one_line_exit_2_nothing_written(tmp_path, args, token, says):
    env = {k: v for k, v in os.environ.items() if k not in ("HIL_TOKEN", "HIL_TOKEN_FILE")}
    env["PYTHONPATH"] = str(ROOT)
    if token:
        env["HIL_TOKEN"] = token
    data = tmp_path / "data"
    p = subprocess.run([sys.executable, "-m", "hil.cli", "serve", "--port", str(free_port()), "--data", str(data),
                        *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    assert says in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert not data.exists()                         # nothing written


def test_websocket_needs_the_token_when_required(tmp_path):
    with Server(tmp_path / "data", env={"HIL_TOKEN": TOKEN}, extra=["--require-token"]) as srv:
        host = f"127.0.0.1:{srv.port}"
        assert ws_handshake(srv.port, host) != 101
        assert ws_handshake(srv.port, host, extra={"Authorization": "Bearer wrong"}) != 101
        assert ws_handshake(srv.port, host, extra={"Authorization": f"Bearer {TOKEN}"}) == 101
        # browsers cannot set headers on a WebSocket: the token rides as a subprotocol
        assert ws_handshake(srv.port, host, f"http://{host}",
                            {"Sec-WebSocket-Protocol": f"hil, hil-token.{TOKEN}"}) == 101


def test_access_log_names_who_what_when_and_never_the_token(tmp_path):
    data = tmp_path / "data"
    with Server(data, env={"HIL_TOKEN": TOKEN}, extra=["--require-token"]) as srv:
        c = srv.client()
        auth = {"Authorization": f"Bearer {TOKEN}"}
        tid = c.post("/trials", json={"mode": "fallback", "robots": 2}, headers=auth).json()["id"]
        assert c.post(f"/trials/{tid}/start", headers={"X-HIL-Token": TOKEN}).status_code == 200
        assert c.put("/config", json={}, headers={"Authorization": "Bearer not-it"}).status_code == 401
        assert c.post("/estop").status_code == 200
        c.get("/trials")                                       # reads are not logged
        c.post("/trials", json={"mode": "fallback"}, headers={"Host": f"{EVIL}:{srv.port}"})
        lines = wait_for(lambda: (lambda t: t if len(t) >= 5 else None)(
            (data / "access.log").read_text().splitlines() if (data / "access.log").exists() else []),
            5, what="access log lines")
    text = (data / "access.log").read_text()
    assert TOKEN not in text and "not-it" not in text
    assert TOKEN not in srv.log.read_text()
    for f in data.rglob("*"):
        if f.is_file():
            assert TOKEN.encode() not in f.read_bytes(), f
    rows = [ln.split() for ln in lines]
    # <utc time> <peer> <method> <path> <status> token=... trial=...
    assert all(r[0].endswith("Z") and r[1].startswith("127.0.0.1:") for r in rows)
    got = [(r[2], r[3], r[4], r[5], r[6]) for r in rows]
    assert got == [("POST", "/trials", "201", "token=valid", f"trial={tid}"),
                   ("POST", f"/trials/{tid}/start", "200", "token=valid", f"trial={tid}"),
                   ("PUT", "/config", "401", "token=invalid", "trial=-"),
                   ("POST", "/estop", "200", "token=none", "trial=-"),
                   ("POST", "/trials", "421", "token=none", "trial=-")], got


@pytest.fixture
def lab():
    with lab_twin(3) as twin:
        yield twin


def test_second_server_on_the_same_folder_touches_nothing(lab, tmp_path):
    """The second ``hil serve`` on a folder in use says who holds it, exits 2,
    and neither aborts the first server's trial nor stops its robots."""
    sim, cfg = lab
    data = tmp_path / "data"
    with Server(data, cfg) as srv:
        c = srv.client()
        tid = c.post("/trials", json={"mode": "hardware", "goal": [0.65, 0.0], "start": True}).json()["id"]
        wait_for(lambda: robots_moving(sim) and trial_state(c, tid)["ticks"] > 5, 20, what="robots moving")
        before = {f.name: f.stat().st_mtime_ns for f in data.iterdir() if f.is_file()}
        t0 = time.monotonic()
        second = Server(data, cfg)
        p = subprocess.run(second.cmd, cwd=ROOT, env=second.env, capture_output=True, text=True, timeout=60)
        assert p.returncode == 2, p.stderr
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and str(data) in lines[0] and str(srv.proc.pid) in lines[0], p.stderr
        time.sleep(0.5)
        st = trial_state(c, tid)
        assert st["state"] == "running", st
        assert not any(sim.stopped_at(t0).values()), sim.stopped_at(t0)   # no stop reached the robots
        assert robots_moving(sim)
        assert not any("stop sent" in e["text"] for e in c.get(f"/trials/{tid}/events").json())
        after = {f.name: f.stat().st_mtime_ns for f in data.iterdir() if f.is_file()
                 and f.name in ("lab_config.json", ".lock")}
        assert all(after[k] == before[k] for k in after)
        assert c.post(f"/trials/{tid}/stop").status_code == 200
