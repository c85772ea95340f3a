"""Hardware mode against the lab simulator (virtual e-pucks on ptys, poses over
UDP): e-stop latency, one hardware trial at a time, SIGKILL and recovery."""
from __future__ import annotations

import sqlite3
import threading
import time

import pytest
from websockets.sync.client import connect

from sim_fallback.lab_sim import LabSim
from test_server_util import (Server, csv_rows, free_port, lab_twin, lab_world, recv_json, robots_moving, trial_state,
                              wait_ended, wait_for, ws_url)
import socket


@pytest.fixture
def lab():
    with lab_twin(3) as twin:
        yield twin


def test_hardware_trial_estop_within_one_tick_and_second_refused(lab, tmp_path):
    sim, cfg = lab
    with Server(tmp_path / "data", cfg) as srv:
        c = srv.client()
        r = c.post("/trials", json={"mode": "hardware", "goal": [0.65, 0.0], "start": True})
        assert r.status_code == 201, r.text
        tid = r.json()["id"]
        wait_for(lambda: trial_state(c, tid)["state"] == "running", 15, what="running")
        wait_for(lambda: robots_moving(sim) and trial_state(c, tid)["ticks"] > 10, 15, what="robots moving")
        # a second hardware trial is refused while this one runs
        r2 = c.post("/trials", json={"mode": "hardware", "goal": [0.65, 0.0], "start": True})
        assert r2.status_code == 409 and "hardware trial" in r2.json()["detail"], r2.text
        robots = c.get("/robots").json()
        assert all(rb["in_trial"] == tid and rb["link"]["state"] == "connected" for rb in robots)
        assert all(rb["link"]["battery_raw"] for rb in robots)
        assert all(rb["link"]["latency_ms_median"] is not None for rb in robots)
        t0 = time.monotonic()
        r = c.post("/estop")
        assert r.status_code == 200 and tid in r.json()["trials"]
        stops = wait_for(lambda: (lambda d: d if all(d.values()) else None)(sim.stopped_at(t0)), 2,
                         what="every robot stopped")
        latency_ms = (max(stops.values()) - t0) * 1e3
        print(f"hardware e-stop: every robot stopped {latency_ms:.1f} ms after POST /estop "
              f"({latency_ms / 100:.2f} ticks at 10 Hz)")
        assert latency_ms <= 100.0
        st = wait_ended(c, tid, 10)
        assert st["state"] == "estopped"
        time.sleep(0.3)
        assert not robots_moving(sim)
        jit = st["summary"]["tick_jitter"]
        print(f"tick jitter p50 {jit['p50_ms']:.2f} ms p99 {jit['p99_ms']:.2f} ms over {jit['n']} ticks")
        # the refused trial can start now
        tid2 = r2 and c.post("/trials", json={"mode": "hardware", "goal": [0.65, 0.0]}).json()["id"]
        assert c.post(f"/trials/{tid2}/start").status_code == 200
        wait_for(lambda: trial_state(c, tid2)["ticks"] > 3, 15, what="second trial ticks")
        assert c.post(f"/trials/{tid2}/stop").status_code == 200
        assert wait_ended(c, tid2, 10)["state"] == "stopped"
        time.sleep(0.3)
        assert not robots_moving(sim)


def test_sigkill_keeps_every_tick_and_restart_aborts_and_stops_robots(lab, tmp_path):
    sim, cfg = lab
    data = tmp_path / "data"
    srv = Server(data, cfg).start()
    try:
        c = srv.client()
        tid = c.post("/trials", json={"mode": "hardware", "goal": [0.65, 0.0], "start": True}).json()["id"]
        seen = {"tick": -1}
        stop_ws = threading.Event()

        def watch():
            try:
                with connect(ws_url(srv, tid)) as ws:
                    while not stop_ws.is_set():
                        m = recv_json(ws, 5)
                        if m["type"] == "tick":
                            seen["tick"] = max(seen["tick"], m["tick"])
            except Exception:
                pass
        th = threading.Thread(target=watch, daemon=True)
        th.start()
        wait_for(lambda: seen["tick"] >= 30 and robots_moving(sim), 20, what="30 ticks seen with robots moving")
        last_seen = seen["tick"]
        srv.kill()
        t_kill = time.monotonic()
        stop_ws.set()
    finally:
        srv.stop()
    # robots keep their last command (as real e-pucks do) until someone stops them
    time.sleep(0.3)
    assert robots_moving(sim), "robots stopped by themselves: the test cannot show the restart stops them"
    db = sqlite3.connect(str(data / "trials.sqlite"))
    ticks = [r[0] for r in db.execute("SELECT tick FROM metrics WHERE trial_id=? ORDER BY tick", (tid,))]
    state = db.execute("SELECT state FROM trials WHERE id=?", (tid,)).fetchone()[0]
    db.close()
    rows = csv_rows(data / "trials" / str(tid) / "poses.csv")
    print(f"SIGKILL: last tick seen over WebSocket {last_seen}; SQLite holds ticks 0..{ticks[-1]} "
          f"({len(ticks)} rows), poses.csv {rows} rows")
    assert state == "running"
    assert ticks == list(range(len(ticks))) and ticks[-1] >= last_seen
    # a batch's CSV rows are written just before its SQLite rows (the writer
    # thread batches the ticks that queued while it wrote; normally one)
    assert 0 <= rows - len(ticks) <= 10
    # restart: the trial is marked aborted and every configured robot gets stop
    srv2 = Server(data, cfg)
    t_restart = time.monotonic()
    with srv2:                     # __enter__ starts it (once)
        c = srv2.client()
        st = trial_state(c, tid)
        assert st["state"] == "aborted", st
        assert tid in c.get("/api").json()["recovery"]["aborted"]
        stops = sim.stopped_at(t_restart)
        assert all(stops.values()), stops
        assert not robots_moving(sim)
        ev = [e["text"] for e in c.get(f"/trials/{tid}/events").json()]
        assert any("aborted" in e for e in ev) and any("stop sent" in e for e in ev)
        print(f"restart: robots stopped {max(stops.values()) - t_kill:.2f} s after the kill "
              f"({max(stops.values()) - t_restart:.2f} s after the restart began)")


@pytest.mark.parametrize("same_key", [True, False])
def test_signed_pose_source_drives_only_on_frames_signed_with_the_lab_key(tmp_path, same_key):
    """pose_source.key_file: the lab simulator signs its datagrams; with the
    lab's key the robots are driven; with any other key every frame is
    dropped, the trial fails to start saying why, and no robot moves."""
    lab_key = tmp_path / "lab.key"
    lab_key.write_bytes(b"the-lab-shared-key-0001")
    sim_key = lab_key
    if not same_key:
        sim_key = tmp_path / "other.key"
        sim_key.write_bytes(b"someone-else-key-000002")
    port = free_port(socket.SOCK_DGRAM)
    sim = LabSim(lab_world(3, port), pose_key_file=str(sim_key)).start()
    try:
        cfg = sim.lab_config(pose_port=port)
        cfg["pose_source"]["key_file"] = str(lab_key)
        with Server(tmp_path / "data", cfg) as srv:
            c = srv.client()
            r = c.post("/trials", json={"mode": "hardware", "goal": [0.65, 0.0], "start": True})
            assert r.status_code == 201, r.text
            tid = r.json()["id"]
            if not same_key:
                st = wait_ended(c, tid, 20)
                assert st["state"] == "failed" and "datagrams rejected" in st["error"], st
                assert not robots_moving(sim)
                return
            wait_for(lambda: trial_state(c, tid)["ticks"] > 15, 20, what="ticks")
            moved = False
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline and not moved:
                moved = robots_moving(sim)
                time.sleep(0.05)
            assert moved
            assert c.post(f"/trials/{tid}/stop").status_code == 200
            wait_ended(c, tid, 10)
            time.sleep(0.3)
            assert not robots_moving(sim)
    finally:
        sim.close()
