"""The ChArUco calibration board: its definition, detection in an image and
the correspondences (board points <-> image points) of one view.

OpenCV 5 API: ``cv2.aruco.CharucoBoard``, ``CharucoDetector.detectBoard``,
``board.matchImagePoints``.  ``ids`` may come back shaped (N,) or (N, 1):
both are accepted.

Board frame (OpenCV's): origin at the board's top-left outer corner as
printed, x to the right, y down the printed page, z into the board; metres.
"""
from __future__ import annotations

from dataclasses import dataclass, asdict

import cv2
import numpy as np

from hil.limits import BOARD_DICTIONARY

__all__ = ["BoardSpec", "BoardView", "detect_board", "DICTIONARIES"]

DICTIONARIES = {name: getattr(cv2.aruco, name) for name in dir(cv2.aruco)
                if name.startswith("DICT_") and isinstance(getattr(cv2.aruco, name), int)}


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board.  Default: 9 x 6 squares of 30 mm with 22 mm
    :data:`hil.limits.BOARD_DICTIONARY` markers (270 x 180 mm, fits an A4 sheet);
    another family than the arena's (:data:`hil.limits.MARKER_DICTIONARY`) so
    board and arena markers never get confused."""

    squares_x: int = 9
    squares_y: int = 6
    square_m: float = 0.030
    marker_m: float = 0.022
    dictionary: str = BOARD_DICTIONARY
    legacy_pattern: bool = False   # boards printed with OpenCV < 4.6

    def __post_init__(self):
        if self.squares_x < 3 or self.squares_y < 3:
            raise ValueError("a ChArUco board needs at least 3 x 3 squares")
        if not 0 < self.marker_m < self.square_m:
            raise ValueError(f"marker side ({self.marker_m}) must be smaller than the square ({self.square_m})")
        if self.dictionary not in DICTIONARIES:
            raise ValueError(f"unknown ArUco dictionary {self.dictionary!r}")

    @property
    def size_m(self) -> tuple[float, float]:
        return self.squares_x * self.square_m, self.squares_y * self.square_m

    @property
    def n_corners(self) -> int:
        return (self.squares_x - 1) * (self.squares_y - 1)

    def cv_board(self) -> "cv2.aruco.CharucoBoard":
        d = cv2.aruco.getPredefinedDictionary(DICTIONARIES[self.dictionary])
        b = cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m, self.marker_m, d)
        if self.legacy_pattern:
            b.setLegacyPattern(True)
        return b

    def corners_m(self) -> np.ndarray:
        """(n_corners, 3) inner chessboard corners in the board frame, by id."""
        return np.asarray(self.cv_board().getChessboardCorners(), np.float64).reshape(-1, 3)

    def image(self, px_per_m: float) -> np.ndarray:
        """The board as a uint8 image, ``px_per_m`` pixels per metre, no
        margin: pixel (u, v) covers board points [u, u+1) / px_per_m."""
        w, h = self.size_m
        size = (int(round(w * px_per_m)), int(round(h * px_per_m)))
        return self.cv_board().generateImage(size, marginSize=0, borderBits=1)

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d) -> "BoardSpec":
        return BoardSpec(**dict(d or {}))

    def describe(self) -> str:
        w, h = self.size_m
        return (f"ChArUco {self.squares_x}x{self.squares_y} squares, square {self.square_m * 1000:.1f} mm, "
                f"marker {self.marker_m * 1000:.1f} mm, {self.dictionary} "
                f"({w * 1000:.0f} x {h * 1000:.0f} mm)")


@dataclass
class BoardView:
    """One image's board detection: corner ids (N,), image points (N, 2)
    (distorted pixels) and board points (N, 3)."""

    ids: np.ndarray
    image_pts: np.ndarray
    board_pts: np.ndarray
    name: str = ""

    @property
    def n(self) -> int:
        return len(self.ids)


def _detector(spec: BoardSpec) -> "cv2.aruco.CharucoDetector":
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    cp = cv2.aruco.CharucoParameters()
    return cv2.aruco.CharucoDetector(spec.cv_board(), cp, params)


def detect_board(image, spec: BoardSpec, name: str = "", min_corners: int = 6,
                 detector=None) -> BoardView | None:
    """Detect the board in one image (grey or BGR).  Returns None when fewer
    than ``min_corners`` ChArUco corners are found (or they are collinear)."""
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    det = detector or _detector(spec)
    cc, ci, _, _ = det.detectBoard(gray)
    if cc is None or ci is None:
        return None
    ids = np.asarray(ci).reshape(-1).astype(np.int64)
    if len(ids) < min_corners:
        return None
    board = det.getBoard()
    if board.checkCharucoCornersCollinear(ids.reshape(-1, 1).astype(np.int32)):
        return None
    obj, img = board.matchImagePoints(np.asarray(cc, np.float32), ids.reshape(-1, 1).astype(np.int32))
    if obj is None or len(obj) < min_corners:
        return None
    return BoardView(ids, np.asarray(img, np.float64).reshape(-1, 2),
                     np.asarray(obj, np.float64).reshape(-1, 3), name)
