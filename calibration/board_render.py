"""Virtual camera images of a ChArUco board at a given 3-D pose, with known
ground truth (tests and ``hil calibrate camera --virtual``).

:class:`sim_fallback.virtual_camera.VirtualCamera` renders only floor scenes,
so this small renderer puts an arbitrary planar target in front of the same
camera: the board image is warped onto the camera's *ideal* (undistorted)
canvas with the exact plane homography ``K [r1 r2 t]`` (supersampled inside
the board's ROI, area-averaged down), then the camera's own distortion map
(``cv2.remap``), blur, lighting and noise are applied -- the same path as
the floor images.  So the pixel at ``cv2.projectPoints(X, rvec, tvec, K,
dist)`` shows board point X.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from .board import BoardSpec

__all__ = ["BoardRenderer", "board_pose_looking_at", "calibration_poses"]


def _rot(axis: str, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def board_pose_looking_at(spec: BoardSpec, K, pixel, distance_m: float, tilt_x_deg=0.0,
                          tilt_y_deg=0.0, roll_deg=0.0):
    """Board pose (rvec, tvec: board -> camera) with the board centre on the
    ray through ``pixel`` (undistorted) at ``distance_m``, tilted about its
    own x / y axes and rolled about its normal."""
    K = np.asarray(K, float)
    ray = np.linalg.solve(K, np.array([pixel[0], pixel[1], 1.0]))
    centre = ray / np.linalg.norm(ray) * distance_m
    R = _rot("x", math.radians(tilt_x_deg)) @ _rot("y", math.radians(tilt_y_deg)) \
        @ _rot("z", math.radians(roll_deg))
    w, h = spec.size_m
    t = centre - R @ np.array([w / 2, h / 2, 0.0])
    rvec, _ = cv2.Rodrigues(R)
    return rvec.ravel(), t


def calibration_poses(spec: BoardSpec, K, image_size, n: int = 18, seed: int = 0,
                      distance_m=(0.45, 0.8), max_tilt_deg: float = 40.0):
    """A seeded set of board poses covering the image (centre, edges and
    corners), at several distances and tilts -- what a careful user does."""
    rng = np.random.default_rng(seed)
    w, h = image_size
    grid = [(fx, fy) for fy in (0.2, 0.5, 0.8) for fx in (0.15, 0.5, 0.85)]
    poses = []
    for k in range(n):
        fx, fy = grid[k % len(grid)]
        fx = float(np.clip(fx + rng.uniform(-0.05, 0.05), 0.1, 0.9))
        fy = float(np.clip(fy + rng.uniform(-0.05, 0.05), 0.1, 0.9))
        d = rng.uniform(*distance_m)
        tx, ty = rng.uniform(-max_tilt_deg, max_tilt_deg, 2)
        roll = rng.uniform(-25, 25)
        poses.append(board_pose_looking_at(spec, K, (fx * (w - 1), fy * (h - 1)), d, tx, ty, roll))
    return poses


class BoardRenderer:
    """Render a ChArUco board in front of a VirtualCamera (its K, distortion
    map and image effects).  Background: a plain grey of ``background``."""

    def __init__(self, camera, spec: BoardSpec, supersample: int = 3, background: float = 0.45,
                 px_per_m: float = 8000.0):
        self.cam, self.spec = camera, spec
        self.supersample = max(1, int(supersample))
        self.background = float(background)
        self.px_per_m = float(px_per_m)
        img = spec.image(px_per_m).astype(np.float32) / 255.0
        # reflectances as the virtual camera's markers
        self.board_img = camera.BLACK + img * (camera.WHITE - camera.BLACK)

    def project(self, rvec, tvec, pts3d=None) -> np.ndarray:
        """Board points (default: all ChArUco corners) -> distorted pixels."""
        pts = self.spec.corners_m() if pts3d is None else np.asarray(pts3d, float).reshape(-1, 3)
        out, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), np.asarray(rvec, float),
                                   np.asarray(tvec, float), self.cam.K, self.cam.dist)
        return out.reshape(-1, 2)

    def _canvas(self, rvec, tvec) -> np.ndarray:
        cam = self.cam
        cw, ch = cam._canvas_size
        canvas = np.full((ch, cw), self.background, np.float32)
        R, _ = cv2.Rodrigues(np.asarray(rvec, float).reshape(3))
        t = np.asarray(tvec, float).reshape(3)
        G = cam.K @ np.c_[R[:, 0], R[:, 1], t]               # board (X, Y) -> ideal pixels
        O = np.array([[1, 0, -cam._canvas_origin[0]], [0, 1, -cam._canvas_origin[1]], [0, 0, 1.0]])
        p = 1.0 / self.px_per_m
        A = np.array([[p, 0, 0.5 * p], [0, p, 0.5 * p], [0, 0, 1.0]])  # board image px -> board m
        H = O @ G @ A
        w, h = self.spec.size_m
        outline = np.array([[0, 0], [w, 0], [w, h], [0, h]], float)
        corners_c = cv2.perspectiveTransform((outline / p - 0.5).reshape(-1, 1, 2), H).reshape(-1, 2)
        cam_pts = (np.c_[outline, np.zeros(4)] @ R.T) + t
        if np.any(cam_pts[:, 2] <= 0.01):
            raise ValueError("board is behind the camera")
        x0 = max(int(math.floor(corners_c[:, 0].min())) - 3, 0)
        y0 = max(int(math.floor(corners_c[:, 1].min())) - 3, 0)
        x1 = min(int(math.ceil(corners_c[:, 0].max())) + 3, cw)
        y1 = min(int(math.ceil(corners_c[:, 1].max())) + 3, ch)
        if x1 <= x0 or y1 <= y0:
            return canvas
        s = self.supersample
        # supersampled pixel j <-> canvas coordinate (j + 0.5) / s - 0.5
        S = np.array([[s, 0, s * (0.5 - x0) - 0.5], [0, s, s * (0.5 - y0) - 0.5], [0, 0, 1.0]])
        size = ((x1 - x0) * s, (y1 - y0) * s)
        M = S @ H
        val = cv2.warpPerspective(self.board_img, M, size, flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        alpha = cv2.warpPerspective(np.ones_like(self.board_img), M, size, flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        roi = (x0, y0, x1, y1)
        cam._composite(canvas, roi, val, alpha)
        return canvas

    def render(self, rvec, tvec) -> np.ndarray:
        """uint8 grey camera image of the board at pose (rvec, tvec: board -> camera)."""
        return self.cam.expose(self._canvas(rvec, tvec))
