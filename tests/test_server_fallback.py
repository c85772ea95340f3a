"""The server with fallback and replay trials, through the API alone, against a real uvicorn process."""
from __future__ import annotations

import time

import pytest
from websockets.sync.client import connect

from test_server_util import Server, csv_rows, recv_json, trial_state, wait_ended, wait_for, ws_url


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with Server(tmp_path_factory.mktemp("srv") / "data") as s:
        yield s


def test_fallback_trial_watched_live_and_delivered_then_replayed(server):
    c = server.client()
    with connect(ws_url(server)) as ws:
        hello = recv_json(ws, 5)
        assert hello["type"] == "hello"
        r = c.post("/trials", json={"mode": "fallback", "scenario": "real-robot", "goal": [0.0, 0.0],
                                    "seed": 1, "max_time_s": 200, "start": True})
        assert r.status_code == 201, r.text
        tid = r.json()["id"]
        ticks, states = [], []
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            m = recv_json(ws, 30)
            if m.get("trial") != tid:
                continue
            if m["type"] == "tick":
                ticks.append(m)
            elif m["type"] == "state":
                states.append(m["state"])
                if m["state"] in ("finished", "stopped", "failed", "estopped"):
                    break
    assert states[-1] == "finished", states
    assert len(ticks) >= 5 and ticks[-1]["delivered"]
    assert ticks[0]["t"] < ticks[-1]["t"]
    st = trial_state(c, tid)
    s = st["summary"]
    assert s["delivered"] and s["ended_by"] == "delivered"
    n = s["ticks_recorded"]
    assert s["control_rate_hz"] == 10.0
    assert n == round(s["sim_time_s"] * s["control_rate_hz"]) + 1
    assert len(c.get(f"/trials/{tid}/metrics", params={"limit": 100000}).json()) == n
    assert csv_rows(c.get(f"/trials/{tid}/poses.csv").text) == n
    rrd = c.get(f"/trials/{tid}/recording.rrd")
    assert rrd.status_code == 200 and len(rrd.content) > 1000
    assert c.get(f"/trials/{tid}/summary").json()["delivered"]
    # replay the recorded poses through the controller
    r = c.post("/trials", json={"mode": "replay", "replay_of": tid, "goal": [0.0, 0.0], "start": True})
    assert r.status_code == 201, r.text
    rep = wait_ended(c, r.json()["id"], 60)
    assert rep["state"] == "finished", rep
    assert rep["summary"]["ended_by"] == "source_ended"
    assert rep["summary"]["ticks_recorded"] >= n - 2


def test_goal_change_and_robot_failure_during_a_trial(server):
    c = server.client()
    r = c.post("/trials", json={"mode": "fallback", "robots": 4, "seed": 2, "realtime_factor": 10,
                                "max_time_s": 120, "start": True})
    tid = r.json()["id"]
    wait_for(lambda: trial_state(c, tid)["ticks"] > 20, 30, what="ticks")
    assert c.post(f"/trials/{tid}/goal", json={"goal": [0.3, 0.4]}).status_code == 200
    assert c.post(f"/trials/{tid}/fail", json={"robot": 1}).status_code == 200
    assert c.post(f"/trials/{tid}/fail", json={"robot": 9}).status_code == 422
    assert c.post(f"/trials/{tid}/goal", json={"goal": [5.0, 0.0]}).status_code == 422
    wait_for(lambda: (lambda s: s["live"] and s["live"]["status"].get("goal") == [0.3, 0.4]
                      and s["live"]["status"]["states"][1] == "dead")(trial_state(c, tid)), 20,
             what="goal change and failure applied")
    assert c.post(f"/trials/{tid}/stop").status_code == 200
    st = wait_ended(c, tid, 30)
    assert st["state"] == "stopped"
    s = st["summary"]
    assert 1 in s["failed_robots"]
    m = c.get(f"/trials/{tid}/metrics", params={"limit": 100000}).json()
    assert m[-1]["goal_x"] == 0.3 and m[-1]["goal_y"] == 0.4 and m[-1]["states"][1] == "dead"
    assert c.post(f"/trials/{tid}/goal", json={"goal": [0.0, 0.0]}).status_code == 409


@pytest.mark.parametrize("scenario, rate_hz", [("real-robot", 10.0), ("real-robot-paper-real", 15.0)])
def test_estop_stops_fallback_robots_within_one_tick(server, scenario, rate_hz):
    c = server.client()
    tid = c.post("/trials", json={"mode": "fallback", "scenario": scenario, "robots": 5, "realtime_factor": 1,
                                  "max_time_s": 300, "start": True}).json()["id"]
    wait_for(lambda: trial_state(c, tid)["ticks"] > 15, 30, what="ticks")
    r = c.post("/estop")
    assert r.status_code == 200 and tid in r.json()["trials"]
    st = wait_ended(c, tid, 20)
    assert st["state"] == "estopped"
    p = st["summary"]["process"]
    # simulated time the plant moved between the e-stop reaching the trial and the end
    assert p["estop_latency_ticks"] <= 1.0, p
    # counted in the trial's own control periods (not a literal 0.1 s)
    assert st["summary"]["control_rate_hz"] == rate_hz
    assert p["estop_latency_ticks"] == pytest.approx((p["final_plant_t"] - p["estop_plant_t"]) * rate_hz, abs=2e-3)
    assert p["final_commands_zero"]
    print(f"fallback e-stop: plant advanced {p['estop_latency_ticks']} ticks after the e-stop")


def test_bad_input_is_4xx(server):
    c = server.client()
    assert c.post("/trials", json={"mode": "fallback", "scenario": "nope"}).status_code == 422
    r = c.post("/trials", json={"mode": "fallback", "goal": [9, 9]})
    assert r.status_code == 422 and "goal" in r.json()["detail"]
    r = c.post("/trials", json={"mode": "fallback", "controller": {"bogus": 1}})
    assert r.status_code == 422 and "controller.bogus" in r.json()["detail"]
    r = c.post("/trials", json={"mode": "hardware"})
    assert r.status_code == 422 and "no robots" in r.json()["detail"]
    assert c.get("/trials/999999").status_code == 404
    assert c.get("/trials/1/..%2F..%2F..%2Fetc%2Fpasswd").status_code == 404
    assert c.get("/static/..%2F..%2Fstore.py").status_code == 404
    r = c.post("/recordings", params={"name": "x.csv"}, content=b"x" * 10)
    assert r.status_code == 422
    r = c.post("/recordings", params={"name": "../x.csv"}, content=b"x")
    assert r.status_code == 422
