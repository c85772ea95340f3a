"""In-process API tests: lab configuration validation, token, calibration jobs, limits."""
from __future__ import annotations

import time

import pytest
from fastapi.testclient import TestClient

from hil import calibration_jobs
from hil.grf_server import MAX_UPLOAD_BYTES, ServerSettings, create_app
from hil.lab_config import LabConfigError, parse_lab_config

GOOD = {"arena": {"width_m": 2, "height_m": 2},
        "robots": [{"name": "e1", "rigid_body": "epuck1", "port": "/dev/rfcomm0"},
                   {"name": "e2", "marker_id": 7, "protocol": "epuck2", "port": "socket://127.0.0.1:1000",
                    "calibration": {"left_factor": 0.98}}],
        "pose_source": {"kind": "udp-json", "port": 5005}}


@pytest.fixture
def client(tmp_path):
    with TestClient(create_app(ServerSettings(data_dir=tmp_path))) as c:
        yield c


def test_lab_config_errors_name_the_field():
    assert parse_lab_config(GOOD).robot("e2").tracking_name() == "7"
    bad = {"robots": [{"name": "e1", "rigid_body": "a", "port": "/dev/x", "protocol": "epuck9"}]}
    with pytest.raises(LabConfigError, match=r"robots\.0\.protocol"):
        parse_lab_config(bad)
    with pytest.raises(LabConfigError, match=r"robots\.0.*exactly one of rigid_body or marker_id"):
        parse_lab_config({"robots": [{"name": "e1", "port": "/dev/x"}]})
    with pytest.raises(LabConfigError, match=r"arena\.width_m"):
        parse_lab_config({"arena": {"width_m": -1}})
    two = dict(GOOD, robots=[GOOD["robots"][0], dict(GOOD["robots"][0], name="e3")])
    with pytest.raises(LabConfigError, match="tracking name 'epuck1'"):
        parse_lab_config(two)


def test_config_endpoints(client):
    r = client.put("/config", json=GOOD)
    assert r.status_code == 200 and r.json()["robots"][1]["marker_id"] == 7
    assert client.get("/config").json()["pose_source"]["kind"] == "udp-json"
    r = client.put("/config", json={"robots": [{"name": "e1", "rigid_body": "a", "port": ""}]})
    assert r.status_code == 422 and "robots.0.port" in r.json()["detail"]
    r = client.post("/config/validate", json={"tick_rate_hz": 1000})
    assert r.json() == {"valid": False, "errors": r.json()["errors"]} and "tick_rate_hz" in r.json()["errors"]
    assert [x["name"] for x in client.get("/robots").json()] == ["e1", "e2"]
    assert client.get("/robots/nope").status_code == 404


def test_token_required_beyond_loopback_and_never_for_stop(tmp_path):
    with pytest.raises(ValueError, match="token is required"):
        ServerSettings(data_dir=tmp_path, host="0.0.0.0")
    app = create_app(ServerSettings(data_dir=tmp_path, host="0.0.0.0", token="s3cret"))
    with TestClient(app) as c:
        assert c.put("/config", json=GOOD).status_code == 401
        assert c.post("/trials", json={"mode": "fallback"}).status_code == 401
        assert c.put("/config", json=GOOD, headers={"X-HIL-Token": "wrong"}).status_code == 401
        assert c.put("/config", json=GOOD, headers={"Authorization": "Bearer s3cret"}).status_code == 200
        assert c.post("/estop").status_code == 200              # e-stop never needs a token
        assert c.get("/api").json()["token_required"] is True


def test_calibration_job_registered_and_watched(client):
    seen = []

    def fake(params, ctx):
        for k in range(4):
            time.sleep(0.02)
            ctx.progress((k + 1) / 4, f"view {k + 1}")
            seen.append(k)
        return {"rms_px": 0.3, "robot": params.get("robot")}
    calibration_jobs.register("fake-robots", fake)
    try:
        assert "fake-robots" in client.get("/calibrations/kinds").json()
        r = client.post("/calibrations", json={"kind": "fake-robots", "params": {"robot": "e1"}})
        assert r.status_code == 201
        jid = r.json()["id"]
        deadline = time.monotonic() + 5
        while client.get(f"/calibrations/{jid}").json()["state"] == "running" and time.monotonic() < deadline:
            time.sleep(0.02)
        j = client.get(f"/calibrations/{jid}").json()
        assert j["state"] == "finished" and j["progress"] == 1.0 and j["result"]["robot"] == "e1"
        assert client.post("/calibrations", json={"kind": "nope"}).status_code == 422
        # a real kind with bad parameters fails as a job, with a message
        jid = client.post("/calibrations", json={"kind": "camera", "params": {}}).json()["id"]
        deadline = time.monotonic() + 10
        while client.get(f"/calibrations/{jid}").json()["state"] == "running" and time.monotonic() < deadline:
            time.sleep(0.05)
        j = client.get(f"/calibrations/{jid}").json()
        assert j["state"] == "failed" and "images" in j["message"]
    finally:
        calibration_jobs.KINDS.pop("fake-robots", None)


def test_upload_limits_and_replay_of_an_upload(client, tmp_path):
    r = client.post("/recordings", params={"name": "big.csv"},
                    headers={"content-length": str(MAX_UPLOAD_BYTES + 1)}, content=b"")
    assert r.status_code in (400, 413)
    r = client.put("/config", content=b"{" + b" " * (2 << 20) + b"}", headers={"content-type": "application/json"})
    assert r.status_code == 413
    from hil.model import BodyPose, Frame
    from hil.sources.motive_csv import MotiveCsvWriter
    p = tmp_path / "take.csv"
    w = MotiveCsvWriter(p, ["a", "b", "object"], frame_rate_hz=10)
    for k in range(20):
        w.write_frame(Frame(k * 0.1, {"a": BodyPose(-0.8, 0.2, 0), "b": BodyPose(-0.8, -0.2, 0),
                                      "object": BodyPose(-0.45, 0, 0)}, k))
    w.close()
    r = client.post("/recordings", params={"name": "take.csv"}, content=p.read_bytes())
    assert r.status_code == 201 and r.json()["rigid_bodies"] == ["a", "b", "object"]
    assert client.get("/recordings").json() == ["take.csv"]
    r = client.post("/trials", json={"mode": "replay", "recording": "take.csv", "start": True})
    assert r.status_code == 201, r.text
    tid = r.json()["id"]
    deadline = time.monotonic() + 60
    while client.get(f"/trials/{tid}").json()["state"] in ("starting", "running") and time.monotonic() < deadline:
        time.sleep(0.1)
    st = client.get(f"/trials/{tid}").json()
    assert st["state"] == "finished" and st["summary"]["ended_by"] == "source_ended", st
    assert st["ticks"] >= 19


def test_lab_config_accepts_what_calibration_writes():
    """One lab configuration file: the server's schema takes the sections and
    per-robot results that ``hil calibrate`` writes."""
    from hil.lab_config import parse_lab_config
    text = """
name: lab
camera: {intrinsics: camera.yaml, floor: floor.yaml}
markers: {dictionary: DICT_4X4_100, robot_side_m: 0.045, robot_height_m: 0.05}
arena:
  width_m: 2.0
  height_m: 2.0
  goal: [0.65, 0.0]
  floor_markers: [{id: 0, x: -1.06, y: -1.06, yaw: 1.5708, side_m: 0.08}]
robots:
  - name: r0
    marker_id: 12
    port: /dev/rfcomm0
    calibration: {left_factor: 0.97, right_factor: 1.02, axle_m: 0.053}
    marker_mount: {offset_x_m: 0.004, offset_y_m: -0.002, heading_offset_rad: 0.05, height_m: 0.05}
"""
    import yaml
    cfg = parse_lab_config(yaml.safe_load(text))
    assert cfg.robots[0].marker_mount.offset_x_m == 0.004
    assert cfg.arena.floor_markers[0].id == 0 and cfg.camera.floor == "floor.yaml"


def test_chunked_body_is_refused_not_read(client):
    def gen():
        for _ in range(4):
            yield b"x" * 1024
    r = client.post("/config/validate", content=gen(), headers={"content-type": "application/json"})
    assert r.status_code == 411 and "Content-Length" in r.json()["detail"]


def test_cross_origin_requests_cannot_drive_robots(client):
    """A page of another site in the lab PC's browser: its POSTs are refused
    (403), the status page's own (same Origin) and scripts (no Origin) pass,
    and stopping stays open to anyone."""
    body = {"arena": {"width_m": 2, "height_m": 2}}
    evil = {"origin": "http://evil.example"}
    assert client.post("/config/validate", json=body, headers=evil).status_code == 403
    assert client.post("/config/validate", json=body, headers={"origin": "null"}).status_code == 403
    assert client.post("/trials", json={"mode": "fallback", "scenario": "real-robot"},
                       headers=evil).status_code == 403
    assert client.get("/trials").json() == []               # nothing was created
    own = {"origin": "http://testserver"}                   # TestClient's Host
    assert client.post("/config/validate", json=body, headers=own).status_code == 200
    assert client.post("/config/validate", json=body).status_code == 200
    assert client.post("/estop", headers=evil).status_code == 200
    assert client.get("/trials", headers=evil).status_code == 200   # reading is not refused
    from starlette.websockets import WebSocketDisconnect
    with pytest.raises(WebSocketDisconnect):
        with client.websocket_connect("/ws", headers=evil) as ws:
            ws.receive_json()
    with client.websocket_connect("/ws", headers=own) as ws:
        assert ws.receive_json()["type"] == "hello"


def test_status_never_shows_a_final_state_without_its_summary(tmp_path, monkeypatch):
    """The trial's end (state + summary) lands between the status call's read
    of the row and its read of the live handle: the answer must be the old
    state or the new state with its summary, never the new state alone."""
    from hil.store import Store
    app = create_app(ServerSettings(data_dir=tmp_path))
    with TestClient(app) as c:
        tid = c.post("/trials", json={"mode": "fallback", "robots": 2, "max_time_s": 5}).json()["id"]
        manager = app.state.manager
        h = manager.handles[tid]
        real_trial = Store.trial
        fired = []

        def trial_then_end(self, trial_id):
            row = real_trial(self, trial_id)
            if trial_id == tid and not fired:
                fired.append(True)
                h.set_state("estopped", ended_at=time.time(), ended_by="estop", summary={"ended_by": "estop"})
            return row
        monkeypatch.setattr(Store, "trial", trial_then_end)
        st = c.get(f"/trials/{tid}").json()
        assert fired
        assert (st["state"], st["summary"]) in (("created", None), ("estopped", {"ended_by": "estop"})), st
        st = c.get(f"/trials/{tid}").json()
        assert st["state"] == "estopped" and st["summary"] == {"ended_by": "estop"}
