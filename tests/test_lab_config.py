"""One lab configuration: one model read and written by every command,
bounds on every field, the old calibration layout, atomic in-place updates,
the layout of the hardware plumbing, and REST calibrations that never read
an arbitrary path."""
from __future__ import annotations

import math
import os
import time

import pytest
import yaml
from fastapi.testclient import TestClient

from hil.lab_config import (LabConfig, LabConfigError, lab_config_dict, load_lab_config,
                            parse_lab_config, save_lab_config, with_robot_results, without_calibration)

LAB = {"arena": {"width_m": 2.0, "height_m": 2.0},
       "objects": [{"name": "object", "rigid_body": "object", "pose": [-0.45, 0.0, 0.0]}],
       "robots": [{"name": f"e{i}", "rigid_body": f"epuck{i}", "port": f"/dev/pts/{90 + i}"} for i in (1, 2, 3)],
       "pose_source": {"kind": "udp-json", "port": 5007},
       "twin": {"reset_url": "http://127.0.0.1:8765/reset"}}


def test_calibrate_arena_init_writes_a_file_serve_accepts(tmp_path):
    from hil.cli import main
    lab = tmp_path / "lab.yaml"
    assert main(["calibrate", "arena", "--config", str(lab), "--init"]) == 0
    cfg = load_lab_config(lab)              # before: "robots: Input should be a valid list"
    assert cfg.robots == [] and len(cfg.arena.floor_markers) == 4 and cfg.arena.goal == (0.65, 0.0)


def test_calibrate_robots_results_update_the_configured_robots_never_add(tmp_path):
    """Before: `hil calibrate robots --config <lab_sim's lab.yaml>` added r0-r4 beside e1-e5."""
    from calibration.lab_config import store_robot_results
    lab = tmp_path / "lab.yaml"
    save_lab_config(parse_lab_config(LAB), lab)
    res = {"e2": {"marker_mount": {"offset_x_m": 0.003, "offset_y_m": -0.004, "heading_offset_rad": 0.2},
                  "calibration": {"left_factor": 0.93, "right_factor": 1.06, "axle_m": 0.0532}}}
    store_robot_results(lab, res)
    cfg = load_lab_config(lab)
    assert [r.name for r in cfg.robots] == ["e1", "e2", "e3"]
    assert cfg.robot("e2").rigid_body == "epuck2" and cfg.robot("e2").port == "/dev/pts/92"
    assert cfg.robot("e2").calibration.left_factor == 0.93 and cfg.robot("e2").marker_mount.offset_y_m == -0.004
    assert cfg.twin.reset_url == LAB["twin"]["reset_url"] and cfg.pose_source.port == 5007
    with pytest.raises(LabConfigError, match="no robot 'r0'"):
        with_robot_results(cfg, {"r0": res["e2"]})
    bare = without_calibration(cfg)
    assert all(r.calibration is None and r.marker_mount is None for r in bare.robots)


def test_old_calibration_layout_gets_one_line_with_the_conversion(tmp_path):
    old = {"camera": {"intrinsics": "cam.yaml", "floor": None},
           "arena": {"width_m": 2.0, "height_m": 2.0, "goal": [0.65, 0.0],
                     "object": {"shape": "rectangle", "size": [0.14, 0.48], "pose": [-0.45, 0.0, 0.0]}},
           "robots": {"r0": {"marker_id": 12, "link": "/dev/rfcomm0",
                             "mount": {"offset_x_m": 0.004, "offset_y_m": -0.002, "heading_offset_rad": 0.05,
                                       "height_m": 0.05},
                             "wheels": {"left_factor": 0.97, "right_factor": 1.02, "axle_m": 0.053},
                             "fit_rms_position_mm": 0.5}}}
    p = tmp_path / "old.yaml"
    p.write_text(yaml.safe_dump(old))
    with pytest.raises(LabConfigError) as e:
        load_lab_config(p)
    msg = str(e.value)
    assert "\n" not in msg and "old calibration layout" in msg and f"convert {p}" in msg
    from hil.lab_convert import main
    assert main(["convert", str(p)]) == 0
    assert yaml.safe_load((tmp_path / "old.yaml.bak").read_text()) == old
    cfg = load_lab_config(p)
    r = cfg.robot("r0")
    assert r.port == "/dev/rfcomm0" and r.marker_id == 12 and r.calibration.right_factor == 1.02
    assert r.marker_mount.offset_x_m == 0.004 and r.calibration.fit_rms_position_mm == 0.5
    assert cfg.objects[0].size == [0.14, 0.48] and cfg.camera.intrinsics == "cam.yaml"
    # the server refuses it with the same line
    from hil.cli import main as hil_main
    p.write_text(yaml.safe_dump(old))
    assert hil_main(["serve", "--config", str(p), "--data", str(tmp_path / "d"), "--port", "1"]) == 2


def test_save_is_atomic_and_never_writes_what_would_not_load(tmp_path, monkeypatch):
    lab = tmp_path / "lab.yaml"
    save_lab_config(parse_lab_config(LAB), lab)
    before = lab.read_bytes()
    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(fd), real_fsync(fd)))
    save_lab_config(parse_lab_config({**LAB, "name": "lab2"}), lab)
    assert synced and load_lab_config(lab).name == "lab2"

    def boom(*a):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        save_lab_config(parse_lab_config(LAB), lab)
    assert load_lab_config(lab).name == "lab2"
    # no temp file left; lab.yaml.bak is the file before the last write that succeeded
    assert sorted(x.name for x in tmp_path.iterdir()) == ["lab.yaml", "lab.yaml.bak"]
    assert (tmp_path / "lab.yaml.bak").read_bytes() == before
    monkeypatch.undo()
    bad = parse_lab_config(LAB)
    object.__setattr__(bad.arena, "width_m", float("nan"))
    with pytest.raises(Exception):
        save_lab_config(bad, lab)
    assert load_lab_config(lab).name == "lab2"
    del before


@pytest.mark.parametrize("path, value", [
    (("arena", "width_m"), float("nan")), (("arena", "width_m"), float("inf")), (("arena", "goal"), [1e308, 0]),
    (("arena", "obstacles"), [[[0, 0], [1, 0]]]), (("arena", "obstacles"), [[[0, 0], [1, 0], [1, 1]]] * 65),
    (("arena", "floor_markers"), [{"id": 0, "x": float("nan"), "y": 0}]),
    (("objects", 0, "pose"), [0, 0, float("inf")]), (("objects", 0, "mass_kg"), 1e9),
    (("objects", 0, "vertices"), [[0, 0]] * 300), (("robots", 0, "calibration"), {"left_factor": 1e6}),
    (("robots", 0, "marker_mount"), {"offset_x_m": float("nan")}), (("pose_source", "port"), 70000),
    (("pose_source", "stale_after_s"), 1e9), (("tick_rate_hz",), 1e6), (("markers",), {"dictionary": "x" * 40}),
    (("twin", "reset_timeout_s"), 1e9), (("camera",), {"intrinsics": "x" * 600}), (("robots",), [{}] * 65),
])
def test_every_field_is_bounded(path, value):
    import copy
    d = copy.deepcopy(LAB)
    d["robots"][0]["calibration"] = {"left_factor": 1.0}
    d["robots"][0]["marker_mount"] = {}
    d.setdefault("markers", {})
    d.setdefault("camera", {})
    tgt = d
    for k in path[:-1]:
        tgt = tgt[k]
    tgt[path[-1]] = value
    with pytest.raises(LabConfigError) as e:
        parse_lab_config(d)
    assert str(path[0]) in str(e.value)


def test_hardware_plumbing_lives_with_sources_and_links():
    from hil import links
    from hil.sources import factory, latest, udp_json
    assert factory.open_pose_source.__module__ == "hil.sources.factory"
    assert udp_json.UdpJsonSource.__module__ == "hil.sources.udp_json"
    assert latest.LatestFrame.__module__ == "hil.sources.latest"
    assert links.open_robot_links.__module__ == "hil.links"


def test_natnet_source_is_built_with_its_real_parameters(monkeypatch):
    import hil.sources.natnet_live as nl
    got = {}

    class Fake(nl.NatNetSource):
        def __init__(self, **kw):
            got.update(kw)
    monkeypatch.setattr(nl, "NatNetSource", Fake)
    from hil.sources.factory import open_pose_source
    open_pose_source(parse_lab_config({"pose_source": {"kind": "natnet", "server_address": "127.0.0.5",
                                                       "command_port": 1600, "multicast": True}}))
    # the configuration's names (before: server_address=... gave a TypeError)
    assert got["server_address"] == "127.0.0.5" and got["local_interface"] == "127.0.0.1"
    assert got["command_port"] == 1600 and got["multicast"] is True and got["keepalive_s"] == 1.0


def test_hardware_trial_reads_mounts_and_wheels_from_the_config():
    from hil.model import BodyPose, Frame
    from hil.sources.factory import lab_mounts
    cal = with_robot_results(parse_lab_config(LAB), {"e1": {
        "marker_mount": {"offset_x_m": 0.01, "offset_y_m": 0.0, "heading_offset_rad": 0.1},
        "calibration": {"left_factor": 0.9, "right_factor": 1.1, "axle_m": 0.05}}})
    w = cal.wheel_calibrations(["e2", "e1"])
    assert (w[1].left_factor, w[1].axle_m, w[0].left_factor) == (0.9, 0.05, 1.0)
    from hil.sources.latest import MountCorrection
    c = MountCorrection(lab_mounts(cal))
    f = c.apply(Frame(0.0, {"e1": BodyPose(0.01 * math.cos(0.0), 0.0, 0.1)}))
    assert f.bodies["e1"].x == pytest.approx(0.0, abs=1e-12) and f.bodies["e1"].yaw == pytest.approx(0.0)
    assert lab_mounts(updated_kind(cal, "camera")) == {}          # the camera tracker applies them itself


def updated_kind(cfg, kind):
    from hil.lab_config import updated
    return updated(cfg, pose_source={**cfg.pose_source.model_dump(), "kind": kind, "device": "0"})


# --------------------------------------------------------------- REST
@pytest.fixture
def client(tmp_path):
    from hil.grf_server import ServerSettings, create_app
    lab = tmp_path / "lab.yaml"
    save_lab_config(parse_lab_config(LAB), lab)
    s = ServerSettings(load_lab_config(lab), data_dir=tmp_path / "data", config_path=lab)
    with TestClient(create_app(s)) as c:
        c.lab_path = lab
        yield c


def _wait_job(c, jid, timeout_s=20):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        j = c.get(f"/calibrations/{jid}").json()
        if j["state"] not in ("running", "created", "queued"):
            return j
        time.sleep(0.05)
    raise AssertionError("job did not end")


def test_calibration_params_never_take_a_path_and_errors_never_echo_files(client, tmp_path):
    secret = tmp_path / "secret.yaml"
    secret.write_text("password: hunter2-very-secret\n")
    for params in ({"config": str(secret), "images": ["a.png"]}, {"images": [str(secret)]},
                   {"images": ["../../secret.png"]}, {"images": ["a.png\n"]}):
        r = client.post("/calibrations", json={"kind": "arena", "params": params})
        assert r.status_code == 422, (params, r.text)
        assert "hunter2" not in r.text
    assert client.post("/calibrations/camera", json={"images": ["/etc/passwd"]}).status_code == 422
    # an uploaded "image" that is a text file: the job fails naming it, not showing it
    assert client.post("/calibrations/images", params={"name": "board1.png"},
                       content=secret.read_bytes()).status_code == 201
    assert client.post("/calibrations/images", params={"name": "../x.png"}, content=b"x").status_code == 422
    jid = client.post("/calibrations/camera", json={"images": ["board1.png"]}).json()["id"]
    j = _wait_job(client, jid)
    assert j["state"] == "failed" and "board1.png" in j["message"] and "hunter2" not in str(j)
    jid = client.post("/calibrations/camera", json={"images": ["missing.png"]}).json()["id"]
    assert "no uploaded image 'missing.png'" in _wait_job(client, jid)["message"]


def test_calibration_kinds_and_parameters_are_documented(client):
    assert {"camera", "arena", "robots"} <= set(client.get("/calibrations/kinds").json())
    doc = client.get("/openapi.json").json()
    schemas = doc["components"]["schemas"]
    for name in ("CameraParams", "ArenaParams", "RobotsParams"):
        assert name in schemas and schemas[name].get("additionalProperties") is False
    assert "/calibrations/robots" in doc["paths"] and "/calibrations/images" in doc["paths"]
    r = client.post("/calibrations", json={"kind": "robots", "params": {"robots": ["nope"]}})
    jid = r.json()["id"]
    assert "not configured" in _wait_job(client, jid)["message"]
    assert client.post("/calibrations", json={"kind": "selftest", "params": {"steps": 10 ** 9}}).status_code == 422


def test_put_config_writes_the_lab_file_in_place(client):
    new = {**LAB, "name": "renamed"}
    assert client.put("/config", json=new).status_code == 200
    assert load_lab_config(client.lab_path).name == "renamed"
    assert client.put("/config", json={**LAB, "robots": {"r0": {}}}).status_code == 422
    assert load_lab_config(client.lab_path).name == "renamed"
    assert lab_config_dict(LabConfig()) == lab_config_dict(parse_lab_config({}))


def test_rest_arena_calibration_from_the_configured_camera_updates_the_lab_file(tmp_path):
    import cv2
    from hil.grf_server import ServerSettings, create_app
    from hil.sources.camera_model import FloorHomography
    from sim_fallback.virtual_camera import ImageEffects, VirtualCamera, default_corner_markers
    import numpy as np
    fms = default_corner_markers((2.0, 2.0))
    cam = VirtualCamera(corner_markers=fms, effects=ImageEffects(blur_sigma_px=0.8, noise_sigma=2.0), seed=1)
    video = tmp_path / "floor.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, cam.image_size)
    for _ in range(4):
        w.write(cam.render({}, color=True))
    w.release()
    cam.intrinsics.save(tmp_path / "camera.yaml")
    d = {"arena": {"width_m": 2.0, "height_m": 2.0, "goal": [0.65, 0.0],
                   "floor_markers": [{"id": f.marker_id, "x": f.x, "y": f.y, "yaw": f.yaw, "side_m": f.side_m}
                                     for f in fms]},
         "objects": [{"name": "object", "marker_id": 60, "pose": [-0.45, 0.0, 0.0]}],
         "camera": {"intrinsics": str(tmp_path / "camera.yaml")},
         "pose_source": {"kind": "camera", "device": str(video)}}
    lab = tmp_path / "lab.yaml"
    save_lab_config(parse_lab_config(d), lab)
    s = ServerSettings(load_lab_config(lab), data_dir=tmp_path / "data", config_path=lab)
    with TestClient(create_app(s)) as c:
        r = c.post("/calibrations/arena", json={"frames": 2})
        assert r.status_code == 201, r.text
        j = _wait_job(c, r.json()["id"], 60)
        assert j["state"] == "finished", j
        floor = load_lab_config(lab).camera.floor
        assert floor == j["result"]["camera.floor"] and floor.startswith(str((tmp_path / "data").resolve()))
        assert c.get("/config").json()["camera"]["floor"] == floor
    g = np.array([[0.0, 0.0], [0.8, -0.6], [-0.7, 0.9]])
    est = FloorHomography.load(floor).image_to_floor(cam.floor_homography().floor_to_image(g))
    assert np.abs(est - g).max() < 0.003
    assert load_lab_config(lab).camera.intrinsics == str(tmp_path / "camera.yaml")     # kept
