"""A hardware trial whose store stalls or fails (lab simulator: virtual e-pucks
on ptys, poses over UDP; the server in-process so the store can be slowed).

The control loop must keep its tick rate while SQLite is slow, every tick
must still reach SQLite and the CSV, and a store that fails must end the
trial with every robot stopped."""
from __future__ import annotations

import socket
import time

import pytest
from fastapi.testclient import TestClient

from hil.grf_server import ServerSettings, create_app
from hil.lab_config import parse_lab_config
from hil.store import Store
from sim_fallback.lab_sim import LabSim
from test_server_util import csv_rows, free_port, lab_world, robots_moving, trial_state, wait_ended, wait_for

STALL_S = 0.8                     # longer than the links' 0.5 s deadman


@pytest.fixture
def lab():
    port = free_port(socket.SOCK_DGRAM)
    sim = LabSim(lab_world(3, port)).start()
    yield sim, parse_lab_config(sim.lab_config(pose_port=port))
    sim.close()


def test_a_stalled_store_delays_the_record_not_the_ticks(lab, tmp_path, monkeypatch):
    sim, cfg = lab
    original = Store.add_metrics

    def slow_add_metrics(self, rows):
        time.sleep(STALL_S)
        return original(self, rows)
    monkeypatch.setattr(Store, "add_metrics", slow_add_metrics)
    with TestClient(create_app(ServerSettings(cfg, data_dir=tmp_path / "data"))) as c:
        tid = c.post("/trials", json={"mode": "hardware", "goal": [0.65, 0.0], "start": True}).json()["id"]
        wait_for(lambda: trial_state(c, tid)["state"] == "running", 15, what="running")
        time.sleep(3.0)
        assert c.post(f"/trials/{tid}/stop").status_code == 200
        st = wait_ended(c, tid, 60)
        time.sleep(0.3)
        assert not robots_moving(sim)
    s = st["summary"]
    jit, ran = s["tick_jitter"], s["tick_jitter"]["n"]
    print(f"store stalled {STALL_S} s per write: tick jitter p99 {jit['p99_ms']:.1f} ms over {ran} ticks; "
          f"{s['ticks_recorded']} ticks recorded")
    assert st["state"] == "stopped", st
    assert ran >= 20                                   # ~3 s at 10 Hz although each write took 0.8 s
    assert jit["p99_ms"] < 100.0
    # nothing lost: every tick the loop ran is in SQLite and in the CSV
    assert s["ticks_recorded"] >= ran
    with TestClient(create_app(ServerSettings(cfg, data_dir=tmp_path / "data"))) as c:
        m = c.get(f"/trials/{tid}/metrics", params={"limit": 1000}).json()
    ticks = [r["tick"] for r in (m["rows"] if isinstance(m, dict) else m)]
    assert ticks == list(range(s["ticks_recorded"]))
    assert csv_rows(tmp_path / "data" / "trials" / str(tid) / "poses.csv") == s["ticks_recorded"]


def test_a_failing_store_fails_the_trial_and_stops_the_robots(lab, tmp_path, monkeypatch):
    sim, cfg = lab
    original = Store.add_metrics
    writes = {"n": 0, "failed_at": None}

    def failing_add_metrics(self, rows):
        writes["n"] += 1
        if writes["n"] > 20:
            writes["failed_at"] = writes["failed_at"] or time.monotonic()
            raise OSError("disk full")
        return original(self, rows)
    monkeypatch.setattr(Store, "add_metrics", failing_add_metrics)
    with TestClient(create_app(ServerSettings(cfg, data_dir=tmp_path / "data"))) as c:
        tid = c.post("/trials", json={"mode": "hardware", "goal": [0.65, 0.0], "start": True}).json()["id"]
        wait_for(lambda: writes["failed_at"] is not None, 30, what="the store to fail")
        t_fail = writes["failed_at"]
        st = wait_ended(c, tid, 10)
        stops = wait_for(lambda: (lambda d: d if all(d.values()) else None)(sim.stopped_at(t_fail)), 2,
                         what="every robot stopped")
        time.sleep(0.3)
        assert not robots_moving(sim)
    print(f"store failed: every robot stopped {(max(stops.values()) - t_fail) * 1e3:.0f} ms later")
    assert st["state"] == "failed" and "recording failed" in st["error"] and "disk full" in st["error"], st
