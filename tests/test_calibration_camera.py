"""Camera intrinsics from ChArUco views rendered by the virtual camera
(known ground truth), the capture loop, files and bad input."""
import json

import cv2
import numpy as np
import pytest

from calibration.board import BoardSpec, detect_board
from calibration.board_render import BoardRenderer, calibration_poses
from calibration.camera import calibrate_images, calibrate_views, save_result, undistortion_check
from calibration.capture import capture_views
from calibration.errors import CalibrationError
from hil.camera_tracking import CameraSettings
from hil.sources.camera_model import CameraIntrinsics
from sim_fallback.virtual_camera import ImageEffects, VirtualCamera

SPEC = BoardSpec()


@pytest.fixture(scope="module")
def scene():
    cs = CameraSettings()
    cam = VirtualCamera(image_size=cs.image_size, dist=cs.distortion,
                        effects=ImageEffects(blur_sigma_px=cs.blur_sigma_px, noise_sigma=cs.noise_sigma), seed=11)
    r = BoardRenderer(cam, SPEC)
    poses = calibration_poses(SPEC, cam.K, cam.image_size, n=18, seed=5, max_tilt_deg=35)
    images = [r.render(rv, tv) for rv, tv in poses]
    views = [detect_board(img, SPEC, name=f"v{k:02d}") for k, img in enumerate(images)]
    return cam, r, poses, images, views


@pytest.fixture(scope="module")
def result(scene):
    cam, _, _, _, views = scene
    return calibrate_views(views, cam.image_size)


def test_renderer_puts_corners_where_projectpoints_says(scene):
    _, r, poses, _, views = scene
    errs = np.concatenate([np.linalg.norm(r.project(rv, tv, v.board_pts) - v.image_pts, axis=1)
                           for v, (rv, tv) in zip(views, poses)])
    print(f"\ndetected vs true corners: median {np.median(errs):.3f} px, 95% {np.percentile(errs, 95):.3f} px")
    assert np.median(errs) < 0.1


def test_intrinsics_within_one_percent_of_truth(scene, result):
    cam = scene[0]
    K, Kt = result.intrinsics.K, cam.K
    rel = {"fx": K[0, 0] / Kt[0, 0] - 1, "fy": K[1, 1] / Kt[1, 1] - 1,
           "cx": K[0, 2] / Kt[0, 2] - 1, "cy": K[1, 2] / Kt[1, 2] - 1}
    print("\n" + result.report())
    print("relative errors: " + ", ".join(f"{k} {100 * v:+.4f} %" for k, v in rel.items()))
    assert all(abs(v) < 0.01 for v in rel.values())
    assert result.rms_px < 0.3
    assert len(result.per_view_rms_px) == 18 and max(result.per_view_rms_px) < 0.5
    assert result.coverage.fraction > 0.9


def test_undistorted_board_corners_within_half_a_pixel(scene, result):
    cam, r, poses, _, views = scene
    dist_px, ideal_px = [], []
    for v, (rv, tv) in zip(views, poses):
        dist_px.append(r.project(rv, tv, v.board_pts))
        R, _ = cv2.Rodrigues(rv)
        c = v.board_pts @ R.T + tv
        u = c @ cam.K.T
        ideal_px.append(u[:, :2] / u[:, 2:])
    d = undistortion_check(result.intrinsics, cam.intrinsics, np.concatenate(dist_px), np.concatenate(ideal_px))
    print(f"\nundistortion vs truth: lens model max {d['lens'].max():.3f} px (median {np.median(d['lens']):.3f}); "
          f"in the true K's pixels (incl. principal point error) median {np.median(d['raw']):.3f}, "
          f"max {d['raw'].max():.3f} px")
    assert d["lens"].max() < 0.5
    # also over the whole image, not only where the board was
    w, h = cam.image_size
    g = np.stack(np.meshgrid(np.linspace(0, w - 1, 25), np.linspace(0, h - 1, 15)), -1).reshape(-1, 2)
    ideal = cam.intrinsics.undistort_points(g)
    dg = undistortion_check(result.intrinsics, cam.intrinsics, g, ideal)
    print(f"whole image grid: lens model max {dg['lens'].max():.3f} px")
    assert dg["lens"].max() < 0.5


def test_save_is_opencv_readable(tmp_path, result):
    paths = save_result(result, tmp_path / "camera.yaml")
    assert [p.name for p in paths] == ["camera.yaml", "camera_report.json", "camera_residuals.png"]
    fs = cv2.FileStorage(str(tmp_path / "camera.yaml"), cv2.FILE_STORAGE_READ)
    K = fs.getNode("camera_matrix").mat()
    fs.release()
    assert np.allclose(K, result.intrinsics.K)
    back = CameraIntrinsics.load(tmp_path / "camera.yaml")
    assert np.allclose(back.dist, result.intrinsics.dist) and back.size == result.intrinsics.size
    rep = json.loads((tmp_path / "camera_report.json").read_text())
    assert len(rep["per_view_rms_px"]) == 18 and rep["rms_reprojection_px"] < 0.3
    save_result(result, tmp_path / "camera.json", plot=False)
    assert np.allclose(CameraIntrinsics.load(tmp_path / "camera.json").K, result.intrinsics.K)


def test_from_image_files(tmp_path, scene):
    cam, _, _, images, _ = scene
    files = []
    for k, img in enumerate(images[:8]):
        f = tmp_path / f"img{k}.png"
        cv2.imwrite(str(f), img)
        files.append(f)
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((cam.image_size[1], cam.image_size[0]), 120, np.uint8))
    res = calibrate_images(files + [blank], SPEC)
    assert res.rejected_images == ["blank.png"]
    assert abs(res.intrinsics.K[0, 0] / cam.K[0, 0] - 1) < 0.01


def test_board_not_found_in_enough_views_writes_nothing(tmp_path, scene):
    cam, _, _, images, _ = scene
    blank = np.full((cam.image_size[1], cam.image_size[0]), 120, np.uint8)
    with pytest.raises(CalibrationError, match="found in 3 usable view"):
        calibrate_images(images[:3] + [blank] * 5, SPEC)
    from hil.cli import main
    files = []
    for k in range(4):
        f = tmp_path / f"b{k}.png"
        cv2.imwrite(str(f), images[k] if k < 2 else blank)
        files.append(str(f))
    out = tmp_path / "out" / "camera.yaml"
    assert main(["calibrate", "camera", "--images", *files, "--out", str(out)]) == 2
    assert not (tmp_path / "out").exists()


def test_wrong_board_definition_is_not_found(scene):
    _, _, _, images, _ = scene
    other = BoardSpec(dictionary="DICT_4X4_50")
    assert detect_board(images[0], other) is None


class FakeCapture:
    def __init__(self, images):
        self.images = list(images)

    def read(self):
        if not self.images:
            return False, None
        return True, self.images.pop(0)


def test_capture_loop_keeps_distinct_views_and_reports_coverage(tmp_path, scene, capsys):
    cam, _, _, images, _ = scene
    stream = [images[0], images[0], images[1], images[2], images[2], images[3]]
    t = iter(range(100))
    views, kept, cov = capture_views(spec=SPEC, n_views=10, out_dir=tmp_path / "views", show=False,
                                     capture=FakeCapture(stream), preview_path=tmp_path / "preview.png",
                                     clock=lambda: float(next(t)))
    assert len(views) == 4                      # the repeated frames are not kept twice
    assert len(list((tmp_path / "views").glob("*.png"))) == 4
    assert (tmp_path / "preview.png").exists()
    assert 0 < cov.fraction < 1
    assert "coverage" in capsys.readouterr().out
