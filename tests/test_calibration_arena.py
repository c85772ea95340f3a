"""Arena floor homography from surveyed markers (virtual camera, known
truth), warnings, the arena definition check and bad input."""
import copy
import math

import numpy as np
import pytest

from calibration.arena import calibrate_floor_images, fit_floor, save_floor
from calibration.errors import CalibrationError
from calibration.lab_config import check_arena, example_config, load_config, write_config
from hil.camera_tracking import CameraSettings
from hil.sources.camera_model import FloorHomography, FloorMarker
from sim_fallback.virtual_camera import ImageEffects, VirtualCamera, default_corner_markers

MARKERS = default_corner_markers((2.0, 2.0)) + [
    FloorMarker(4 + k, x, y, math.pi / 2, 0.08) for k, (x, y) in
    enumerate([(0.0, -1.06), (1.06, 0.0), (0.0, 1.06), (-1.06, 0.0)])]


def camera(markers, seed=2, tilt=(2.0, -1.5)):
    cs = CameraSettings()
    return VirtualCamera(image_size=cs.image_size, dist=cs.distortion, tilt_deg=tilt, corner_markers=markers,
                         effects=ImageEffects(blur_sigma_px=cs.blur_sigma_px, noise_sigma=cs.noise_sigma),
                         supersample=4, seed=seed)


@pytest.mark.parametrize("markers", [MARKERS[:4], MARKERS], ids=["4 corner markers", "8 markers"])
def test_floor_residual_median_within_2mm(tmp_path, markers):
    cam = camera(markers)
    res = calibrate_floor_images([cam.render({}) for _ in range(3)], markers, cam.intrinsics)
    g = np.stack(np.meshgrid(np.linspace(-1, 1, 21), np.linspace(-1, 1, 21)), -1).reshape(-1, 2)
    est = res.homography.image_to_floor(cam.floor_homography().floor_to_image(g))
    err = np.linalg.norm(est - g, axis=1) * 1000
    print("\n" + res.report())
    print(f"vs truth over the arena: median {np.median(err):.2f} mm, max {err.max():.2f} mm; "
          f"camera height error {1000 * (res.homography.camera_height_m - cam.camera_position_m[2]):+.1f} mm")
    assert res.median_mm <= 2.0
    assert err.max() <= 2.0
    assert not res.warnings
    paths = save_floor(res, tmp_path / "floor.yaml")
    assert np.allclose(FloorHomography.load(paths[0]).H, res.homography.H)
    assert paths[2].name == "floor_residuals.png" and paths[2].stat().st_size > 1000


def test_fewer_than_four_markers_is_an_error_and_writes_nothing(tmp_path):
    cam = camera(MARKERS[:3])
    with pytest.raises(CalibrationError, match="at least 4 surveyed markers.*saw 3"):
        calibrate_floor_images([cam.render({})], MARKERS[:4], cam.intrinsics)
    # through the CLI: exit 2, no floor file, the config unchanged
    from hil.cli import main
    cfg = example_config()
    cfg["arena"]["floor_markers"] = cfg["arena"]["floor_markers"][:3]
    write_config(tmp_path / "lab.yaml", cfg)
    before = (tmp_path / "lab.yaml").read_text()
    assert main(["calibrate", "arena", "--config", str(tmp_path / "lab.yaml"), "--virtual",
                 "--out", str(tmp_path / "floor.yaml")]) == 2
    assert not (tmp_path / "floor.yaml").exists()
    assert (tmp_path / "lab.yaml").read_text() == before


def test_residual_and_near_singular_warnings():
    cam = camera(MARKERS)
    from calibration.arena import detect_floor_markers
    seen = detect_floor_markers([cam.render({})], MARKERS, cam.intrinsics)
    # a marker surveyed 2 cm off where it is
    wrong = [m if m.marker_id != 5 else FloorMarker(5, m.x, m.y + 0.02, m.yaw, m.side_m) for m in MARKERS]
    res = fit_floor(seen, wrong, cam.K, threshold_mm=5.0)
    assert any("above 5 mm" in w and "5" in w for w in res.warnings)
    assert max(res.per_marker_mm, key=res.per_marker_mm.get) == 5
    # four markers nearly on one line
    line = [FloorMarker(10 + k, -0.9 + 0.6 * k, 0.01 * (k % 2), math.pi / 2, 0.08) for k in range(4)]
    cam2 = camera(line)
    res2 = calibrate_floor_images([cam2.render({})], line, cam2.intrinsics)
    assert any("collinear" in w for w in res2.warnings)


def test_arena_definition_check():
    cfg = example_config()
    assert check_arena(cfg) == []
    bad = copy.deepcopy(cfg)
    bad["arena"]["goal"] = [1.5, 0.0]
    bad["arena"]["obstacles"] = [[[0.2, 0.2], [0.5, 0.2], [0.5, 0.5], [0.2, 0.5]],
                                 [[0.4, 0.4], [0.7, 0.4], [0.7, 0.7], [0.4, 0.7]],
                                 [[-0.6, -0.1], [-0.3, -0.1], [-0.3, 0.1], [-0.6, 0.1]]]
    bad["arena"]["floor_markers"].append(dict(bad["arena"]["floor_markers"][0]))
    bad["robots"] = [{"name": "r0", "marker_id": 0, "port": "/dev/rfcomm0"}]
    problems = "\n".join(check_arena(bad))
    assert "goal (1.5, 0.0) is outside" in problems
    assert "obstacle 0 overlaps obstacle 1" in problems
    assert "obstacle 2 overlaps the object" in problems
    assert "floor marker ids repeat" in problems
    assert "both on the floor and on robots: [0]" in problems
    wp = copy.deepcopy(cfg)
    wp["arena"].pop("goal")
    wp["arena"]["waypoints"] = [[0.0, 0.5], [0.35, 0.35]]
    wp["arena"]["obstacles"] = [[[0.2, 0.2], [0.5, 0.2], [0.5, 0.5], [0.2, 0.5]]]
    assert check_arena(wp) == ["waypoint 1 (0.35, 0.35) lies inside obstacle 0"]


def test_cli_arena_check_and_calibrate(tmp_path, capsys):
    from hil.cli import main
    lab = tmp_path / "lab.yaml"
    assert main(["calibrate", "arena", "--config", str(lab), "--init"]) == 0
    cfg = load_config(lab).model_dump()
    cfg["arena"]["goal"] = [3.0, 0.0]
    write_config(lab, cfg)
    assert main(["calibrate", "arena", "--config", str(lab), "--virtual", "--out", str(tmp_path / "f.yaml")]) == 2
    assert "outside" in capsys.readouterr().err and not (tmp_path / "f.yaml").exists()
    cfg["arena"]["goal"] = [0.65, 0.0]
    write_config(lab, cfg)
    assert main(["calibrate", "arena", "--config", str(lab), "--virtual", "--out", str(tmp_path / "f.yaml")]) == 0
    assert load_config(lab).camera.floor == str((tmp_path / "f.yaml").resolve())
    assert len(load_config(lab).floor_markers()) == 4
