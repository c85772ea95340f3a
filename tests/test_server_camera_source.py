"""The server's camera pose source: a lab configuration naming a video, the
calibration files and marker ids gives tracked frames mapped to robots."""
import math

import cv2
import numpy as np
import pytest

from hil.sources.factory import open_pose_source
from hil.lab_config import parse_lab_config
from hil.model import BodyPose
from hil.sources.base import BodyMap
from hil.sources.camera_model import MarkerMount
from sim_fallback.virtual_camera import BodyMarker, ImageEffects, VirtualCamera

IDS = {"r0": 10, "r1": 11, "r2": 12}
TRUTH = {"r0": BodyPose(-0.5, 0.3, 0.4), "r1": BodyPose(0.2, -0.4, -2.0), "r2": BodyPose(0.6, 0.5, 1.2),
         "object": BodyPose(-0.1, 0.0, 0.3)}


def lab(tmp_path, video):
    cam = VirtualCamera(robot_ids=IDS, object_outline=np.array([[-0.07, -0.24], [0.07, -0.24], [0.07, 0.24], [-0.07, 0.24]]),
                        object_markers=[BodyMarker(60, MarkerMount(0.0, 0.0, 0.0, 0.05), 0.05)],
                        effects=ImageEffects(blur_sigma_px=0.8, noise_sigma=2.0), seed=1)
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, cam.image_size)
    assert w.isOpened()
    for _ in range(5):
        w.write(cam.render(TRUTH, color=True))
    w.release()
    cam.intrinsics.save(tmp_path / "camera.yaml")
    cam.floor_homography().save(tmp_path / "floor.yaml")
    robots = [{"name": n, "marker_id": i, "port": f"/dev/ttyhil-null{i}"} for n, i in IDS.items()]
    return {"camera": {"intrinsics": str(tmp_path / "camera.yaml"), "floor": str(tmp_path / "floor.yaml")},
            "markers": {"robot_side_m": cam.robot_marker_side_m, "robot_height_m": 0.05},
            "objects": [{"name": "object", "marker_id": 60}], "robots": robots,
            "pose_source": {"kind": "camera", "device": str(video)}}


def test_camera_source_tracks_configured_robots(tmp_path):
    cfg = parse_lab_config(lab(tmp_path, tmp_path / "take.avi"))
    src = open_pose_source(cfg)
    body_map = BodyMap.from_dict({str(r.marker_id): r.name for r in cfg.robots} | {"60": "object"})
    frames = [body_map.apply(f) for f in src]
    src.close()
    assert len(frames) == 5
    for f in frames:
        for name, true in TRUTH.items():
            got = f.bodies[name]
            assert got.valid, name
            assert math.hypot(got.x - true.x, got.y - true.y) < 0.005, (name, got, true)


def test_camera_source_needs_its_calibration_files(tmp_path):
    d = lab(tmp_path, tmp_path / "take.avi")
    d["camera"] = {"intrinsics": None, "floor": None}
    with pytest.raises(ValueError, match="camera.intrinsics and camera.floor"):
        open_pose_source(parse_lab_config(d))
