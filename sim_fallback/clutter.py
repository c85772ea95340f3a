"""Cluttered synthetic camera images with no marker of a given dictionary (seeded).

For false-detection tests of the ArUco tracker: a floor texture (smooth
random noise, wood-like stripes), print-like patterns (text, tables,
checkerboards, barcode stripes, QR-like module blocks), markers of *other*
dictionaries (different bit-grid sizes, AprilTags), random rectangles and
blobs, then blur, uneven lighting and Gaussian noise -- everything an
overhead camera sees on a cluttered lab floor except the lab's own markers.
"""
from __future__ import annotations

import string

import cv2
import numpy as np

from hil.limits import MARKER_DICTIONARY

__all__ = ["clutter_image", "foreign_dictionaries"]

_FAMILIES = ("DICT_4X4_1000", "DICT_5X5_1000", "DICT_6X6_1000", "DICT_7X7_1000",
             "DICT_ARUCO_ORIGINAL", "DICT_APRILTAG_16h5", "DICT_APRILTAG_25h9",
             "DICT_APRILTAG_36h11", "DICT_ARUCO_MIP_36h12")


def foreign_dictionaries(configured: str) -> list[str]:
    """Dictionaries whose markers are not markers of ``configured``: other bit-grid
    sizes (DICT_4X4_50 is the start of DICT_4X4_100, so a same-size ArUco
    family is never "foreign"), and the AprilTag / MIP families."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, configured))
    out = []
    for name in _FAMILIES:
        o = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
        aruco_family = name.startswith("DICT_") and name[5].isdigit()
        if aruco_family and configured[5].isdigit() and o.markerSize == d.markerSize:
            continue
        if name == configured:
            continue
        out.append(name)
    return out


def _smooth_noise(rng, h, w, scale):
    small = rng.random((max(2, h // scale), max(2, w // scale))).astype(np.float32)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


def _warp_paste(img, patch, rng, size_px):
    """Paste ``patch`` rotated and slightly perspective-warped, about ``size_px`` wide."""
    h, w = patch.shape[:2]
    H, W = img.shape[:2]
    cx, cy = rng.uniform(0, W), rng.uniform(0, H)
    ang = rng.uniform(0, 2 * np.pi)
    s = size_px / max(h, w)
    c, si = np.cos(ang) * s, np.sin(ang) * s
    src = np.float32([[0, 0], [w, 0], [w, h], [0, h]]) - [w / 2, h / 2]
    dst = np.float32([[c * x - si * y + cx, si * x + c * y + cy] for x, y in src])
    dst += rng.normal(0, 0.04 * size_px, dst.shape).astype(np.float32)
    x0, y0 = int(max(0, np.floor(dst[:, 0].min()))), int(max(0, np.floor(dst[:, 1].min())))
    x1, y1 = int(min(W, np.ceil(dst[:, 0].max()) + 1)), int(min(H, np.ceil(dst[:, 1].max()) + 1))
    if x1 <= x0 or y1 <= y0:
        return
    M = cv2.getPerspectiveTransform((src + [w / 2, h / 2]).astype(np.float32),
                                    (dst - [x0, y0]).astype(np.float32))
    size = (x1 - x0, y1 - y0)
    mask = cv2.warpPerspective(np.full((h, w), 255, np.uint8), M, size, flags=cv2.INTER_NEAREST)
    warped = cv2.warpPerspective(patch, M, size, flags=cv2.INTER_LINEAR)
    roi = img[y0:y1, x0:x1]
    roi[mask > 0] = warped[mask > 0]


_CHARS = np.array(list(string.ascii_letters + string.digits + " .,;:#"))


def _text_block(rng, w, h):
    img = np.full((h, w), int(rng.integers(200, 250)), np.uint8)
    y = 14
    while y < h - 4:
        n = int(rng.integers(8, 40))
        s = "".join(_CHARS[rng.integers(0, len(_CHARS), n)])
        cv2.putText(img, s, (4, y), int(rng.integers(0, 8)), float(rng.uniform(0.3, 0.6)),
                    int(rng.integers(0, 60)), 1, cv2.LINE_AA)
        y += int(rng.integers(12, 22))
    return img


def _table(rng, w, h):
    img = np.full((h, w), 240, np.uint8)
    for x in np.linspace(0, w - 1, int(rng.integers(3, 8))):
        cv2.line(img, (int(x), 0), (int(x), h - 1), 20, 1)
    for y in np.linspace(0, h - 1, int(rng.integers(3, 12))):
        cv2.line(img, (0, int(y)), (w - 1, int(y)), 20, 1)
    return img


def _checker(rng, n=None):
    n = n or int(rng.integers(4, 10))
    cell = int(rng.integers(6, 16))
    a = (np.indices((n, n)).sum(axis=0) % 2).astype(np.uint8) * 255
    return cv2.resize(a, (n * cell, n * cell), interpolation=cv2.INTER_NEAREST)


def _barcode(rng):
    bars = rng.integers(0, 2, int(rng.integers(30, 70))).astype(np.uint8) * 255
    w = np.repeat(bars, rng.integers(1, 4, bars.size))
    return np.tile(w, (int(rng.integers(20, 50)), 1))


def _qr_like(rng):
    n = int(rng.integers(15, 30))
    a = (rng.random((n, n)) < 0.5).astype(np.uint8) * 255
    for (r, c) in ((0, 0), (0, n - 7), (n - 7, 0)):   # finder patterns
        a[r:r + 7, c:c + 7] = 0
        a[r + 1:r + 6, c + 1:c + 6] = 255
        a[r + 2:r + 5, c + 2:c + 5] = 0
    a = cv2.copyMakeBorder(a, 2, 2, 2, 2, cv2.BORDER_CONSTANT, value=255)
    m = int(rng.integers(3, 6))
    return cv2.resize(a, (a.shape[1] * m, a.shape[0] * m), interpolation=cv2.INTER_NEAREST)


def _foreign_marker(rng, names):
    name = str(rng.choice(names))
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
    mid = int(rng.integers(0, d.bytesList.shape[0]))
    img = d.generateImageMarker(mid, (d.markerSize + 2) * 12)
    return cv2.copyMakeBorder(img, 12, 12, 12, 12, cv2.BORDER_CONSTANT, value=255)


def clutter_image(rng: np.random.Generator, size=(1920, 1080), configured: str = MARKER_DICTIONARY,
                  n_items: int = 40) -> np.ndarray:
    """A grey uint8 image (H, W) of clutter without any marker of ``configured``."""
    w, h = int(size[0]), int(size[1])
    base = 90 + 80 * _smooth_noise(rng, h, w, int(rng.integers(20, 120)))
    if rng.random() < 0.5:    # wood-like stripes
        yy = np.arange(h, dtype=np.float32)[:, None]
        base += 25 * np.sin(yy / np.float32(rng.uniform(3, 15)) + 4 * _smooth_noise(rng, h, w, 200))
    img = np.clip(base, 0, 255).astype(np.uint8)
    names = foreign_dictionaries(configured)
    makers = (lambda: _text_block(rng, int(rng.integers(120, 400)), int(rng.integers(60, 240))),
              lambda: _table(rng, int(rng.integers(80, 300)), int(rng.integers(60, 200))),
              lambda: _checker(rng), lambda: _barcode(rng), lambda: _qr_like(rng),
              lambda: _foreign_marker(rng, names), lambda: _foreign_marker(rng, names))
    for _ in range(n_items):
        kind = int(rng.integers(0, len(makers) + 2))
        if kind < len(makers):
            patch = makers[kind]()
            _warp_paste(img, patch, rng, float(rng.uniform(18, 160)))
        elif kind == len(makers):        # a dark or light rectangle (boxes, cables, tape)
            x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
            bw, bh = int(rng.integers(5, 200)), int(rng.integers(5, 200))
            cv2.rectangle(img, (x, y), (x + bw, y + bh), int(rng.integers(0, 256)), -1)
        else:                            # blobs
            cv2.circle(img, (int(rng.integers(0, w)), int(rng.integers(0, h))), int(rng.integers(3, 60)),
                       int(rng.integers(0, 256)), -1, cv2.LINE_AA)
    f = img.astype(np.float32)
    f = cv2.GaussianBlur(f, (0, 0), float(rng.uniform(0.5, 1.5)))
    xx = np.linspace(-1, 1, w, dtype=np.float32)[None, :]
    yy = np.linspace(-1, 1, h, dtype=np.float32)[:, None]
    f *= np.float32(1.0) + np.float32(rng.uniform(-0.2, 0.2)) * xx + np.float32(rng.uniform(-0.2, 0.2)) * yy
    f += rng.standard_normal(f.shape, dtype=np.float32) * np.float32(rng.uniform(1, 6))
    return np.clip(f, 0, 255).astype(np.uint8)
