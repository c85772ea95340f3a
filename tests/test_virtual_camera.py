"""The virtual camera renders what cv2.projectPoints predicts.

Settings used (documented, seeded):
* 1920x1080, f = 1371 px (70 deg HFOV), camera 2.95 m above a 2 x 2 m arena;
* distortion (k1, k2, p1, p2, k3) = (-0.15, 0.03, 0.001, -0.001, 0);
* tilt 2 deg / -1.5 deg (about camera x / y);
* markers DICT_4X4_100, 50 mm on a 70 mm robot 50 mm tall; corner markers 80 mm.
"""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from hil.model import BodyPose
from hil.sources.camera_model import MarkerMount
from sim_fallback.virtual_camera import BodyMarker, ImageEffects, VirtualCamera, look_down_pose

DIST = (-0.15, 0.03, 0.001, -0.001, 0.0)
TILT = (2.0, -1.5)


def random_poses(rng, n, half=0.92, min_gap=0.08):
    pts = []
    while len(pts) < n:
        p = rng.uniform(-half, half, 2)
        if all(np.hypot(*(p - q)) > min_gap for q in pts):
            pts.append(p)
    return {f"r{i}": BodyPose(float(p[0]), float(p[1]), float(rng.uniform(-np.pi, np.pi)))
            for i, p in enumerate(pts)}


@pytest.fixture(scope="module")
def cam():
    ids = {f"r{i}": 10 + i for i in range(12)}
    return VirtualCamera(dist=DIST, tilt_deg=TILT, robot_ids=ids, robot_marker_side_m=0.05,
                         object_outline=np.array([[-0.1, -0.06], [0.1, -0.06], [0.1, 0.06],
                                                  [-0.1, 0.06]]),
                         object_markers=[BodyMarker(60, MarkerMount(-0.05, 0, 0, 0.05)),
                                         BodyMarker(61, MarkerMount(0.05, 0, 0, 0.05))],
                         seed=3)


def _detect(img, dictionary, subpix_win=2):
    """Markers with corners refined by cv2.cornerSubPix in a 5x5 window (which
    stays inside a 50 mm marker's one-cell black border)."""
    p = cv2.aruco.DetectorParameters()
    p.perspectiveRemovePixelPerCell = 8
    corners, ids, _ = cv2.aruco.ArucoDetector(dictionary, p).detectMarkers(img)
    ids = np.asarray(ids).reshape(-1) if ids is not None else np.zeros(0, int)
    out = {}
    for c, i in zip(corners, ids):
        c = np.asarray(c, np.float32).reshape(-1, 1, 2)
        cv2.cornerSubPix(img, c, (subpix_win, subpix_win), (-1, -1),
                         (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-3))
        out[int(i)] = c.reshape(4, 2).astype(float)
    return out


def test_default_camera_fills_frame_with_arena():
    cam = VirtualCamera()
    assert cam.image_size == (1920, 1080)
    assert 2.5 < cam.height_m < 3.5
    # arena corners are inside the image, and the arena spans most of its height
    uv = cam.project([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]])
    assert np.all(uv[:, 1] > 0) and np.all(uv[:, 1] < 1080)
    assert (uv[:, 1].max() - uv[:, 1].min()) > 0.8 * 1080
    # image x along +x, image up along +y
    a, b, c = cam.project([[0, 0, 0], [0.5, 0, 0], [0, 0.5, 0]])
    assert b[0] > a[0] and abs(b[1] - a[1]) < 1e-6
    assert c[1] < a[1]


def test_distortion_map_inverts_projectpoints(cam):
    # every output pixel looks up the undistorted point that projectPoints
    # (with distortion) sends back to that very pixel
    assert cam.distortion_map_error_px() < 0.01


def test_projection_consistency_noise_free(cam):
    """Detected marker corners of a noise-free image match cv2.projectPoints of
    the true 3-D corners (marker tops 50 mm above the floor, distortion,
    tilt) to well under a pixel; the opposite distortion direction does not."""
    rng = np.random.default_rng(11)
    bodies = random_poses(rng, 12)
    bodies["object"] = BodyPose(0.0, 0.0, 0.4)
    # keep robots off the object
    bodies = {k: v for k, v in bodies.items()
              if k == "object" or math.hypot(v.x, v.y) > 0.2}
    img = cam.render(bodies)
    found = _detect(img, cam.dictionary)
    truth = cam.marker_corners_world(bodies)
    assert set(truth) <= set(found), f"missed {set(truth) - set(found)}"
    centre_err, corner_err, wrong_dir = [], [], []
    K, d = cam.K, cam.dist
    for mid, X in truth.items():
        pp = cam.project(X)
        c = found[mid]
        centre_err.append(np.hypot(*(c.mean(0) - pp.mean(0))))
        corner_err.extend(np.hypot(*(c - pp).T))
        bad, _ = cv2.projectPoints(X.reshape(-1, 1, 3), cam.rvec, cam.tvec, K, -d)
        wrong_dir.append(np.hypot(*(c.mean(0) - bad.reshape(4, 2).mean(0))))
    centre_err, corner_err = np.array(centre_err), np.array(corner_err)
    assert np.median(centre_err) < 0.1 and centre_err.max() < 0.3, centre_err
    print(f"centre err median {np.median(centre_err):.3f} max {centre_err.max():.3f} px; "
          f"corner err median {np.median(corner_err):.3f} max {corner_err.max():.3f} px")
    assert np.median(corner_err) < 0.3 and corner_err.max() < 0.7, corner_err
    assert np.median(wrong_dir) > 5.0  # the test would see a reversed distortion


def test_ground_truth_homography_and_height(cam):
    H = cam.floor_homography()
    np.testing.assert_allclose(H.camera_position_m, cam.camera_position_m, atol=1e-9)
    rng = np.random.default_rng(0)
    xy = rng.uniform(-1, 1, (50, 2))
    for h in (0.0, 0.05):
        und = cam.project_ideal(np.c_[xy, np.full(50, h)])
        np.testing.assert_allclose(H.image_to_floor(und, h), xy, atol=1e-9)
        np.testing.assert_allclose(H.floor_to_image(xy, h), und, atol=1e-6)
        # the plane homography says the same
        q = cv2.perspectiveTransform(und.reshape(-1, 1, 2), H.plane_homography(h)).reshape(-1, 2)
        np.testing.assert_allclose(q, xy, atol=1e-9)
    # the distorted image pixel undistorts to the ideal pixel
    X = np.c_[xy, np.zeros(50)]
    und = cam.intrinsics.undistort_points(cam.project(X))
    np.testing.assert_allclose(und, cam.project_ideal(X), atol=1e-3)


def test_look_down_pose_tilt_keeps_target_centred():
    rvec, tvec = look_down_pose(3.0, 3.0, -2.0)
    R, _ = cv2.Rodrigues(rvec)
    C = -R.T @ tvec
    assert C[2] == pytest.approx(3.0)
    # the floor origin lies on the optical axis
    p = R @ np.zeros(3) + tvec
    assert abs(p[0]) < 1e-9 and abs(p[1]) < 1e-9 and p[2] > 0


def test_noise_is_seeded_and_effects_apply():
    kw = dict(robot_ids={"a": 5}, effects=ImageEffects(blur_sigma_px=1.0, noise_sigma=3.0,
                                                       gain=0.9, offset=5.0,
                                                       gradient=(0.1, -0.1), vignetting=0.1))
    bodies = {"a": BodyPose(0.1, 0.2, 0.3)}
    a = VirtualCamera(seed=1, **kw).render(bodies)
    b = VirtualCamera(seed=1, **kw).render(bodies)
    c = VirtualCamera(seed=2, **kw).render(bodies)
    assert a.dtype == np.uint8 and a.shape == (1080, 1920)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    # residual noise of the flat floor ~ noise sigma
    patch = a[500:540, 200:260].astype(float) - c[500:540, 200:260].astype(float)
    assert 3.0 < patch.std() < 5.5  # difference of two sigma-3 noises: ~4.2
    # gradient: the right of the image is brighter than the left, top darker
    assert a[540, 1800] > a[540, 120] + 10
    color = VirtualCamera(seed=1, **kw).render(bodies, color=True)
    assert color.shape == (1080, 1920, 3)


def test_hidden_marker_offsets_move_the_marker():
    mount = MarkerMount(0.01, -0.006, math.radians(5), 0.05)
    cam = VirtualCamera(robot_ids={"a": 5}, robot_mounts={"a": mount})
    pose = BodyPose(0.3, -0.2, 1.0)
    X = cam.marker_corners_world({"a": pose})[5]
    centre = X[:, :2].mean(0)
    c, s = math.cos(1.0), math.sin(1.0)
    np.testing.assert_allclose(centre, [0.3 + c * 0.01 + s * 0.006, -0.2 + s * 0.01 - c * 0.006])
    up = (X[0, :2] + X[1, :2]) / 2 - centre
    assert math.atan2(up[1], up[0]) == pytest.approx(1.0 + math.radians(5))
    assert np.all(X[:, 2] == 0.05)
