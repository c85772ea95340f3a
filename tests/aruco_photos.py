"""Real-looking photos of a printed ChArUco board, of our own (tests and bench/bench_aruco_photos.py).

Like OpenCV's ChArUco tutorial photos (opencv_contrib, aruco
tutorials/charuco_detection/images: a 5 x 7 board of 40 mm squares with
20 mm DICT_6X6_250 markers, held in front of a 640 x 480 camera), which are
binary and not fetched here.  Each seeded photo: the board at a random
distance and tilt (perspective), lens distortion, defocus blur, uneven
lighting (a gradient, vignetting and a soft shadow band), sensor noise, a hand
or a clip partly covering the board's edge now and then, and JPEG
compression.  Returns the grey image and the board pose (rvec, tvec), so a
test knows where every marker is.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from calibration.board import BoardSpec
from calibration.board_render import BoardRenderer, board_pose_looking_at
from sim_fallback.virtual_camera import ImageEffects, VirtualCamera

TUTORIAL_BOARD = BoardSpec(squares_x=5, squares_y=7, square_m=0.04, marker_m=0.02,
                           dictionary="DICT_6X6_250")
IMAGE_SIZE = (640, 480)


def photo_camera(seed: int, blur_px: float, noise: float) -> VirtualCamera:
    rng = np.random.default_rng(seed)
    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    dist = (rng.uniform(-0.25, 0.05), rng.uniform(-0.05, 0.1), 0.0, 0.0, 0.0)
    fx = ImageEffects(blur_sigma_px=blur_px, noise_sigma=noise,
                      gradient=tuple(rng.uniform(-0.35, 0.35, 2)), vignetting=rng.uniform(0.1, 0.4),
                      gain=rng.uniform(0.75, 1.15))
    return VirtualCamera(image_size=IMAGE_SIZE, K=K, dist=dist, effects=fx, supersample=3, seed=seed)


def _shadow(img: np.ndarray, rng) -> np.ndarray:
    """A soft darker band across the image (an arm's or a lamp's shadow)."""
    h, w = img.shape
    a = rng.uniform(0, math.pi)
    d = rng.uniform(-0.4, 0.4) * w
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    dist = (xx - w / 2) * math.cos(a) + (yy - h / 2) * math.sin(a) - d
    band = np.exp(-(dist / rng.uniform(30, 90)) ** 2) * rng.uniform(0.2, 0.45)
    return img * (1.0 - band)


def _occluder(img: np.ndarray, corners_px: np.ndarray, rng) -> np.ndarray:
    """A finger-like dark blob over part of the board's outline."""
    k = int(rng.integers(0, 4))
    p, q = corners_px[k], corners_px[(k + 1) % 4]
    c = p + (q - p) * rng.uniform(0.2, 0.8)
    axes = (int(rng.uniform(12, 30)), int(rng.uniform(35, 70)))
    out = img.copy()
    cv2.ellipse(out, (int(c[0]), int(c[1])), axes, float(rng.uniform(0, 180)), 0, 360,
                float(rng.uniform(40, 110)), -1, cv2.LINE_AA)
    return out


def charuco_photo(seed: int, *, quality: int | None = None, occlude: bool | None = None,
                  distance_m: tuple[float, float] = (0.35, 0.6), max_tilt_deg: float = 45.0):
    """(grey uint8 640 x 480 image, rvec, tvec) of the tutorial board: seeded."""
    rng = np.random.default_rng(seed)
    cam = photo_camera(seed, blur_px=rng.uniform(0.4, 1.3), noise=rng.uniform(1.5, 5.0))
    spec = TUTORIAL_BOARD
    rvec, tvec = board_pose_looking_at(
        spec, cam.K, (rng.uniform(250, 390), rng.uniform(190, 290)), rng.uniform(*distance_m),
        rng.uniform(-max_tilt_deg, max_tilt_deg), rng.uniform(-max_tilt_deg, max_tilt_deg),
        rng.uniform(-180, 180))
    r = BoardRenderer(cam, spec, supersample=3, background=rng.uniform(0.2, 0.7), px_per_m=6000.0)
    img = r.render(rvec, tvec).astype(np.float32)
    img = _shadow(img, rng)
    w, h = spec.size_m
    outline = r.project(rvec, tvec, np.array([[0, 0, 0], [w, 0, 0], [w, h, 0], [0, h, 0]], float))
    if occlude if occlude is not None else rng.random() < 0.5:
        img = _occluder(img, outline, rng)
    img = np.clip(img + 0.5, 0, 255).astype(np.uint8)
    q = int(quality if quality is not None else rng.integers(55, 92))
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, q])
    return cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE), rvec, tvec


def board_marker_corners_px(rvec, tvec, seed: int) -> dict[int, np.ndarray]:
    """Marker id -> its 4 corners (distorted pixels) in the photo of ``seed``."""
    rng = np.random.default_rng(seed)
    cam = photo_camera(seed, 0.0, 0.0)   # the same K and distortion as the photo's camera
    del rng
    board = TUTORIAL_BOARD.cv_board()
    out = {}
    for i, obj in zip(np.asarray(board.getIds()).ravel(), board.getObjPoints()):
        pts, _ = cv2.projectPoints(np.asarray(obj, float).reshape(-1, 1, 3), np.asarray(rvec, float),
                                   np.asarray(tvec, float), cam.K, cam.dist)
        out[int(i)] = pts.reshape(4, 2)
    return out
