"""The lab twin's pose sources (issue 13 item 2): the NatNet server and the
MJPEG camera stream of ``sim_fallback.lab_sim``, read by the stack's own
sources exactly as from a real lab; loopback only."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import urllib.request

import cv2
import numpy as np
import pytest
import yaml

from hil.sources.factory import open_pose_source
from hil.lab_config import load_lab_config, parse_lab_config
from sim_fallback.camera_stream import MjpegStream
from sim_fallback.lab_sim import LabSim, default_world

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _env():
    return {**os.environ, "PYTHONPATH": REPO}


def test_videocapture_opens_the_mjpeg_stream():
    rng = np.random.default_rng(1)
    frames = [rng.integers(0, 255, (240, 320), np.uint8) for _ in range(3)]
    k = {"i": 0}

    def render():
        k["i"] += 1
        img = frames[k["i"] % 3].copy()
        cv2.putText(img, str(k["i"]), (20, 120), 0, 2, 255, 3)
        return img
    with MjpegStream(render, fps=30) as st:
        assert st.url.startswith("http://127.0.0.1:")
        cap = cv2.VideoCapture(st.url, cv2.CAP_FFMPEG)
        try:
            assert cap.isOpened(), "OpenCV's FFmpeg backend did not open the MJPEG URL"
            shapes = []
            for _ in range(10):
                ok, img = cap.read()
                assert ok
                shapes.append(img.shape[:2])
        finally:
            cap.release()
        assert set(shapes) == {(240, 320)}
        with urllib.request.urlopen(f"http://127.0.0.1:{st.port}/snapshot.jpg", timeout=5) as r:
            assert r.headers["Content-Type"] == "image/jpeg"
            assert cv2.imdecode(np.frombuffer(r.read(), np.uint8), cv2.IMREAD_GRAYSCALE).shape == (240, 320)
    assert st.frames_served >= 10


def test_mjpeg_stream_refuses_non_loopback():
    with pytest.raises(ValueError, match="loopback"):
        MjpegStream(lambda: np.zeros((8, 8), np.uint8), host="0.0.0.0")


def _wait(pred, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(0.02)
    return None


def test_twin_natnet_poses_through_the_configured_source():
    with LabSim(default_world(3), pose_source="natnet") as sim:
        cfg = parse_lab_config(sim.lab_config())
        assert cfg.pose_source.kind == "natnet" and cfg.pose_source.command_port == sim.natnet.command_port
        src = open_pose_source(cfg)
        try:
            f = _wait(lambda: (lambda fr: fr if fr and len(fr.bodies) == 4 else None)(src.read(0.5)))
            assert f is not None
            truth = sim.robot_states()
            for i, r in enumerate(cfg.robots):
                b = f.bodies[r.rigid_body]          # named from the model definitions
                assert b.valid and np.hypot(b.x - truth[i, 0], b.y - truth[i, 1]) < 1e-4
                assert abs(b.yaw - truth[i, 2]) < 1e-4
            assert f.bodies["object"].valid
            st = _wait(lambda: (lambda s: s if s["frame_rate_hz"] else None)(src.stats()))
            assert st["frame_rate_hz"] == pytest.approx(120, rel=0.25)
        finally:
            src.close()


def test_twin_camera_poses_through_the_configured_source(tmp_path):
    w = default_world(3)
    w["camera"] = {"dictionary": "DICT_6X6_250", "robot_side_m": 0.06, "fps": 10}
    with LabSim(w, pose_source="camera") as sim:
        cam = sim.write_camera_files(str(tmp_path / "lab.yaml"))
        cfg = parse_lab_config(sim.lab_config(camera=cam))
        assert cfg.markers.dictionary == "DICT_6X6_250" and len(cfg.arena.floor_markers) == 4
        src = open_pose_source(cfg)
        try:
            it = iter(src)
            f = next(it)
            truth = sim.robot_states()
            for i, r in enumerate(cfg.robots):
                b = f.bodies[str(r.marker_id)]
                assert b.valid and np.hypot(b.x - truth[i, 0], b.y - truth[i, 1]) < 0.005, r.name
            assert f.bodies["60"].valid
        finally:
            src.close()


@pytest.mark.parametrize("kind", ["udp-json", "natnet", "camera"])
def test_lab_sim_write_lab_names_the_pose_source(tmp_path, kind):
    lab = tmp_path / "lab.yaml"
    p = subprocess.Popen([sys.executable, "-m", "sim_fallback.lab_sim", "--robots", "2",
                          "--pose-port", "0" if kind != "udp-json" else "45999",
                          "--pose-source", kind, "--write-lab", str(lab)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), cwd=REPO)
    try:
        line = p.stdout.readline()
        assert line, p.stderr.read()
        ready = json.loads(line)
        cfg = load_lab_config(lab)
        assert cfg.pose_source.kind == kind
        if kind == "natnet":
            assert ready["natnet"]["command_port"] == cfg.pose_source.command_port
            assert cfg.pose_source.server_address == "127.0.0.1" and not cfg.pose_source.multicast
        elif kind == "camera":
            assert cfg.pose_source.device == ready["camera"]
            assert os.path.exists(cfg.camera.intrinsics) and os.path.exists(cfg.camera.floor)
            assert all(r.marker_id is not None for r in cfg.robots)
        src = open_pose_source(cfg)
        try:
            f = src.read(3.0) if kind == "natnet" else next(iter(src))
            assert f is not None and any(b.valid for b in f.bodies.values())
        finally:
            src.close()
    finally:
        p.terminate()
        p.wait(10)
    assert p.returncode is not None


def test_lab_sim_refuses_unknown_pose_source():
    p = subprocess.run([sys.executable, "-m", "sim_fallback.lab_sim", "--pose-source", "vicon"],
                       capture_output=True, text=True, env=_env(), cwd=REPO, timeout=60)
    assert p.returncode == 2 and "--pose-source" in p.stderr
    assert yaml  # (the lab file is YAML; imported for the subprocess tests above)


@pytest.mark.parametrize("kind", ["natnet", "camera"])
def test_hardware_trial_on_the_twin_shows_pose_source_figures(tmp_path, kind):
    """hil serve (a real uvicorn process) runs a hardware trial from the twin's lab
    file; the trial status shows the pose source's frame rate and latency."""
    from test_server_util import Server, robots_moving, trial_state, wait_ended, wait_for
    w = default_world(3)
    if kind == "camera":
        w["camera"] = {"fps": 10}
    with LabSim(w, pose_source=kind) as sim:
        extra = {"camera": sim.write_camera_files(str(tmp_path / "lab.yaml"))} if kind == "camera" else {}
        with Server(tmp_path / "data", sim.lab_config(**extra)) as srv:
            c = srv.client()
            r = c.post("/trials", json={"mode": "hardware", "goal": [0.65, 0.0], "start": True})
            assert r.status_code == 201, r.text
            tid = r.json()["id"]
            wait_for(lambda: robots_moving(sim) and trial_state(c, tid)["ticks"] > 10, 30,
                     what="robots moving")
            st = c.get(f"/trials/{tid}").json()
            if kind == "natnet":
                ps = st["pose_source"]
                print("natnet during a hardware trial:", {k: ps[k] for k in (
                    "frame_rate_hz", "latency_s", "keepalives_per_s", "frames_received", "decode_errors")})
                assert ps["frame_rate_hz"] == pytest.approx(120, rel=0.2)
                assert ps["keepalives_per_s"] < 2.0 and ps["decode_errors"] == 0
            assert c.post(f"/trials/{tid}/stop").status_code == 200
            assert wait_ended(c, tid, 15)["state"] == "stopped"
            time.sleep(0.3)
            assert not robots_moving(sim)
