"""Camera tracking from the lab configuration (issue 13 item 4) and the lab
twin's camera stream: dictionary by name, marker sizes, the rescue pass's
limits, OpenCV calibration files, MJPEG over HTTP on 127.0.0.1 (seeded)."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from hil.lab_config import LabConfigError, parse_lab_config
from hil.model import BodyPose
from hil.sources.aruco_tracker import (ArucoTracker, MarkerRegistry, aruco_dictionary,
                                       tracker_from_lab_config)
from hil.sources.camera_model import CameraIntrinsics, MarkerMount
from sim_fallback.clutter import clutter_image, foreign_dictionaries
from sim_fallback.virtual_camera import ImageEffects, VirtualCamera

CONFIGURED = {10, 11, 12, 13, 14, 60}


def _registry():
    reg = MarkerRegistry()
    for i in range(5):
        reg.add_robot(f"r{i}", 10 + i)
    reg.add_object("object", [(60, MarkerMount(height_m=0.05))])
    return reg


# --------------------------------------------------------------- dictionary
def test_dictionary_by_name():
    assert aruco_dictionary("DICT_6X6_250").markerSize == 6
    assert aruco_dictionary("apriltag_36h11").markerSize == 6
    assert aruco_dictionary(cv2.aruco.DICT_5X5_100).markerSize == 5
    with pytest.raises(ValueError, match="unknown ArUco dictionary 'DICT_9X9_1'"):
        aruco_dictionary("DICT_9X9_1")
    with pytest.raises(LabConfigError, match="markers.dictionary"):
        parse_lab_config({"markers": {"dictionary": "DICT_9X9_1"}})
    assert parse_lab_config({"markers": {"dictionary": "dict_6x6_250"}}).markers.dictionary == "DICT_6X6_250"


def _lab_dict(dictionary, side=0.06, n=3):
    return {
        "robots": [{"name": f"e{i + 1}", "marker_id": 10 + i, "port": f"/dev/ttyhil-null{i}"} for i in range(n)],
        "objects": [{"name": "object", "marker_id": 60}],
        "markers": {"dictionary": dictionary, "robot_side_m": side, "robot_height_m": 0.05,
                    "object_side_m": 0.07},
    }


def _lab(dictionary, side=0.06, n=3):
    return parse_lab_config(_lab_dict(dictionary, side, n))


def _scene(dictionary, side=0.06):
    cam = VirtualCamera(robot_ids={"e1": 10, "e2": 11, "e3": 12}, robot_marker_side_m=side,
                        dictionary=getattr(cv2.aruco, dictionary),
                        effects=ImageEffects(blur_sigma_px=0.8, noise_sigma=2.0), supersample=2, seed=3)
    truth = {"e1": BodyPose(-0.5, 0.3, 0.4), "e2": BodyPose(0.2, -0.4, -2.0), "e3": BodyPose(0.6, 0.5, 1.2)}
    return cam, truth


def test_6x6_lab_tracks_and_the_4x4_default_is_not_used():
    cfg = _lab("DICT_6X6_250")
    cam6, truth = _scene("DICT_6X6_250")
    tr = tracker_from_lab_config(cfg, cam6.intrinsics, cam6.floor_homography())
    assert tr.dictionary.markerSize == 6
    assert tr.registry.markers[60].side_m == 0.07 and tr.registry.markers[10].side_m == 0.06
    f = tr.process(cam6.render(truth), 0.0)
    for name, mid in (("e1", 10), ("e2", 11), ("e3", 12)):
        got, want = f.bodies[str(mid)], truth[name]
        assert got.valid, name
        assert math.hypot(got.x - want.x, got.y - want.y) < 0.005
    # the same ids printed from the 4X4 default are not this lab's markers
    cam4, _ = _scene("DICT_4X4_100")
    tr4 = tracker_from_lab_config(cfg, cam4.intrinsics, cam4.floor_homography())
    f4 = tr4.process(cam4.render(truth), 0.0)
    assert not any(b.valid for b in f4.bodies.values())


def test_marker_id_outside_the_dictionary_is_refused():
    with pytest.raises(ValueError, match="marker id 60 does not exist in DICT_4X4_50"):
        tracker_from_lab_config(_lab("DICT_4X4_50"))


def test_server_camera_source_honours_the_dictionary(tmp_path):
    """hil.sources.factory.open_camera_source (the server's camera source) on a video of a
    DICT_6X6_250 lab: it used to build a DICT_4X4_100 tracker and track nothing."""
    from hil.sources.factory import open_camera_source
    cam, truth = _scene("DICT_6X6_250")
    video = tmp_path / "lab.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, cam.image_size)
    img = cv2.cvtColor(cam.render(truth), cv2.COLOR_GRAY2BGR)
    for _ in range(3):
        w.write(img)
    w.release()
    cam.intrinsics.save(tmp_path / "cam.yaml")
    cam.floor_homography().save(tmp_path / "floor.yaml")
    data = _lab_dict("DICT_6X6_250")
    del data["markers"]["object_side_m"]  # only the fields the server's camera source always had
    data["pose_source"] = {"kind": "camera", "device": str(video)}
    data["camera"] = {"intrinsics": str(tmp_path / "cam.yaml"), "floor": str(tmp_path / "floor.yaml")}
    src = open_camera_source(parse_lab_config(data))
    try:
        frames = list(src)
    finally:
        src.close()
    assert len(frames) == 3
    assert all(frames[-1].bodies[k].valid for k in ("10", "11", "12"))


# ------------------------------------------------------------ rescue pass
@pytest.mark.parametrize("configured", ["DICT_4X4_100", "DICT_6X6_250"])
def test_clutter_gives_no_detection_and_rescue_invents_no_id(configured):
    """Cluttered images (textures, print-like patterns, other dictionaries'
    markers, noise) with no configured marker: nothing is tracked, and the
    rescue pass adds no id that is not configured (bench/bench_aruco_clutter.py
    runs 1000 frames)."""
    cam = VirtualCamera(image_size=(1920, 1080))
    tr = ArucoTracker(_registry(), None, cam.floor_homography(), cam.arena_size, dictionary=configured)
    rng = np.random.default_rng(20261215)
    for k in range(12):
        img = clutter_image(rng, (1920, 1080), configured)
        with_rescue = set(tr.detect(img)[1].tolist())
        tr.rescue_rejected = False
        first_pass = set(tr.detect(img)[1].tolist())
        tr.rescue_rejected = True
        assert with_rescue - first_pass <= CONFIGURED, k
        res = tr.process_detailed(img, 0.1 * k)
        assert res.detections == [], k
        assert not any(b.valid for b in res.frame.bodies.values()), k


def test_foreign_dictionaries_exclude_the_configured_family():
    assert "DICT_4X4_1000" not in foreign_dictionaries("DICT_4X4_100")
    assert "DICT_6X6_1000" not in foreign_dictionaries("DICT_6X6_250")
    assert "DICT_4X4_1000" in foreign_dictionaries("DICT_6X6_250")


def _damaged_scene():
    """A robot marker with one bit cell painted over: the first pass (no bit
    correction) cannot read it, the rescue pass (1-bit correction) can."""
    cam = VirtualCamera(robot_ids={"r0": 10}, effects=ImageEffects(noise_sigma=1.0), seed=5)
    intact = cam.render({"r0": BodyPose(0.3, -0.2, 0.7)})
    bm = cam._bitmap(10).copy()
    px = 16
    pad = int(round(cam.marker_margin_cells * px))
    r0, c0 = pad + 2 * px, pad + 3 * px          # inner cell (1, 2)
    cell = bm[r0:r0 + px, c0:c0 + px]
    bm[r0:r0 + px, c0:c0 + px] = cam.WHITE if cell.mean() < 0.5 else cam.BLACK
    cam._bitmaps[10] = bm
    return cam, intact


def test_rescued_marker_needs_the_body_tracked_nearby():
    cam, intact = _damaged_scene()
    reg = MarkerRegistry().add_robot("r0", 10)
    H = cam.floor_homography()

    def tracker():
        return ArucoTracker(reg, cam.intrinsics, H, cam.arena_size)
    here = cam.render({"r0": BodyPose(0.3, -0.2, 0.7)})
    far = cam.render({"r0": BodyPose(-0.4, 0.5, 0.7)})
    t = tracker()
    t.rescue_rejected = False
    assert not t.process(here, 0.0).bodies["r0"].valid      # the first pass cannot read it
    # never tracked: the corrected read is not trusted
    t = tracker()
    res = t.process_detailed(here, 0.0)
    assert not res.frame.bodies["r0"].valid
    assert res.rejected.get("rescue_unconfirmed") == [10]
    # tracked here a frame ago: the corrected read at the same place is accepted
    t = tracker()
    assert t.process(intact, 0.0).bodies["r0"].valid
    got = t.process(here, 0.1).bodies["r0"]
    assert got.valid and math.hypot(got.x - 0.3, got.y + 0.2) < 0.005
    # ... but not a metre away, nor long after
    t = tracker()
    t.process(intact, 0.0)
    assert not t.process(far, 0.1).bodies["r0"].valid
    t = tracker()
    t.process(intact, 0.0)
    assert not t.process(here, 5.0).bodies["r0"].valid


# ------------------------------------------------------------- intrinsics
K = np.array([[1371.2, 0.0, 959.5], [0.0, 1370.8, 539.5], [0.0, 0.0, 1.0]])
D = np.array([-0.15, 0.03, 0.001, -0.001, 0.0])


@pytest.mark.parametrize("ext", ["yaml", "yml", "xml"])
def test_opencv_calibration_file_without_image_size(tmp_path, ext):
    """As OpenCV's ArUco/ChArUco calibration tutorials write it: camera_matrix and
    distortion_coefficients only (plus metadata), no image_width."""
    p = tmp_path / f"cam.{ext}"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("calibration_time", "Tue Dec 15 10:00:00 2026")
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", D.reshape(-1, 1))
    fs.write("avg_reprojection_error", 0.21)
    fs.release()
    intr = CameraIntrinsics.load(p)
    assert np.allclose(intr.K, K) and np.allclose(intr.dist, D)
    assert intr.size == (1920, 1080) and intr.size_from_file is False


def test_opencv_tutorial_layout_with_size_and_other_tools(tmp_path):
    p = tmp_path / "out_camera_data.xml"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    for k, v in (("nr_of_frames", 25), ("image_width", 1280), ("image_height", 720),
                 ("board_width", 9), ("board_height", 6), ("square_size", 25.0), ("flags", 0)):
        fs.write(k, v)
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", D[:4].reshape(-1, 1))
    fs.write("per_view_reprojection_errors", np.ones((25, 1)))
    fs.release()
    intr = CameraIntrinsics.load(p)
    assert intr.size == (1280, 720) and intr.size_from_file and intr.dist.size == 4
    # interactive-calibration names
    q = tmp_path / "interactive.yaml"
    fs = cv2.FileStorage(str(q), cv2.FILE_STORAGE_WRITE)
    fs.write("cameraResolution", np.array([[1920, 1080]], np.int32))
    fs.write("cameraMatrix", K)
    fs.write("dist_coeffs", D.reshape(1, -1))
    fs.release()
    intr = CameraIntrinsics.load(q)
    assert intr.size == (1920, 1080) and np.allclose(intr.K, K)
    # ROS camera_info (plain YAML, {rows, cols, data})
    r = tmp_path / "ros.yaml"
    r.write_text("image_width: 640\nimage_height: 480\ncamera_name: cam\n"
                 "camera_matrix:\n  rows: 3\n  cols: 3\n  data: [500, 0, 320, 0, 500, 240, 0, 0, 1]\n"
                 "distortion_model: plumb_bob\n"
                 "distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [0.1, -0.2, 0, 0, 0]\n")
    intr = CameraIntrinsics.load(r)
    assert intr.size == (640, 480) and intr.K[0, 0] == 500 and intr.dist[1] == pytest.approx(-0.2)


def test_bad_camera_matrix_is_refused(tmp_path):
    p = tmp_path / "bad.yaml"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", np.eye(2))
    fs.release()
    with pytest.raises(ValueError, match="not 3 x 3"):
        CameraIntrinsics.load(p)


def test_an_opencv_assertion_in_the_rescue_pass_skips_the_crop():
    """OpenCV 5's CORNER_REFINE_CONTOUR can assert (nContours.size() >= 2) on a
    degenerate crop; seen once in 1000 cluttered frames. The frame goes on."""
    cam, intact = _damaged_scene()
    tr = ArucoTracker(MarkerRegistry().add_robot("r0", 10), cam.intrinsics, cam.floor_homography(),
                      cam.arena_size)

    class Raising:
        def detectMarkers(self, img):
            raise cv2.error("(-215:Assertion failed) nContours.size() >= 2")
    tr.rescue_detector = tr.small_window_detector = tr.exact_detector = Raising()
    here = cam.render({"r0": BodyPose(0.3, -0.2, 0.7)})
    res = tr.process_detailed(here, 0.0)
    assert tr.detect_errors >= 1 and not res.frame.bodies["r0"].valid
    tr.detector = Raising()
    assert not tr.process(intact, 0.1).bodies["r0"].valid and tr.detect_errors >= 2
