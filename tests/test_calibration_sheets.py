"""Printable marker sheets at exact physical size, and the CLI around them."""
import re

import cv2
import numpy as np
import pytest

from calibration.board import BoardSpec, detect_board
from calibration.errors import CalibrationError
from calibration.sheets import arena_marker_sheets, board_sheet, robot_marker_sheets
from sim_fallback.virtual_camera import default_corner_markers

MM_PER_IN = 25.4


def media_boxes(pdf):
    return [tuple(float(v) for v in m.split()) for m in
            re.findall(rb"MediaBox \[ ?([^\]]*)\]", pdf.read_bytes())]


def side_px(corners):
    c = np.asarray(corners).reshape(4, 2)
    return float(np.mean(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1)))


def test_robot_sheet_png_and_pdf_at_exact_size(tmp_path):
    paths = robot_marker_sheets(range(10, 22), tmp_path / "robots", side_mm=45.0)
    pdf, pngs = paths[0], paths[1:]
    assert pdf.suffix == ".pdf" and len(pngs) == 2
    boxes = media_boxes(pdf)
    assert len(boxes) == 2
    for b in boxes:   # A4 in points
        assert b[2] == pytest.approx(210 / MM_PER_IN * 72, abs=0.01)
        assert b[3] == pytest.approx(297 / MM_PER_IN * 72, abs=0.01)
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_100))
    found = []
    for p in pngs:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        assert img.shape == (3508, 2480)           # A4 at 300 dpi
        corners, ids, _ = det.detectMarkers(img)
        found += [int(i) for i in np.ravel(ids)]
        expect = 45.0 / MM_PER_IN * 300
        for c in corners:   # corner-to-corner distance = side in pixel units, -1 px (pixel centres)
            assert side_px(c) == pytest.approx(expect - 1, abs=1.5)
        assert b"pHYs" in p.read_bytes()[:100]
    assert sorted(found) == list(range(10, 22))


def test_arena_and_board_sheets(tmp_path):
    fms = default_corner_markers((2.0, 2.0))
    paths = arena_marker_sheets(fms, tmp_path / "arena")
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_100))
    ids = []
    for p in paths[1:]:
        c, i, _ = det.detectMarkers(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE))
        ids += [int(x) for x in np.ravel(i)]
        assert all(side_px(x) == pytest.approx(80 / MM_PER_IN * 300 - 1, abs=1.5) for x in c)
    assert sorted(ids) == [0, 1, 2, 3]
    spec = BoardSpec()
    paths = board_sheet(spec, tmp_path / "board")
    (box,) = media_boxes(paths[0])
    assert box[2] > box[3]                     # landscape A4 for the 270 x 180 mm board
    img = cv2.imread(str(paths[1]), cv2.IMREAD_GRAYSCALE)
    assert img.shape == (2480, 3508)
    v = detect_board(img, spec)
    assert v.n == spec.n_corners
    # neighbouring corners one square (30 mm) apart
    d = np.linalg.norm(v.image_pts[1] - v.image_pts[0])
    assert d == pytest.approx(30 / MM_PER_IN * 300, abs=1.0)


def test_sheet_errors_write_nothing(tmp_path):
    with pytest.raises(CalibrationError, match="does not fit"):
        robot_marker_sheets([1], tmp_path / "big", side_mm=300)
    with pytest.raises(CalibrationError, match="not in DICT_4X4_100"):
        robot_marker_sheets([500], tmp_path / "bad")
    assert list(tmp_path.iterdir()) == []


def test_cli_markers(tmp_path, capsys):
    from hil.cli import main
    assert main(["calibrate", "markers", "robot", "--ids", "10-14", "--out", str(tmp_path / "r")]) == 0
    assert (tmp_path / "r.pdf").exists() and (tmp_path / "r_p1.png").exists()
    assert main(["calibrate", "markers", "board", "--squares", "5x4", "--square-mm", "40", "--marker-mm", "30",
                 "--out", str(tmp_path / "b")]) == 0
    assert detect_board(cv2.imread(str(tmp_path / "b_p1.png"), 0), BoardSpec(5, 4, 0.04, 0.03)).n == 12
    assert main(["calibrate", "markers", "robot", "--out", str(tmp_path / "none")]) == 2
    assert "give --ids" in capsys.readouterr().err
    assert main(["calibrate", "markers", "board", "--squares", "5x4", "--marker-mm", "40",
                 "--out", str(tmp_path / "x")]) == 2
    assert not list(tmp_path.glob("none*")) and not list(tmp_path.glob("x*"))


def test_cli_camera_virtual(tmp_path, capsys):
    from hil.cli import main
    from hil.sources.camera_model import CameraIntrinsics
    out = tmp_path / "cam.json"
    assert main(["calibrate", "camera", "--virtual", "8", "--out", str(out), "--config", str(tmp_path / "lab.yaml")]) == 0
    text = capsys.readouterr().out
    assert "RMS reprojection error" in text and "vs ground truth" in text
    assert CameraIntrinsics.load(out).size == (1920, 1080)
    assert (tmp_path / "cam_residuals.png").exists()
