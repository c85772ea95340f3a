"""One owner per lab device (issue 21 item 3 and the data lock): a second
``hil serve`` on the same lab file (another data folder), ``hil calibrate
robots`` during ``hil serve``, and a second server after ``DATA/.lock`` was
deleted, all through the real commands on the lab twin: each gets one line
naming the device (or folder) and the holder's PID, exits 2 and touches
nothing, while the first server's hardware trial goes on and delivers."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import httpx
import pytest
import yaml

from test_server_util import (ROOT, Server, event_kind, lab_twin, robots_moving, trial_state, trial_story, wait_ended,
                              wait_for)

GOAL = [-0.2, 0.0]          # the twin's object starts at (-0.45, 0): a short transport


@pytest.fixture
def lab():
    with lab_twin(3) as twin:
        yield twin


def run_refused(cmd, timeout_s: float = 30.0) -> subprocess.CompletedProcess | None:
    """Run ``cmd``; None when it is still running after ``timeout_s`` (it then is killed)."""
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = p.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        p.kill()
        p.communicate()
        return None
    return subprocess.CompletedProcess(cmd, p.returncode, out, err)


def audited(log, *args) -> list[str]:
    """``hil ARGS`` under the audit hook of tests/audited_hil.py."""
    return [sys.executable, str(ROOT / "tests" / "audited_hil.py"), str(log), *args]


def touched_devices(log, cfg) -> list:
    """What the audited process did to the lab: opened a robot port or a lock
    folder's lock file for writing (fine: that is how it asks), bound the pose port..."""
    import json
    ports = {os.path.realpath(r["port"]) for r in cfg["robots"]}
    pose = str(cfg["pose_source"]["port"])
    out = []
    for line in (log.read_text().splitlines() if log.exists() else []):
        ev = json.loads(line)
        if ev[0] == "open" and os.path.realpath(ev[1]) in ports:
            out.append(ev)
        elif ev[0] in ("socket.bind", "socket.connect") and f", {pose})" in ev[1]:
            out.append(ev)
    return out


def test_second_server_on_the_same_lab_file_is_refused_and_touches_nothing(lab, tmp_path):
    sim, cfg = lab
    with Server(tmp_path / "data", cfg) as srv:
        lab_file = srv.cmd[srv.cmd.index("--config") + 1]
        c = srv.client()
        tid = c.post("/trials", json={"mode": "hardware", "goal": [0.1, 0.0], "start": True,
                                      "max_time_s": 150}).json()["id"]
        wait_for(lambda: robots_moving(sim) and trial_state(c, tid)["ticks"] > 5, 20, what="robots moving")
        other = tmp_path / "other-data"
        second = Server(other, extra=("--config", lab_file))
        log = tmp_path / "second.audit"
        p = run_refused(audited(log, *second.cmd[3:]))
        running = trial_state(c, tid)["state"] == "running"
        assert p is not None, "the second server started on the first one's robots"
        lines = p.stderr.strip().splitlines()
        print("second server:", p.stderr.strip())
        assert p.returncode == 2 and len(lines) == 1, p.stderr
        assert any(f"port {r['port']} is in use" in lines[0] for r in cfg["robots"]), lines
        assert f"process {srv.proc.pid}" in lines[0], lines
        assert not other.exists()                                  # wrote nothing
        with pytest.raises(httpx.HTTPError):                       # bound nothing
            httpx.get(second.url + "/api", timeout=0.5)
        assert running, "the trial ended before the second server was refused: the test shows nothing"
        # the second process opened no robot port and bound no pose port (its audit log),
        # and wrote nothing but its request for the locks
        assert log.exists() and not touched_devices(log, cfg), touched_devices(log, cfg)
        writes = [e for e in map(json.loads, log.read_text().splitlines()) if e[0] == "open" and e[2]]
        assert all(os.path.basename(e[1]).startswith("hil-") or e[1].startswith(str(other))
                   or "__pycache__" in e[1] for e in writes), writes
        st = wait_ended(c, tid, 200)
        # nothing the refused server could have harmed: no link lost, no pose stale, no robot
        # held, and the pose stream had one sender throughout
        harm = [e["text"] for e in c.get(f"/trials/{tid}/events").json()
                if event_kind(e["text"]) in ("link_lost", "pose_stale", "held")
                or any(w in e["text"] for w in ("second sender", "sender changed", "refused"))]
        assert not harm, trial_story(c, tid)
        assert st["state"] == "finished" and st["summary"]["delivered"], trial_story(c, tid)
        print("first server's trial:", st["summary"]["ended_by"], st["summary"]["transport_time_s"], "s")


def test_calibrate_robots_during_serve_is_refused_and_touches_nothing(lab, tmp_path):
    sim, cfg = lab
    with Server(tmp_path / "data", cfg) as srv:
        lab_file = srv.cmd[srv.cmd.index("--config") + 1]
        before = open(lab_file, "rb").read()
        log = tmp_path / "calibrate.audit"
        p = run_refused(audited(log, "calibrate", "robots", "--config", lab_file, "--quiet"), timeout_s=60)
        assert p is not None, "hil calibrate robots drove the served robots for a minute"
        print("calibrate robots:", p.stderr.strip())
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1, p.stderr + p.stdout
        assert any(f"port {r['port']} is in use" in lines[0] for r in cfg["robots"]), lines
        assert f"process {srv.proc.pid}" in lines[0], lines
        assert open(lab_file, "rb").read() == before
        assert log.exists() and not touched_devices(log, cfg), touched_devices(log, cfg)
        # the server still drives them
        c = srv.client()
        tid = c.post("/trials", json={"mode": "hardware", "goal": GOAL, "start": True}).json()["id"]
        wait_for(lambda: trial_state(c, tid)["ticks"] > 5 and robots_moving(sim), 20, what="trial drives")
        assert c.post(f"/trials/{tid}/stop").status_code == 200
        assert wait_ended(c, tid, 20)["state"] == "stopped"


def test_deleting_the_data_lock_file_lets_no_second_server_in(tmp_path):
    data = tmp_path / "data"
    with Server(data) as srv:
        (data / ".lock").unlink()
        second = Server(data)
        p = run_refused(second.cmd)
        assert p is not None, "a second server started on the data folder once .lock was deleted"
        lines = p.stderr.strip().splitlines()
        print("after rm DATA/.lock:", p.stderr.strip())
        assert p.returncode == 2 and len(lines) == 1, p.stderr
        assert str(data) in lines[0] and f"process {srv.proc.pid}" in lines[0], lines
        assert not (data / ".lock").exists()                     # the refused one wrote nothing
        assert srv.client().get("/api").status_code == 200


def test_put_config_naming_devices_another_server_holds_is_409(lab, tmp_path):
    sim, cfg = lab
    with Server(tmp_path / "a", cfg) as first, Server(tmp_path / "b") as second:
        c = second.client()
        r = c.put("/config", json=cfg)
        assert r.status_code == 409, r.text
        detail = r.json()["detail"]
        assert any(f"port {r['port']} is in use" in detail for r in cfg["robots"]), detail
        assert f"process {first.proc.pid}" in detail, detail
        assert c.get("/config").json()["robots"] == []               # nothing changed
        assert not (tmp_path / "b" / "lab_config.json").exists()
        # the first one lets its devices go when its lab changes; then the second may take them
        other = dict(cfg, robots=[], pose_source={"kind": "none"})
        assert first.client().put("/config", json=other).status_code == 200
        r = c.put("/config", json=cfg)
        assert r.status_code == 200, r.text
        saved = yaml.safe_load((tmp_path / "b" / "lab_config.json").read_text())
        assert [x["port"] for x in saved["robots"]] == [x["port"] for x in cfg["robots"]]
