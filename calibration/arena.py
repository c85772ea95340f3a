"""Arena floor calibration: the homography undistorted pixels -> floor metres
from four or more fixed markers at surveyed positions.

Per image, markers are detected (OpenCV 5 ArUco), their corners refined with
``cv2.cornerSubPix`` (a window inside the marker's one-cell black border),
undistorted with the calibrated intrinsics (``cv2.undistortPoints(P=K)``),
averaged over the images, and ``cv2.findHomography`` fits all corners of all
surveyed markers.  Reported: per-marker residual (RMS over its corners, in
mm, and the mean vector), the median, and warnings for a near-singular fit
(markers nearly collinear or clustered, ill-conditioned H) or residuals over
the threshold.  Fewer than ``min_markers`` surveyed markers seen is a
:class:`CalibrationError` and nothing is written.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from hil.limits import MARKER_DICTIONARY
from hil.sources.aruco_tracker import normalise_ids
from hil.sources.camera_model import CameraIntrinsics, FloorHomography, FloorMarker

from .board import DICTIONARIES
from .errors import CalibrationError

__all__ = ["FloorCalibration", "detect_floor_markers", "fit_floor", "calibrate_floor_images",
           "save_floor"]


@dataclass
class FloorCalibration:
    homography: FloorHomography
    per_marker_mm: dict[int, float]               # RMS corner residual per marker
    per_marker_vec_mm: dict[int, np.ndarray]      # mean residual vector (dx, dy)
    marker_xy: dict[int, tuple[float, float]]     # surveyed centres
    threshold_mm: float
    warnings: list[str] = field(default_factory=list)
    missing: list[int] = field(default_factory=list)   # surveyed but not seen
    condition: float = float("nan")
    corner_res_mm: dict[int, np.ndarray] = field(default_factory=dict, repr=False)  # (4, 2) per marker
    corner_xy: dict[int, np.ndarray] = field(default_factory=dict, repr=False)      # surveyed corners

    @property
    def median_mm(self) -> float:
        return float(np.median(list(self.per_marker_mm.values())))

    @property
    def max_mm(self) -> float:
        return float(max(self.per_marker_mm.values()))

    def summary(self) -> dict:
        H = self.homography
        return {"markers": sorted(self.per_marker_mm), "missing": self.missing,
                "residual_mm": {str(k): round(v, 3) for k, v in sorted(self.per_marker_mm.items())},
                "median_residual_mm": self.median_mm, "max_residual_mm": self.max_mm,
                "threshold_mm": self.threshold_mm, "condition_number": self.condition,
                "camera_position_m": None if H.camera_position_m is None else H.camera_position_m.tolist(),
                "warnings": self.warnings}

    def report(self) -> str:
        lines = [f"floor: {len(self.per_marker_mm)} markers, residual median {self.median_mm:.2f} mm, "
                 f"max {self.max_mm:.2f} mm (warn above {self.threshold_mm:g} mm)"]
        lines += [f"  marker {k:3d}: {v:6.2f} mm" for k, v in sorted(self.per_marker_mm.items())]
        if self.homography.camera_position_m is not None:
            c = self.homography.camera_position_m
            lines.append(f"  camera at ({c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}) m")
        if self.missing:
            lines.append(f"  surveyed but not seen: {self.missing}")
        lines += [f"  WARNING: {w}" for w in self.warnings]
        return "\n".join(lines)


def _refine(gray, c, cells):
    side_px = float(np.mean(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1)))
    win = int(0.45 * side_px / cells)
    if win < 2:
        return c
    pts = np.asarray(c, np.float32).reshape(-1, 1, 2)
    cv2.cornerSubPix(gray, pts, (win, win), (-1, -1),
                     (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-3))
    return pts.reshape(4, 2).astype(np.float64)


def detect_floor_markers(images, markers: Sequence[FloorMarker], intrinsics: CameraIntrinsics | None,
                         dictionary: str = MARKER_DICTIONARY) -> dict[int, np.ndarray]:
    """Surveyed marker id -> its undistorted corners (4, 2), averaged over
    the images (arrays or file paths) in which it is seen exactly once."""
    if isinstance(images, np.ndarray):
        images = [images]
    d = cv2.aruco.getPredefinedDictionary(DICTIONARIES[dictionary])
    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_CONTOUR
    det = cv2.aruco.ArucoDetector(d, p)
    cells = d.markerSize + 2
    wanted = {m.marker_id for m in markers}
    acc: dict[int, list[np.ndarray]] = {}
    for img in images:
        if not isinstance(img, np.ndarray):
            path = img
            img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise CalibrationError(f"cannot read image {path}")
        gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        corners, ids, _ = det.detectMarkers(gray)
        ids = normalise_ids(ids)
        for c, i in zip(corners, ids):
            i = int(i)
            if i not in wanted or int(np.sum(ids == i)) > 1:
                continue
            c = _refine(gray, np.asarray(c, np.float64).reshape(4, 2), cells)
            und = intrinsics.undistort_points(c) if intrinsics is not None else c
            acc.setdefault(i, []).append(und)
    return {i: np.mean(v, axis=0) for i, v in acc.items()}


def fit_floor(seen: dict[int, np.ndarray], markers: Sequence[FloorMarker], K=None,
              min_markers: int = 4, threshold_mm: float = 5.0) -> FloorCalibration:
    """Homography from the undistorted corners of the surveyed markers."""
    by_id = {m.marker_id: m for m in markers}
    ids = sorted(i for i in seen if i in by_id)
    missing = sorted(set(by_id) - set(ids))
    if len(ids) < min_markers:
        raise CalibrationError(
            f"floor calibration needs at least {min_markers} surveyed markers in view; "
            f"saw {len(ids)} ({ids}) of {sorted(by_id)}" + (f", missing {missing}" if missing else ""))
    img = np.concatenate([seen[i] for i in ids])
    flo = np.concatenate([by_id[i].corners() for i in ids])
    try:
        H = FloorHomography.from_correspondences(img, flo, K=K)
    except ValueError as e:
        raise CalibrationError(f"floor homography failed: {e}") from None
    warnings = []
    # near-singular: the surveyed centres must span the floor in 2-D
    centres = np.array([[by_id[i].x, by_id[i].y] for i in ids])
    sv = np.linalg.svd(centres - centres.mean(axis=0), compute_uv=False)
    if sv[1] < 0.15 * sv[0]:
        warnings.append(f"floor markers are nearly collinear (spread ratio {sv[1] / sv[0]:.3f}): "
                        "the homography is near-singular across the line; add markers off it")
    # conditioning of H with both sides normalised to unit scale
    def norm_T(p):
        c = p.mean(axis=0)
        s = np.sqrt(2) / max(np.mean(np.linalg.norm(p - c, axis=1)), 1e-12)
        return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1.0]])
    Hn = norm_T(flo) @ H.H @ np.linalg.inv(norm_T(img))
    cond = float(np.linalg.cond(Hn))
    if not np.isfinite(cond) or cond > 1e3:
        warnings.append(f"floor homography is ill-conditioned (condition number {cond:.3g})")
    proj = H.image_to_floor(img)
    per, vec, cres, cxy = {}, {}, {}, {}
    for k, i in enumerate(ids):
        r = (proj[4 * k:4 * k + 4] - flo[4 * k:4 * k + 4]) * 1000.0
        per[i] = float(np.sqrt(np.mean(np.sum(r ** 2, axis=1))))
        vec[i] = r.mean(axis=0)
        cres[i], cxy[i] = r, flo[4 * k:4 * k + 4]
    bad = [i for i in ids if per[i] > threshold_mm]
    if bad:
        warnings.append(f"residual above {threshold_mm:g} mm at markers {bad} "
                        "(check their surveyed positions, ids and the camera calibration)")
    return FloorCalibration(H, per, vec, {i: (by_id[i].x, by_id[i].y) for i in ids}, threshold_mm,
                            warnings, missing, cond, cres, cxy)


def calibrate_floor_images(images, markers: Sequence[FloorMarker], intrinsics: CameraIntrinsics | None,
                           dictionary: str = MARKER_DICTIONARY, min_markers: int = 4,
                           threshold_mm: float = 5.0) -> FloorCalibration:
    seen = detect_floor_markers(images, markers, intrinsics, dictionary)
    return fit_floor(seen, markers, None if intrinsics is None else intrinsics.K,
                     min_markers=min_markers, threshold_mm=threshold_mm)


def save_floor(result: FloorCalibration, path, plot: bool = True) -> list[Path]:
    """Write the homography (OpenCV FileStorage), a JSON report and a PNG plot."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    result.homography.save(path)
    rep = path.with_name(path.stem + "_report.json")
    rep.write_text(json.dumps(result.summary(), indent=2) + "\n")
    out = [path, rep]
    if plot:
        from .plots import plot_floor_residuals
        out.append(plot_floor_residuals(result, path.with_name(path.stem + "_residuals.png")))
    return out
