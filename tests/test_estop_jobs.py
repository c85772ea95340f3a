"""Robots driven by a calibration job, against the lab twin and a real
uvicorn server: POST /estop stops them for good (the job's own links latch
the stop), a hardware trial and a robots job never both hold the robots, the
standby links let go of the ports during a job, and a restart after a SIGKILL
mid-job stops the robots (the firmware has no watchdog)."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest
from websockets.sync.client import connect

from hil.lab_config import load_lab_config, parse_lab_config, save_lab_config
from test_server_util import ROOT, Server, lab_twin, robots_moving, trial_state, wait_ended, wait_for


@pytest.fixture
def twin(tmp_path):
    """The lab twin (2 robots) and its lab file (the server writes results there)."""
    with lab_twin(2) as (sim, cfg):
        lab = tmp_path / "lab.yaml"
        save_lab_config(parse_lab_config(cfg), lab)
        yield sim, lab


def _job(c, jid) -> dict:
    return c.get(f"/calibrations/{jid}").json()


def _ended(c, jid, timeout_s=15.0) -> dict:
    return wait_for(lambda: (lambda j: j if j["state"] != "running" else None)(_job(c, jid)), timeout_s,
                    0.05, f"job {jid} to end")


def _driving(sim, c, jid, timeout_s=30.0) -> None:
    wait_for(lambda: robots_moving(sim) and _job(c, jid)["progress"] > 0.03, timeout_s, 0.02,
             "the robots job driving a robot")


def _never_moving(sim, for_s: float) -> None:
    deadline = time.monotonic() + for_s
    while time.monotonic() < deadline:
        assert not robots_moving(sim), f"a robot drives again after the e-stop: {sim.commanded()}"
        time.sleep(0.01)


def test_estop_cancels_a_robots_job_and_latches_its_links(twin, tmp_path):
    sim, lab = twin
    with Server(tmp_path / "data", extra=("--config", str(lab))) as srv:
        c = srv.client()
        jid = c.post("/calibrations/robots", json={}).json()["id"]
        _driving(sim, c, jid)
        t0 = time.monotonic()
        r = c.post("/estop")
        assert r.status_code == 200, r.text
        stops = wait_for(lambda: (lambda d: d if all(d.values()) else None)(sim.stopped_at(t0)), 2,
                         what="every robot stopped")
        print(f"robots job e-stop: every robot stopped {(max(stops.values()) - t0) * 1e3:.1f} ms after "
              "POST /estop")
        # the job's next ticks (every 0.1 s) and a link recovery must not drive again
        _never_moving(sim, 1.5)
        body = r.json()
        assert body["calibrations"] == [jid] and body["configured_robots_stop_sent"], body
        j = _ended(c, jid)
        assert j["state"] == "cancelled" and "E-STOP" in j["message"], j
        assert load_lab_config(lab).robot("e1").calibration is None      # nothing written
        _never_moving(sim, 0.3)


def test_hardware_trial_start_and_robots_job_exclude_each_other(twin, tmp_path):
    sim, lab = twin
    with Server(tmp_path / "data", extra=("--config", str(lab))) as srv:
        c = srv.client()
        r = c.post("/trials", json={"mode": "hardware"})          # created, not started
        assert r.status_code == 201, r.text
        tid = r.json()["id"]
        jid = c.post("/calibrations/robots", json={}).json()["id"]
        _driving(sim, c, jid)
        r = c.post(f"/trials/{tid}/start")                         # the robots are the job's
        assert r.status_code == 409 and "calibration" in r.json()["detail"], r.text
        assert trial_state(c, tid)["state"] == "created"
        assert c.post("/calibrations/robots", json={}).status_code == 409       # one job at a time
        r = c.post("/robots/e1/ping")                                # no second connection to its port
        assert r.status_code == 409, r.text
        assert c.post(f"/calibrations/{jid}/cancel").json()["ok"]
        assert _ended(c, jid)["state"] == "cancelled"
        # now the trial starts; while it runs a robots job is refused
        assert c.post(f"/trials/{tid}/start").status_code == 200
        r = c.post("/calibrations/robots", json={})
        assert r.status_code == 409 and "hardware trial" in r.json()["detail"], r.text
        st = wait_for(lambda: (lambda st: st if st["ticks"] > 3 or st["state"] not in ("starting", "running")
                               else None)(trial_state(c, tid)), 30, what="trial ticks")
        assert st["state"] == "running", (st["state"], st["error"], c.get(f"/trials/{tid}/events").json())
        r = c.post("/calibrations", json={"kind": "robots", "params": {}})
        assert r.status_code == 409, r.text
        assert c.post(f"/trials/{tid}/stop").status_code == 200
        assert wait_ended(c, tid, 15)["state"] == "stopped"
        assert len(c.get("/calibrations").json()) == 1                   # no refused job left a row
        time.sleep(0.3)
        assert not robots_moving(sim)


def test_standby_links_let_go_of_the_ports_during_a_robots_job(twin, tmp_path):
    sim, lab = twin
    with Server(tmp_path / "data", extra=("--config", str(lab))) as srv:
        c = srv.client()
        with connect(f"ws://127.0.0.1:{srv.port}/ws?health=1") as ws:
            def health():
                while True:
                    m = json.loads(ws.recv(timeout=5))
                    if m["type"] == "health":
                        return m
            wait_for(lambda: health()["source"] == "standby", 15, 0.0, "standby links open")
            jid = c.post("/calibrations/robots", json={}).json()["id"]
            t0 = time.monotonic()
            sources = []
            while time.monotonic() - t0 < 3.0:
                m = health()
                if time.monotonic() - t0 > 0.3:
                    sources.append(m["source"])
            assert sources and "standby" not in sources, sources
            assert _job(c, jid)["state"] == "running"
            assert c.post(f"/calibrations/{jid}/cancel").json()["ok"]
            assert _ended(c, jid)["state"] == "cancelled"
            wait_for(lambda: health()["source"] == "standby", 15, 0.0, "standby links back after the job")
        time.sleep(0.3)
        assert not robots_moving(sim)


def test_restart_after_sigkill_mid_job_stops_the_robots(twin, tmp_path):
    sim, lab = twin
    data = tmp_path / "data"
    srv = Server(data, extra=("--config", str(lab))).start()
    try:
        c = srv.client()
        jid = c.post("/calibrations/robots", json={}).json()["id"]
        _driving(sim, c, jid)
        srv.kill()
    finally:
        srv.stop()
    time.sleep(0.3)
    assert robots_moving(sim), "robots stopped by themselves: the test cannot show the restart stops them"
    t_restart = time.monotonic()
    with Server(data, extra=("--config", str(lab))) as srv2:
        c = srv2.client()
        stops = sim.stopped_at(t_restart)
        assert all(stops.values()), stops
        assert not robots_moving(sim)
        rec = c.get("/api").json()["recovery"]
        assert jid in rec["aborted_jobs"] and rec["aborted"] == [], rec
        assert all(rec["stopped"].values()), rec
        j = _job(c, jid)
        assert j["state"] == "aborted" and "stop sent" in j["message"], j
        print(f"restart after SIGKILL mid-job: robots stopped {max(stops.values()) - t_restart:.2f} s "
              "after the restart began")


def test_sigterm_mid_job_stops_the_robots_before_the_server_exits(twin, tmp_path):
    """F13: uvicorn re-raises SIGTERM after the lifespan (no atexit): the
    lifespan itself stops every robot."""
    sim, lab = twin
    srv = Server(tmp_path / "data", extra=("--config", str(lab))).start()
    try:
        c = srv.client()
        jid = c.post("/calibrations/robots", json={}).json()["id"]
        _driving(sim, c, jid)
        t0 = time.monotonic()
        srv.proc.send_signal(signal.SIGTERM)
        srv.proc.wait(20)
    finally:
        srv.stop()
    assert all(sim.stopped_at(t0).values())
    time.sleep(0.3)
    assert not robots_moving(sim)


# ------------------------------------------------------------------ CLI
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_calibrate_robots_interrupted_stops_robots_one_line_exit_130(twin, tmp_path, sig):
    sim, lab = twin
    before = lab.read_text()
    p = subprocess.Popen([sys.executable, "-m", "hil.cli", "calibrate", "robots", "--config", str(lab), "--quiet"],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: robots_moving(sim) or p.poll() is not None, 30, 0.02, "the routine driving")
        assert p.poll() is None, p.communicate()
        p.send_signal(sig)
        out, err = p.communicate(timeout=20)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(5)
    assert p.returncode == 130, err
    lines = [ln for ln in err.strip().splitlines() if "is unsigned" not in ln]   # the pose source's warning
    assert "Traceback" not in err and len(lines) == 1, err
    assert "interrupted" in err and "stop" in err
    time.sleep(0.3)
    assert not robots_moving(sim)
    assert lab.read_text() == before
