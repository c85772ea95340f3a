"""Camera intrinsics from ChArUco board views (``cv2.calibrateCamera``).

* :func:`calibrate_views` fits K and the distortion to the board views,
  drops outlier corners (reprojection error above ``max(outlier_px,
  outlier_factor * median)``: a wrong sub-pixel lock on a steep view) and
  refits; reports the RMS reprojection error and the per-view RMS.
* :func:`calibrate_images` detects the board in image files or arrays first;
  fewer than ``min_views`` usable views is a :class:`CalibrationError`
  (nothing written).
* :func:`save_result` writes the OpenCV-readable intrinsics file
  (:meth:`CameraIntrinsics.save`: YAML, or JSON for ``.json``) and a small
  report next to it.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np

from hil.sources.camera_model import CameraIntrinsics

from .board import BoardSpec, BoardView, detect_board
from .coverage import Coverage
from .errors import CalibrationError

__all__ = ["CameraCalibration", "calibrate_views", "calibrate_images", "save_result",
           "undistortion_check"]


@dataclass
class CameraCalibration:
    intrinsics: CameraIntrinsics
    rms_px: float                       # over all kept corners
    per_view_rms_px: list[float]
    view_names: list[str]
    n_points: int
    n_outliers: int
    coverage: Coverage
    rejected_images: list[str] = field(default_factory=list)   # no board / too few corners
    residuals_px: list[np.ndarray] = field(default_factory=list, repr=False)  # per view (N, 2)
    image_pts: list[np.ndarray] = field(default_factory=list, repr=False)

    def summary(self) -> dict:
        K = self.intrinsics.K
        return {
            "image_size": list(self.intrinsics.size),
            "fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
            "distortion": [float(x) for x in self.intrinsics.dist],
            "rms_reprojection_px": self.rms_px,
            "views": len(self.per_view_rms_px),
            "per_view_rms_px": dict(zip(self.view_names, [round(float(e), 4) for e in self.per_view_rms_px])),
            "corners": self.n_points, "outlier_corners": self.n_outliers,
            "coverage_fraction": self.coverage.fraction,
            "rejected_images": self.rejected_images,
        }

    def report(self) -> str:
        s = self.summary()
        worst = sorted(s["per_view_rms_px"].items(), key=lambda kv: -kv[1])[:3]
        lines = [f"camera: {s['views']} views, {s['corners']} corners ({s['outlier_corners']} outliers dropped)",
                 f"  fx {s['fx']:.2f}  fy {s['fy']:.2f}  cx {s['cx']:.2f}  cy {s['cy']:.2f} px",
                 "  distortion " + " ".join(f"{d:+.5f}" for d in s["distortion"]),
                 f"  RMS reprojection error {s['rms_reprojection_px']:.3f} px; worst views: "
                 + ", ".join(f"{n} {e:.3f}" for n, e in worst),
                 f"  image coverage {100 * s['coverage_fraction']:.0f} % of cells:",
                 *("    " + r for r in self.coverage.text().splitlines())]
        if self.rejected_images:
            lines.append(f"  images without a usable board: {', '.join(self.rejected_images)}")
        return "\n".join(lines)


def _fit(views: Sequence[BoardView], size, flags):
    obj = [v.board_pts.astype(np.float32).reshape(-1, 1, 3) for v in views]
    img = [v.image_pts.astype(np.float32).reshape(-1, 1, 2) for v in views]
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-9)
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, tuple(size), None, None,
                                                     flags=flags, criteria=crit)
    res = []
    for v, rv, tv in zip(views, rvecs, tvecs):
        p, _ = cv2.projectPoints(v.board_pts.reshape(-1, 1, 3), rv, tv, K, dist)
        res.append(p.reshape(-1, 2) - v.image_pts)
    return float(rms), K, dist.ravel(), res


def calibrate_views(views: Sequence[BoardView], image_size, min_views: int = 6,
                    flags: int = 0, outlier_px: float = 1.0, outlier_factor: float = 5.0,
                    rejected_images: Iterable[str] = ()) -> CameraCalibration:
    """Fit the intrinsics to board views (at least ``min_views``)."""
    views = [v for v in views if v is not None and v.n >= 6]
    if len(views) < min_views:
        raise CalibrationError(
            f"the board was found in {len(views)} usable view(s); at least {min_views} are needed "
            "(show the whole board at several distances, tilts and image positions)")
    rms, K, dist, res = _fit(views, image_size, flags)
    n_out = 0
    for _ in range(2):
        err = np.concatenate([np.linalg.norm(r, axis=1) for r in res])
        thr = max(outlier_px, outlier_factor * float(np.median(err)))
        if err.max() <= thr:
            break
        kept = []
        for v, r in zip(views, res):
            ok = np.linalg.norm(r, axis=1) <= thr
            n_out += int((~ok).sum())
            if ok.sum() >= 6:
                kept.append(BoardView(v.ids[ok], v.image_pts[ok], v.board_pts[ok], v.name))
        if len(kept) < min_views:
            break
        views = kept
        rms, K, dist, res = _fit(views, image_size, flags)
    per_view = [float(np.sqrt(np.mean(np.sum(r ** 2, axis=1)))) for r in res]
    cov = Coverage(image_size)
    for v in views:
        cov.add(v.image_pts)
    allres = np.concatenate(res)
    rms = float(np.sqrt(np.mean(np.sum(allres ** 2, axis=1))))
    return CameraCalibration(CameraIntrinsics(K, dist, tuple(image_size)), rms, per_view,
                             [v.name for v in views], int(len(allres)), n_out, cov,
                             list(rejected_images), res, [v.image_pts for v in views])


def _load(item):
    if isinstance(item, np.ndarray):
        return item
    img = cv2.imread(str(item), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise CalibrationError(f"cannot read image {item}")
    return img


def calibrate_images(images, spec: BoardSpec = BoardSpec(), min_views: int = 6,
                     progress: bool = False, flags: int = 0, names=None) -> CameraCalibration:
    """Detect the board in every image (paths or arrays) and calibrate."""
    images = list(images)
    if not images:
        raise CalibrationError("no images given")
    names = list(names) if names is not None else [
        Path(i).name if not isinstance(i, np.ndarray) else f"view{k:02d}" for k, i in enumerate(images)]
    it = zip(images, names)
    if progress:
        from hil.progress import progress_bar
        it = progress_bar(list(it), desc="detect board", unit="image")
    views, rejected, size = [], [], None
    for item, name in it:
        img = _load(item)
        s = (img.shape[1], img.shape[0])
        if size is None:
            size = s
        elif s != size:
            raise CalibrationError(f"image {name} is {s[0]}x{s[1]}, the others {size[0]}x{size[1]}")
        v = detect_board(img, spec, name=name)
        (views.append(v) if v is not None else rejected.append(name))
    return calibrate_views(views, size, min_views=min_views, flags=flags, rejected_images=rejected)


def save_result(result: CameraCalibration, path, plot: bool = True) -> list[Path]:
    """Write the intrinsics (OpenCV FileStorage YAML/JSON), a JSON report and
    optionally a PNG of the reprojection residuals.  Returns the paths."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    result.intrinsics.save(path)
    rep = path.with_name(path.stem + "_report.json")
    rep.write_text(json.dumps(result.summary(), indent=2) + "\n")
    out = [path, rep]
    if plot:
        from .plots import plot_camera_residuals
        out.append(plot_camera_residuals(result, path.with_name(path.stem + "_residuals.png")))
    return out


def undistortion_check(est: CameraIntrinsics, true: CameraIntrinsics, distorted_px, ideal_px):
    """Lens-model accuracy against ground truth.  ``distorted_px`` (N, 2) are
    true image positions of points whose true undistorted (pinhole) pixels
    are ``ideal_px`` (N, 2).  They are undistorted with the estimated model
    and compared with the truth in two ways:

    * ``raw``: mapped into the true camera matrix's pixels
      (``K_true K_est^-1``), so a sub-pixel principal-point error counts;
    * ``lens``: after the one best-fit homography between the two ideal
      pixel frames (the same for every view -- what a small change of K or a
      camera rotation does, and what the floor homography absorbs), i.e. the
      error of the distortion model itself.

    Returns ``{"raw": (N,), "lens": (N,)}`` pixel differences."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-9)
    p = np.asarray(distorted_px, np.float64).reshape(-1, 1, 2)
    ideal = np.asarray(ideal_px, np.float64).reshape(-1, 2)
    q = cv2.undistortPoints(p, est.K, est.dist, P=est.K, criteria=crit).reshape(-1, 2)
    raw = cv2.perspectiveTransform(q.reshape(-1, 1, 2), true.K @ np.linalg.inv(est.K)).reshape(-1, 2)
    H, _ = cv2.findHomography(q, ideal, 0)
    lens = cv2.perspectiveTransform(q.reshape(-1, 1, 2), H).reshape(-1, 2)
    return {"raw": np.linalg.norm(raw - ideal, axis=1), "lens": np.linalg.norm(lens - ideal, axis=1)}
