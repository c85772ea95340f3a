"""Live capture of ChArUco views from a camera (``cv2.VideoCapture``).

The loop grabs frames, detects the board and keeps a view when it shows
enough corners and differs from the views kept so far (new image cells
covered, or the board moved by more than ``min_motion_frac`` of the image
width) at most every ``min_interval_s``.  Progress: a tqdm bar of kept views
with the coverage in its postfix, the coverage grid printed as text, and a
preview (frame + detected corners + coverage tint) shown in a window when
OpenCV has a GUI (``opencv-python-headless`` has none: then the preview is
written to ``preview_path`` instead).  Kept frames are saved as PNGs so the
calibration can be rerun from files.
"""
from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from .board import BoardSpec, detect_board
from .coverage import Coverage
from .errors import CalibrationError

__all__ = ["capture_views"]


def _gui_available() -> bool:
    try:
        cv2.namedWindow("hil calibrate camera", cv2.WINDOW_NORMAL)
        return True
    except cv2.error:
        return False


def capture_views(source=0, spec: BoardSpec = BoardSpec(), n_views: int = 20, out_dir=None,
                  min_corners: int = 12, min_interval_s: float = 0.5, min_motion_frac: float = 0.05,
                  max_frames: int | None = None, show: bool = True, preview_path=None,
                  capture=None, width: int | None = None, height: int | None = None,
                  clock=time.monotonic):
    """Capture up to ``n_views`` distinct board views.  ``capture`` may be any
    object with ``read() -> (ok, image)`` (tests inject one).  Returns
    (views, images, coverage)."""
    from hil.progress import progress_bar
    cap = capture
    if cap is None:
        cap = cv2.VideoCapture(source)
        if not cap.isOpened():
            raise CalibrationError(f"cannot open camera {source!r}")
        if width:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        if height:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
    gui = show and _gui_available()
    out_dir = Path(out_dir) if out_dir else None
    if out_dir:
        out_dir.mkdir(parents=True, exist_ok=True)
    views, images, cov = [], [], None
    last_t, frames = -1e9, 0
    bar = progress_bar(total=n_views, desc="board views", unit="view")
    try:
        while len(views) < n_views and (max_frames is None or frames < max_frames):
            ok, img = cap.read()
            if not ok or img is None:
                break
            frames += 1
            if cov is None:
                cov = Coverage((img.shape[1], img.shape[0]))
            v = detect_board(img, spec, name=f"view{len(views):02d}", min_corners=min_corners)
            keep = False
            now = clock()
            if v is not None and now - last_t >= min_interval_s:
                probe = Coverage(cov.image_size, cov.cells)
                probe.add(v.image_pts)
                new_cells = int(np.sum((probe.counts > 0) & (cov.counts == 0)))
                moved = all(
                    _motion(v, u) > min_motion_frac * cov.image_size[0] for u in views[-5:])
                keep = new_cells > 0 or moved or not views
            if keep:
                views.append(v)
                images.append(img)
                cov.add(v.image_pts)
                last_t = now
                if out_dir:
                    cv2.imwrite(str(out_dir / f"{v.name}.png"), img)
                bar.update(1)
                bar.set_postfix_str(f"coverage {100 * cov.fraction:.0f} %, {v.n} corners")
            if gui or preview_path:
                pre = cov.overlay(img)
                if v is not None:
                    for p in v.image_pts:
                        cv2.circle(pre, (int(round(p[0])), int(round(p[1]))), 4, (0, 255, 255), 1)
                cv2.putText(pre, f"views {len(views)}/{n_views}  coverage {100 * cov.fraction:.0f} %",
                            (20, 40), cv2.FONT_HERSHEY_SIMPLEX, 1.0, (0, 255, 255), 2)
                if gui:
                    cv2.imshow("hil calibrate camera", pre)
                    if (cv2.waitKey(1) & 0xFF) in (27, ord("q")):
                        break
                elif keep:
                    cv2.imwrite(str(preview_path), pre)
    finally:
        bar.close()
        if capture is None:
            cap.release()
        if gui:
            cv2.destroyAllWindows()
    if cov is not None:
        print("coverage ('#' >= 5 corners, '+' some, '.' none):\n" + cov.text())
    return views, images, cov


def _motion(a, b) -> float:
    """Mean displacement of the corners two views share (inf if none)."""
    common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    if len(common) == 0:
        return float("inf")
    return float(np.mean(np.linalg.norm(a.image_pts[ia] - b.image_pts[ib], axis=1)))


def grab_frames(device, n: int) -> list:
    """Up to ``n`` grey frames from an OpenCV capture device (index or URL);
    ValueError when it cannot be opened or delivers none (the server's
    calibration jobs and ``hil calibrate --live`` share it)."""
    cap = cv2.VideoCapture(device)
    try:
        if not cap.isOpened():
            raise ValueError("pose_source.device: cannot open the configured camera")
        out = []
        for _ in range(n * 10):
            ok, img = cap.read()
            if ok and img is not None:
                out.append(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img)
                if len(out) >= n:
                    break
        if not out:
            raise ValueError("the configured camera delivered no frames")
        return out
    finally:
        cap.release()
