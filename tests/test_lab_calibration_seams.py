"""Seams between calibration, the pose sources and the lab file found by the
end-to-end runs on the lab twin (issue 13):

* ``hil calibrate arena --config lab.yaml --live``: the floor from the
  configured camera (the twin's MJPEG stream), no image files;
* an arena without a goal (the trial request names it; ``hil serve`` takes
  such a file) is not "inconsistent" for the floor calibration;
* the camera rig of ``hil calibrate robots`` watches the newest camera frame,
  not a queue of old buffered ones."""
from __future__ import annotations

import copy
import os
import subprocess
import sys
import threading
import time
import urllib.request

import numpy as np
import yaml

from calibration.lab_config import check_arena, example_config
from hil.lab_config import load_lab_config
from hil.sources.base import BodyPose, Frame
from sim_fallback.lab_sim import LabSim, default_world

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _hil(*args):
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True, cwd=REPO,
                          env={**os.environ, "PYTHONPATH": REPO}, timeout=120)


def test_arena_without_goal_is_consistent():
    cfg = copy.deepcopy(example_config())
    cfg["arena"].pop("goal", None)
    cfg["arena"].pop("waypoints", None)
    assert check_arena(cfg) == []


def test_calibrate_arena_live_from_the_configured_camera(tmp_path):
    w = default_world(2)
    w["camera"] = {"fps": 10}
    with LabSim(w, pose_source="camera") as sim:
        lab = tmp_path / "lab.yaml"
        cam = sim.write_camera_files(str(lab))
        lab.write_text(yaml.safe_dump(sim.lab_config(camera=cam), sort_keys=False))
        before = load_lab_config(lab)
        assert before.arena.goal is None          # the twin's file names no goal
        r = _hil("calibrate", "arena", "--config", str(lab), "--live", "--out", str(tmp_path / "floor.yaml"),
                 "--no-plot")
        assert r.returncode == 0, r.stderr
        assert "4 markers" in r.stdout
        after = load_lab_config(lab)
        assert after.camera.floor == str((tmp_path / "floor.yaml").resolve())
        assert after.robots == before.robots and after.pose_source == before.pose_source
    # the floor it wrote tracks the robots where the twin's own floor does
    from hil.sources.camera_model import FloorHomography
    h_new = FloorHomography.load(str(tmp_path / "floor.yaml"))
    h_ref = FloorHomography.load(cam["floor"])
    px = h_ref.floor_to_image(np.array([[-0.8, -0.8], [0.8, 0.8], [0.0, 0.3]]))
    assert np.abs(h_new.image_to_floor(px) - h_ref.image_to_floor(px)).max() < 0.005


def test_calibrate_arena_live_without_a_camera_is_one_line(tmp_path):
    w = default_world(2)
    w["camera"] = {"fps": 5}
    with LabSim(w, pose_source="camera") as sim:
        lab = tmp_path / "lab.yaml"
        cfg = sim.lab_config(camera=sim.write_camera_files(str(lab)))
    cfg["pose_source"] = {"kind": "udp-json", "host": "127.0.0.1", "port": 5005}   # no device
    lab.write_text(yaml.safe_dump(cfg, sort_keys=False))
    text = lab.read_text()
    r = _hil("calibrate", "arena", "--config", str(lab), "--live", "--out", str(tmp_path / "f.yaml"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "pose_source.device" in r.stderr and "Traceback" not in r.stderr
    assert lab.read_text() == text and not (tmp_path / "f.yaml").exists()


class _FastCamera:
    """A live camera producing frames faster than the routine's ticks; each
    image is its own index (a stand-in for what the frame shows)."""
    is_file = False

    def __init__(self, period_s=0.005):
        self.period_s, self.index, self.closed = period_s, 0, False
        self.tracker = self

    def read(self):
        if self.closed:
            return None
        time.sleep(self.period_s)
        self.index += 1
        return time.monotonic(), self.index, self.index

    def process(self, image, t, idx):
        return Frame(t, {"m10": BodyPose(float(image), 0.0, 0.0, True)}, idx)

    def close(self):
        self.closed = True


class _Group:
    def send_all(self, *a, **k):
        pass

    def stop_all(self, *a, **k):
        pass

    def close(self):
        pass


def test_camera_rig_observes_the_newest_frame_not_a_buffered_one():
    from calibration.rig import LiveRig
    from hil.model import Arena
    from hil.scenarios import ROBOT_SPECS
    cam = _FastCamera()
    rig = LiveRig(_Group(), cam, [10], Arena(2.0, 2.0), ROBOT_SPECS["epuck1"], ["e1"])
    try:
        rig.observe()
        time.sleep(0.3)                       # ~60 frames arrive meanwhile
        newest_before = cam.index
        _, poses = rig.observe()
        # the old code read the next queued frame (index 2); the newest is >= 50
        assert poses[10][0] >= newest_before - 1 >= 40
        seen = [rig.observe()[1][10][0] for _ in range(3)]
        assert seen == sorted(set(seen))      # never the same frame twice
    finally:
        rig.close()
    assert cam.closed and not threading.active_count() > 50


def test_mjpeg_stream_never_serves_a_frame_older_than_the_client():
    """While nobody watches, the twin's stream renders nothing and keeps its
    last frame; a new client (a trial opening the camera after a reset) must
    get a frame rendered after it connected, not that stale one (a stale frame
    showed the delivered object: the next trial "delivered" in 0.0 s)."""
    import cv2
    from sim_fallback.camera_stream import MjpegStream
    level = {"v": 40}
    with MjpegStream(lambda: np.full((120, 160), level["v"], np.uint8), fps=20) as st:
        cap = cv2.VideoCapture(st.url, cv2.CAP_FFMPEG)
        assert cap.isOpened()
        ok, img = cap.read()
        assert ok and abs(float(img.mean()) - 40) < 3
        cap.release()
        deadline = time.monotonic() + 5
        while st.clients and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(0.2)
        level["v"] = 200                      # the world changed while nobody watched
        cap = cv2.VideoCapture(st.url, cv2.CAP_FFMPEG)
        try:
            ok, img = cap.read()
            assert ok and abs(float(img.mean()) - 200) < 3, img.mean()
        finally:
            cap.release()
        with urllib.request.urlopen(f"http://127.0.0.1:{st.port}/snapshot.jpg", timeout=5) as r:
            pass
    assert r.status == 200
