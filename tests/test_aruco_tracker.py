"""ArUco tracker against the virtual camera (seeded).

Accuracy scenario (``test_tracking_accuracy_20_robots``):
* 1920x1080, f = 1371 px, camera 2.95 m above a 2 x 2 m arena, tilted
  (2, -1.5) deg; distortion (k1, k2, p1, p2, k3) = (-0.15, 0.03, 0.001, -0.001, 0);
* Gaussian blur sigma 1.0 px, Gaussian noise sigma 3 grey levels, gain
  gradient (+15 % across x, -10 % across y), 20 % vignetting;
* 20 robots, 45 mm DICT_4X4_100 markers 50 mm above the floor on 70 mm
  bodies, starting at random non-overlapping poses and moving a few mm per
  frame, each with a hidden marker offset
  (sigma 4 mm) and heading offset (sigma 3 deg) that the tracker gets as its
  per-robot calibration;
* floor homography fitted by the tracker from the 4 corner markers (80 mm)
  in the first image, camera position recovered from it and K;
* the tracker's default (tuned) detector parameters.
"""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from hil.model import Arena, BodyPose, wrap_angle
from hil.sources.aruco_tracker import (ArucoTracker, MarkerRegistry, VideoFrameSource,
                                       normalise_ids)
from hil.sources.camera_model import (CameraIntrinsics, FloorHomography, MarkerMount,
                                      camera_pose_from_homography)
from sim_fallback.virtual_camera import BodyMarker, ImageEffects, VirtualCamera

N_ROBOTS = 20
SIDE = 0.045
HEIGHT = 0.05
DIST = (-0.15, 0.03, 0.001, -0.001, 0.0)
EFFECTS = ImageEffects(blur_sigma_px=1.0, noise_sigma=3.0, gradient=(0.15, -0.10), vignetting=0.2)
OBJECT_OUTLINE = np.array([[-0.12, -0.07], [0.12, -0.07], [0.12, 0.07], [-0.12, 0.07]])
OBJECT_MARKERS = [(70, MarkerMount(-0.06, 0.0, 0.0, 0.05)), (71, MarkerMount(0.06, 0.0, 0.0, 0.05))]


def robot_ids(n=N_ROBOTS):
    return {f"r{i:02d}": 10 + i for i in range(n)}


def random_poses(rng, names, half=0.93, min_gap=0.075, keep_out=None):
    pts = []
    while len(pts) < len(names):
        p = rng.uniform(-half, half, 2)
        if keep_out is not None and np.hypot(*(p - keep_out[:2])) < keep_out[2]:
            continue
        if all(np.hypot(*(p - q)) > min_gap for q in pts):
            pts.append(p)
    return {n: BodyPose(float(p[0]), float(p[1]), float(rng.uniform(-np.pi, np.pi)))
            for n, p in zip(names, pts)}


def make_registry(cam: VirtualCamera, ids) -> MarkerRegistry:
    reg = MarkerRegistry()
    for name, mid in ids.items():
        reg.add_robot(name, mid, side_m=cam.robot_marker_side_m, height_m=HEIGHT)
    for fm in cam.corner_markers:
        reg.add_floor_marker(fm)
    return reg


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(20240601)
    ids = robot_ids()
    mounts = {n: MarkerMount(float(rng.normal(0, 0.004)), float(rng.normal(0, 0.004)),
                             float(rng.normal(0, math.radians(3))), HEIGHT) for n in ids}
    cam = VirtualCamera(dist=DIST, tilt_deg=(2.0, -1.5), robot_ids=ids, robot_mounts=mounts,
                        robot_marker_side_m=SIDE, robot_height_m=HEIGHT,
                        object_outline=OBJECT_OUTLINE,
                        object_markers=[BodyMarker(i, m, 0.05) for i, m in OBJECT_MARKERS],
                        effects=EFFECTS, seed=7)
    return cam, ids, mounts


def test_tracking_accuracy_20_robots(scene):
    cam, ids, mounts = scene
    rng = np.random.default_rng(99)
    reg = make_registry(cam, ids)
    reg.add_object("object", OBJECT_MARKERS, side_m=0.05)
    tracker = ArucoTracker(reg, intrinsics=cam.intrinsics, arena=cam.arena_size,
                           calibration=mounts)
    pos_err, head_err, obj_err = [], [], []
    seen = total = swaps = 0
    # robots start at random poses and then move as robots do (a few mm and
    # degrees per frame): the rescue pass only confirms a marker near where
    # its body was last tracked
    obj = BodyPose(float(rng.uniform(-0.5, 0.5)), float(rng.uniform(-0.5, 0.5)),
                   float(rng.uniform(-np.pi, np.pi)))
    truth = random_poses(rng, list(ids), min_gap=0.11, keep_out=(obj.x, obj.y, 0.25))
    for k in range(12):
        if k:
            obj = BodyPose(obj.x + float(rng.normal(0, 0.003)), obj.y + float(rng.normal(0, 0.003)),
                           obj.yaw + float(rng.normal(0, 0.03)))
            truth = {n: BodyPose(p.x + float(rng.normal(0, 0.003)), p.y + float(rng.normal(0, 0.003)),
                                 p.yaw + float(rng.normal(0, 0.05))) for n, p in truth.items()}
        img = cam.render({**truth, "object": obj})
        if k == 0:
            H = tracker.calibrate_floor(img)
            assert H.rms_m < 0.002
            assert np.linalg.norm(H.camera_position_m - cam.camera_position_m) < 0.01
        frame = tracker.process(img, t=0.1 * k)
        assert frame.t == pytest.approx(0.1 * k)
        assert tracker.last_latency_s > 0
        for name, true in truth.items():
            total += 1
            got = frame.bodies[name]
            if not got.valid:
                continue
            seen += 1
            d = [math.hypot(got.x - o.x, got.y - o.y) for o in truth.values()]
            if min(d) < d[list(truth).index(name)] or d[list(truth).index(name)] > 0.035:
                swaps += 1
            pos_err.append(math.hypot(got.x - true.x, got.y - true.y))
            head_err.append(abs(float(wrap_angle(got.yaw - true.yaw))))
        o = frame.bodies["object"]
        assert o.valid
        obj_err.append((math.hypot(o.x - obj.x, o.y - obj.y),
                        abs(float(wrap_angle(o.yaw - obj.yaw)))))
    pos_mm = np.array(pos_err) * 1e3
    head_deg = np.degrees(head_err)
    summary = (f"detected {seen}/{total}; position error median {np.median(pos_mm):.2f} mm, "
               f"p99 {np.percentile(pos_mm, 99):.2f} mm, max {pos_mm.max():.2f} mm; "
               f"heading error median {np.median(head_deg):.2f} deg, "
               f"p99 {np.percentile(head_deg, 99):.2f} deg; swaps {swaps}; "
               f"latency {tracker.latency_summary()}")
    print(summary)
    assert swaps == 0, summary
    assert seen >= 0.97 * total, summary
    assert np.median(pos_mm) <= 3.0, summary
    assert np.percentile(pos_mm, 99) <= 10.0, summary
    assert np.median(head_deg) <= 1.0, summary
    oe = np.array(obj_err)
    assert np.max(oe[:, 0]) < 0.003 and np.degrees(np.max(oe[:, 1])) < 1.0, oe


def test_height_and_offsets_matter(scene):
    """Without height correction / per-robot calibration the error is larger:
    the test scenario does exercise them."""
    cam, ids, mounts = scene
    rng = np.random.default_rng(5)
    truth = random_poses(rng, list(ids))
    img = cam.render(truth)
    H = cam.floor_homography()
    good = ArucoTracker(make_registry(cam, ids), cam.intrinsics, H, cam.arena_size,
                        calibration=mounts).process(img, 0.0)
    nocal = ArucoTracker(make_registry(cam, ids), cam.intrinsics, H, cam.arena_size
                         ).process(img, 0.0)
    # marker heights registered as 0: no height correction
    reg0 = MarkerRegistry()
    for n, i in ids.items():
        reg0.add_robot(n, i, SIDE, height_m=0.0)
    noheight = ArucoTracker(reg0, cam.intrinsics, H, cam.arena_size,
                            calibration={n: MarkerMount(m.offset_x_m, m.offset_y_m,
                                                        m.heading_offset_rad, 0.0)
                                         for n, m in mounts.items()}).process(img, 0.0)

    def err(frame):
        return np.median([math.hypot(frame.bodies[n].x - t.x, frame.bodies[n].y - t.y)
                          for n, t in truth.items() if frame.bodies[n].valid])
    assert err(good) < 0.001
    assert err(nocal) > 2 * err(good)
    assert err(noheight) > 0.008  # ~ r * h / Z: 17 mm at the arena edge


def test_outside_arena_rejected(scene):
    cam, ids, _ = scene
    names = list(ids)
    truth = {names[0]: BodyPose(1.09, 0.0, 0.3),    # 9 cm outside the right wall
             names[1]: BodyPose(0.0, -1.08, 1.0),   # 8 cm below the bottom wall
             names[2]: BodyPose(0.5, 0.5, 0.0)}     # inside
    img = cam.render(truth)
    tr = ArucoTracker(make_registry(cam, ids), cam.intrinsics, cam.floor_homography(),
                      arena=Arena(2.0, 2.0), roi=None)
    res = tr.process_detailed(img, 1.0)
    assert sorted(res.rejected.get("outside_arena", [])) == sorted([ids[names[0]], ids[names[1]]])
    assert not res.frame.bodies[names[0]].valid and not res.frame.bodies[names[1]].valid
    assert res.frame.bodies[names[2]].valid
    assert math.isnan(res.frame.bodies[names[0]].x)  # never seen inside


def test_unregistered_ids_rejected(scene):
    cam, ids, _ = scene
    names = list(ids)
    truth = {n: BodyPose(-0.6 + 0.3 * k, 0.2, 0.1 * k) for k, n in enumerate(names[:5])}
    img = cam.render(truth)
    reg = MarkerRegistry()
    for n in names[:3]:  # only the first three are registered
        reg.add_robot(n, ids[n], SIDE, HEIGHT)
    for fm in cam.corner_markers:
        reg.add_floor_marker(fm)
    tr = ArucoTracker(reg, cam.intrinsics, cam.floor_homography(), cam.arena_size)
    res = tr.process_detailed(img, 0.0)
    assert sorted(res.rejected["unregistered"]) == sorted(ids[n] for n in names[3:5])
    assert set(res.frame.bodies) == set(names[:3])
    assert all(res.frame.bodies[n].valid for n in names[:3])


def test_missing_robot_is_invalid_with_last_pose(scene):
    cam, ids, _ = scene
    names = list(ids)[:2]
    reg = make_registry(cam, {n: ids[n] for n in names})
    tr = ArucoTracker(reg, cam.intrinsics, cam.floor_homography(), cam.arena_size)
    both = {names[0]: BodyPose(0.2, 0.1, 0.5), names[1]: BodyPose(-0.3, 0.4, -1.0)}
    f1 = tr.process(cam.render(both), 0.0)
    assert f1.bodies[names[1]].valid
    f2 = tr.process(cam.render({names[0]: both[names[0]]}), 0.1)
    lost = f2.bodies[names[1]]
    assert not lost.valid
    assert lost.x == pytest.approx(f1.bodies[names[1]].x)
    assert f2.index == f1.index + 1
    assert tr.latency_summary()["n"] == 2
    quiet = ArucoTracker(reg, cam.intrinsics, cam.floor_homography(), cam.arena_size,
                         report_missing=False)
    assert names[1] not in quiet.process(cam.render({names[0]: both[names[0]]}), 0.2).bodies


def test_ids_shape_handling(scene):
    assert normalise_ids(None).shape == (0,)
    np.testing.assert_array_equal(normalise_ids(np.array([3, 4])), [3, 4])
    np.testing.assert_array_equal(normalise_ids(np.array([[3], [4]])), [3, 4])
    np.testing.assert_array_equal(normalise_ids([[7]]), [7])

    cam, ids, _ = scene
    names = list(ids)[:4]
    truth = {n: BodyPose(-0.5 + 0.33 * k, -0.3, 0.7 * k) for k, n in enumerate(names)}
    img = cam.render(truth)
    reg = make_registry(cam, {n: ids[n] for n in names})
    reference = ArucoTracker(reg, cam.intrinsics, cam.floor_homography(), cam.arena_size)
    want = reference.process(img, 0.0)

    class Shaped:
        """Wraps the real detector, returning ids as (N, 1) like OpenCV 4.x."""

        def __init__(self, inner, shape):
            self.inner, self.shape = inner, shape

        def detectMarkers(self, gray):
            corners, i, rej = self.inner.detectMarkers(gray)
            return corners, (None if i is None else np.asarray(i).reshape(self.shape)), rej

    for shape in [(-1, 1), (-1,)]:
        tr = ArucoTracker(reg, cam.intrinsics, cam.floor_homography(), cam.arena_size)
        tr.detector = Shaped(tr.detector, shape)
        got = tr.process(img, 0.0)
        assert got.bodies == want.bodies
    # nothing in view: ids None
    empty = np.full((1080, 1920), 128, np.uint8)
    tr = ArucoTracker(reg, cam.intrinsics, cam.floor_homography(), cam.arena_size)
    assert all(not b.valid for b in tr.process(empty, 0.0).bodies.values())


def test_duplicate_ids_rejected(scene):
    cam, ids, _ = scene
    a, b = list(ids)[:2]
    # render robot b wearing a's marker id
    twin = VirtualCamera(dist=DIST, robot_ids={a: ids[a], b: ids[a]}, robot_marker_side_m=SIDE)
    img = twin.render({a: BodyPose(0.1, 0.1, 0.0), b: BodyPose(-0.4, 0.2, 1.0)})
    reg = make_registry(cam, {a: ids[a]})
    tr = ArucoTracker(reg, twin.intrinsics, twin.floor_homography(), twin.arena_size)
    res = tr.process_detailed(img, 0.0)
    assert res.rejected["duplicate"] == [ids[a], ids[a]]
    assert not res.frame.bodies[a].valid


def test_camera_files_round_trip(tmp_path, scene):
    cam, _, _ = scene
    for suffix in (".yaml", ".json"):
        p = tmp_path / f"intrinsics{suffix}"
        cam.intrinsics.save(p)
        back = CameraIntrinsics.load(p)
        np.testing.assert_allclose(back.K, cam.K)
        np.testing.assert_allclose(back.dist, cam.dist)
        assert back.size == cam.image_size
        # readable by plain OpenCV
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
        np.testing.assert_allclose(fs.getNode("camera_matrix").mat(), cam.K)
        fs.release()
        q = tmp_path / f"floor{suffix}"
        H = cam.floor_homography()
        H.save(q)
        Hb = FloorHomography.load(q)
        np.testing.assert_allclose(Hb.H, H.H, rtol=1e-12)
        np.testing.assert_allclose(Hb.camera_position_m, H.camera_position_m)
    # pose recovered from the homography and K
    R, t, C = camera_pose_from_homography(cam.floor_homography().H, cam.K)
    np.testing.assert_allclose(C, cam.camera_position_m, atol=1e-9)
    registry = make_registry(cam, robot_ids(3))
    again = MarkerRegistry.from_config(registry.to_config())
    assert again.markers == registry.markers and again.floor_markers == registry.floor_markers


def test_video_file_source(tmp_path, scene):
    cam, ids, _ = scene
    names = list(ids)[:3]
    small = VirtualCamera(image_size=(960, 540), robot_ids={n: ids[n] for n in names},
                          robot_marker_side_m=0.09, robot_radius_m=0.06)
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (960, 540))
    if not writer.isOpened():
        pytest.skip("no video writer backend")
    poses = [{n: BodyPose(-0.4 + 0.4 * k, 0.1 * j, 0.3 * j) for k, n in enumerate(names)}
             for j in range(4)]
    for p in poses:
        writer.write(small.render(p, color=True))
    writer.release()
    reg = MarkerRegistry()
    for n in names:
        reg.add_robot(n, ids[n], 0.09, HEIGHT)
    tr = ArucoTracker(reg, small.intrinsics, small.floor_homography(), small.arena_size)
    with VideoFrameSource(path, tr) as src:
        frames = list(src)
    assert len(frames) == 4
    np.testing.assert_allclose([f.t for f in frames], [0.0, 0.1, 0.2, 0.3], atol=1e-6)
    assert [f.index for f in frames] == [0, 1, 2, 3]
    for f, p in zip(frames, poses):
        for n in names:
            assert f.bodies[n].valid
            assert math.hypot(f.bodies[n].x - p[n].x, f.bodies[n].y - p[n].y) < 0.005


def test_downscaled_detection_with_large_markers():
    ids = {"a": 41, "b": 42}
    cam = VirtualCamera(robot_ids=ids, robot_marker_side_m=0.10, robot_radius_m=0.07,
                        effects=ImageEffects(blur_sigma_px=0.8, noise_sigma=2.0), seed=1)
    truth = {"a": BodyPose(0.3, -0.2, 0.4), "b": BodyPose(-0.5, 0.6, -2.0)}
    img = cam.render(truth)
    reg = MarkerRegistry().add_robot("a", 41, 0.10, HEIGHT).add_robot("b", 42, 0.10, HEIGHT)
    tr = ArucoTracker(reg, cam.intrinsics, cam.floor_homography(), cam.arena_size,
                      detect_scale=0.5)
    f = tr.process(img, 0.0)
    for n, t in truth.items():
        assert f.bodies[n].valid
        assert math.hypot(f.bodies[n].x - t.x, f.bodies[n].y - t.y) < 0.002
        assert abs(float(wrap_angle(f.bodies[n].yaw - t.yaw))) < math.radians(1.0)


# ------------------------------------------------ real-looking photos (ChArUco, 640x480)
# Our own renders of OpenCV's tutorial ChArUco board (tests/aruco_photos.py): perspective,
# lens distortion, blur, noise, uneven light and shadows, partial occlusion, JPEG.
from aruco_photos import TUTORIAL_BOARD, charuco_photo, photo_camera  # noqa: E402


def _photo_tracker(seed: int, rvec, tvec) -> ArucoTracker:
    """A tracker for one photo: every board marker a body; the "floor" is the board plane."""
    reg = MarkerRegistry()
    board = TUTORIAL_BOARD.cv_board()
    ids = np.asarray(board.getIds()).ravel()
    for i in ids:
        reg.add_robot(f"m{int(i)}", int(i), side_m=TUTORIAL_BOARD.marker_m, height_m=0.0)
    cam = photo_camera(seed, 0.0, 0.0)          # the photo's K and distortion
    obj = np.concatenate([np.asarray(o, float).reshape(4, 3) for o in board.getObjPoints()])
    px, _ = cv2.projectPoints(obj.reshape(-1, 1, 3), np.asarray(rvec, float), np.asarray(tvec, float),
                              cam.K, cam.dist)
    intr = cam.intrinsics
    floor = obj[:, :2] * [1.0, -1.0]   # the board's y runs down its image: a right-handed floor
    H = FloorHomography.from_correspondences(intr.undistort_points(px.reshape(-1, 2)), floor)
    return ArucoTracker(reg, intr, H, dictionary=TUTORIAL_BOARD.dictionary)


def _plain_ids(img) -> set[int]:
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250),
                                  cv2.aruco.DetectorParameters())
    return set(normalise_ids(det.detectMarkers(img)[1]).tolist())


@pytest.mark.parametrize("seeds", [range(0, 20), range(20, 40)], ids=["photos 0-19", "photos 20-39"])
def test_every_marker_plain_opencv_finds_on_photos_is_tracked(seeds):
    missed = {}
    n_plain = 0
    for seed in seeds:
        img, rvec, tvec = charuco_photo(seed)
        want = _plain_ids(img)
        n_plain += len(want)
        res = _photo_tracker(seed, rvec, tvec).process_detailed(img, 0.0)
        got = {d.marker_id for d in res.detections}
        assert not res.rejected.get("bad_fit")
        if want - got:
            missed[seed] = (sorted(want - got), res.rejected)
    assert n_plain > 200          # the photos do show markers
    assert missed == {}


# Photos (of 1000 seeds) on which the tracker missed a marker plain OpenCV finds, by why:
# the half-size outline fit kept 5-7 vertices (62, 183, 223: a ~20 px marker turned 45 degrees);
# only OpenCV's 3 px threshold window outlines the marker (233, 286, 349, 573: a finger or the
# board's edge touches it; 493, 503); the marker's outline lies in a hole of the chessboard's
# outline at half size (859); the crop framed on a larger outline read it only with corrected
# bits (340, 517).
MISSED_BEFORE = {62: 5, 183: 5, 223: 6, 233: 12, 286: 0, 340: 10, 349: 16, 493: 2, 503: 0,
                 517: 12, 573: 13, 859: 13}


@pytest.mark.parametrize("seed", sorted(MISSED_BEFORE))
def test_the_markers_plain_opencv_found_and_we_missed_are_tracked(seed):
    img, rvec, tvec = charuco_photo(seed)
    mid = MISSED_BEFORE[seed]
    assert mid in _plain_ids(img)
    res = _photo_tracker(seed, rvec, tvec).process_detailed(img, 0.0)
    assert mid in {d.marker_id for d in res.detections}, res.rejected
    assert res.frame.bodies[f"m{mid}"].valid
    assert _plain_ids(img) <= {d.marker_id for d in res.detections}


def test_a_marker_opencv_reads_with_corrected_bits_is_not_unconfirmed():
    """The miss mechanism: in photo 0, marker 11 is no marker for the fast first pass
    (its small threshold window does not close the outline); the rescue pass re-reads
    the candidate, but OpenCV's default detector itself reads it only by correcting
    bits (errorCorrectionRate 0.6 of DICT_6X6_250's capacity).  Trusting only reads
    with no corrected bit, the tracker threw it away as "rescue_unconfirmed" on every
    frame: a body carrying it would never be tracked."""
    img, rvec, tvec = charuco_photo(0)
    tr = _photo_tracker(0, rvec, tvec)
    assert 11 in _plain_ids(img)
    assert 11 not in normalise_ids(tr.detector.detectMarkers(img)[1])          # first pass
    strict = cv2.aruco.DetectorParameters()
    strict.errorCorrectionRate = 0.0
    det0 = cv2.aruco.ArucoDetector(tr.dictionary, strict)
    assert 11 not in normalise_ids(det0.detectMarkers(img)[1])    # read only with corrected bits
    res = tr.process_detailed(img, 0.0)
    assert 11 in {d.marker_id for d in res.detections}
    assert 11 not in res.rejected.get("rescue_unconfirmed", [])
    assert res.frame.bodies["m11"].valid


@pytest.mark.parametrize("name", ["DICT_4X4_100", "DICT_6X6_250", "DICT_APRILTAG_36h11"])
def test_no_marker_of_a_dictionary_looks_flat_to_the_candidate_screen(name):
    from hil.sources.aruco_tracker import _has_cells_of_two_shades, aruco_dictionary
    d = aruco_dictionary(name)
    n = d.markerSize + 2
    cell = 4
    quad = np.array([[8, 8], [8 + n * cell, 8], [8 + n * cell, 8 + n * cell], [8, 8 + n * cell]], float) - 0.5
    for i in range(0, d.bytesList.shape[0], 7):
        img = np.full((n * cell + 16, n * cell + 16), 230, np.uint8)
        img[8:8 + n * cell, 8:8 + n * cell] = cv2.aruco.generateImageMarker(d, i, n * cell, borderBits=1) // 255 * 200 + 20
        img = cv2.GaussianBlur(img, (0, 0), 1.0)
        assert _has_cells_of_two_shades(img, quad, d.markerSize), (name, i)
    flat = np.full_like(img, 230)
    flat[8:8 + n * cell, 8:8 + n * cell] = 25          # a chessboard square
    assert not _has_cells_of_two_shades(cv2.GaussianBlur(flat, (0, 0), 1.0), quad, d.markerSize)
