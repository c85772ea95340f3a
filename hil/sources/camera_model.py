"""Camera model data types shared by the ArUco tracker, the virtual camera and
the calibration work: intrinsics + lens distortion, the floor homography, and
how a marker is mounted on a body.

Conventions
-----------
* Pixels follow OpenCV: (u, v) = (column, row), pixel centres at integers,
  v grows downwards.
* "Undistorted pixels" are the ideal pinhole pixels of the same camera matrix
  K, i.e. what ``cv2.undistortPoints(pts, K, dist, P=K)`` returns.
* The floor frame is the arena frame of :mod:`hil.model`: metres, origin at
  the arena centre, x right, y up, z up out of the floor (right handed).
* ``FloorHomography.H`` maps undistorted pixels -> floor metres (z = 0).
  Points at a height h above the floor (marker tops) are corrected with the
  camera's optical centre, which the homography carries when it is known.

Files are written with ``cv2.FileStorage`` (YAML, or JSON when the path ends
in ``.json``), so OpenCV tools and C++ code can read them too.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

__all__ = [
    "CameraIntrinsics",
    "FloorHomography",
    "MarkerMount",
    "FloorMarker",
    "camera_pose_from_homography",
    "UNDISTORT_CRITERIA",
]

# cv2.undistortPoints runs a fixed 5 iterations by default, which leaves a
# visible error towards the image corners with k1 ~ -0.2.  Iterate to converge.
UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-6)


def _as_points(pts) -> np.ndarray:
    return np.asarray(pts, dtype=np.float64).reshape(-1, 2)


# ----------------------------------------------------------------- file I/O
def _open_storage(path, mode):
    fs = cv2.FileStorage(str(path), mode)
    if not fs.isOpened():
        raise OSError(f"cannot open {path} for {'writing' if mode == cv2.FILE_STORAGE_WRITE else 'reading'}")
    return fs


def _node_array(node) -> np.ndarray | None:
    """An opencv-matrix, a plain sequence, or a ROS-style {rows, cols, data} map."""
    if node.isMap() and not node.getNode("data").empty():
        data = node.getNode("data")
        vals = np.array([data.at(i).real() for i in range(data.size())], dtype=np.float64)
        rows, cols = node.getNode("rows"), node.getNode("cols")
        if not rows.empty() and not cols.empty() and int(rows.real()) * int(cols.real()) == vals.size:
            vals = vals.reshape(int(rows.real()), int(cols.real()))
        return vals
    m = node.mat()
    if m is None and node.isSeq():  # a plain sequence rather than an opencv-matrix
        m = np.array([node.at(i).real() for i in range(node.size())])
    return None if m is None else np.asarray(m, dtype=np.float64)


def _read_mat(fs, key, required=True, aliases=()):
    for k in (key, *aliases):
        node = fs.getNode(k)
        if not node.empty():
            m = _node_array(node)
            if m is None:
                raise KeyError(f"{k!r} in camera file is not a matrix or a list of numbers")
            return m
    if required:
        raise KeyError(f"{key!r} missing in camera file")
    return None


def _read_real(fs, key, default=None):
    node = fs.getNode(key)
    return default if node.empty() else node.real()


# names OpenCV's samples and tools (and ROS camera_info files) use
_K_ALIASES = ("cameraMatrix", "camera_matrix_K", "K", "intrinsic_matrix")
_DIST_ALIASES = ("dist_coeffs", "distCoeffs", "distortion_coeffs", "distortion", "D")


def _read_size(fs):
    """(width, height) from image_width/image_height, cameraResolution or
    image_size / imageSize; None when the file does not say."""
    w, h = _read_real(fs, "image_width"), _read_real(fs, "image_height")
    if w is not None and h is not None:
        return int(w), int(h)
    for k in ("cameraResolution", "image_size", "imageSize", "resolution"):
        node = fs.getNode(k)
        if not node.empty():
            a = _node_array(node)
            if a is not None and a.size == 2:
                return int(a.ravel()[0]), int(a.ravel()[1])
    return None


# --------------------------------------------------------------- intrinsics
@dataclass
class CameraIntrinsics:
    """Pinhole camera matrix K (3x3), OpenCV distortion coefficients
    (k1, k2, p1, p2[, k3, ...]) and the image size (width, height) in pixels."""

    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    size: tuple[int, int] = (1920, 1080)

    size_from_file = True  # False: :meth:`load` estimated the size from the principal point

    def __post_init__(self):
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.dist = np.asarray(self.dist, dtype=np.float64).ravel()
        self.size = (int(self.size[0]), int(self.size[1]))

    @staticmethod
    def from_fov(size=(1920, 1080), hfov_deg: float = 70.0, dist=None) -> "CameraIntrinsics":
        w, h = size
        f = (w / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        K = np.array([[f, 0, (w - 1) / 2.0], [0, f, (h - 1) / 2.0], [0, 0, 1.0]])
        return CameraIntrinsics(K, np.zeros(5) if dist is None else dist, size)

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0))

    def undistort_points(self, pts) -> np.ndarray:
        """Distorted pixels (N, 2) -> undistorted pixels of the same K (N, 2)."""
        p = _as_points(pts)
        if len(p) == 0 or not self.has_distortion:
            return p.copy()
        out = cv2.undistortPoints(p.reshape(-1, 1, 2), self.K, self.dist, P=self.K,
                                  criteria=UNDISTORT_CRITERIA)
        return out.reshape(-1, 2)

    def distort_points(self, pts) -> np.ndarray:
        """Undistorted pixels (N, 2) -> distorted pixels (the inverse of
        :meth:`undistort_points`), via projectPoints of the normalised rays."""
        p = _as_points(pts)
        if len(p) == 0 or not self.has_distortion:
            return p.copy()
        Kinv = np.linalg.inv(self.K)
        rays = (np.c_[p, np.ones(len(p))] @ Kinv.T)
        out, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                                   self.K, self.dist)
        return out.reshape(-1, 2)

    def project(self, pts3d, rvec, tvec) -> np.ndarray:
        """World points (N, 3) -> distorted pixels (N, 2) for a camera pose
        (rvec, tvec: world -> camera, as OpenCV)."""
        p = np.asarray(pts3d, dtype=np.float64).reshape(-1, 1, 3)
        out, _ = cv2.projectPoints(p, np.asarray(rvec, float), np.asarray(tvec, float),
                                   self.K, self.dist)
        return out.reshape(-1, 2)

    # ---- files
    def save(self, path) -> None:
        fs = _open_storage(path, cv2.FILE_STORAGE_WRITE)
        try:
            fs.write("image_width", int(self.size[0]))
            fs.write("image_height", int(self.size[1]))
            fs.write("camera_matrix", self.K)
            fs.write("distortion_coefficients", self.dist.reshape(1, -1))
        finally:
            fs.release()

    @staticmethod
    def load(path) -> "CameraIntrinsics":
        """Read an intrinsics file: ours, or a standard OpenCV calibration file
        (YAML or XML, as OpenCV's calibration tutorials and tools write it:
        ``camera_matrix`` / ``cameraMatrix``, ``distortion_coefficients`` /
        ``dist_coeffs``; ROS camera_info ``{rows, cols, data}`` maps too).
        Without an image size in the file (``image_width`` / ``image_height``,
        ``cameraResolution``) the size is taken from the principal point
        (``2 cx + 1``, ``2 cy + 1``) and :attr:`size_from_file` is False."""
        fs = _open_storage(path, cv2.FILE_STORAGE_READ)
        try:
            K = _read_mat(fs, "camera_matrix", aliases=_K_ALIASES)
            dist = _read_mat(fs, "distortion_coefficients", required=False, aliases=_DIST_ALIASES)
            size = _read_size(fs)
        finally:
            fs.release()
        if K.size != 9:
            raise ValueError(f"{path}: camera_matrix has {K.size} values, not 3 x 3")
        K = K.reshape(3, 3)
        if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0 and K[2, 2] == 1.0):
            raise ValueError(f"{path}: camera_matrix is not a camera matrix (fx, fy > 0, last row 0 0 1)")
        dist = np.zeros(5) if dist is None else dist.ravel()
        if dist.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(dist)):
            raise ValueError(f"{path}: distortion_coefficients must be 4, 5, 8, 12 or 14 finite numbers")
        estimated = size is None
        if estimated:
            size = (int(round(2 * K[0, 2] + 1)), int(round(2 * K[1, 2] + 1)))
        out = CameraIntrinsics(K, dist, size)
        out.size_from_file = not estimated
        return out


# ------------------------------------------------------------------- poses
def camera_pose_from_homography(H_floor_from_img, K):
    """Decompose a floor homography into the camera pose.

    ``H_floor_from_img`` maps undistorted pixels -> floor metres.  Returns
    (R, t, C): R, t map floor points to camera coordinates (as OpenCV's
    rvec/tvec), C is the camera's optical centre in floor coordinates
    (C[2] > 0 is the height above the floor)."""
    G = np.linalg.inv(np.asarray(H_floor_from_img, float))  # floor -> image
    M = np.linalg.inv(np.asarray(K, float)) @ G
    lam = 2.0 / (np.linalg.norm(M[:, 0]) + np.linalg.norm(M[:, 1]))
    M = M * lam
    if M[2, 2] < 0:  # the floor origin must be in front of the camera
        M = -M
    r1, r2, t = M[:, 0], M[:, 1], M[:, 2]
    R = np.c_[r1, r2, np.cross(r1, r2)]
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = U @ np.diag([1, 1, -1]) @ Vt
    C = -R.T @ t
    return R, t, C


# -------------------------------------------------------------- homography
@dataclass
class FloorHomography:
    """Undistorted image pixels -> floor metres.

    ``camera_position_m`` (x, y, z) is the optical centre in the floor frame;
    it is what corrects a point seen at height h (a marker top) back to its
    floor position.  ``rms_m`` is the fit residual on the calibration points.
    """

    H: np.ndarray
    camera_position_m: np.ndarray | None = None
    rms_m: float | None = None

    def __post_init__(self):
        self.H = np.asarray(self.H, dtype=np.float64).reshape(3, 3)
        if abs(self.H[2, 2]) > 1e-12:
            self.H = self.H / self.H[2, 2]
        if self.camera_position_m is not None:
            self.camera_position_m = np.asarray(self.camera_position_m, float).ravel()[:3]
        d = np.linalg.det(self.H)
        if not np.isfinite(d) or abs(d) < 1e-18:
            raise ValueError(f"degenerate floor homography (det {d:.3g})")

    # ---- construction
    @staticmethod
    def from_correspondences(img_pts, floor_pts, K=None, ransac_px: float | None = None
                             ) -> "FloorHomography":
        """Fit from >= 4 undistorted pixels and their floor positions (metres).
        With K, the camera position is recovered too (for height correction)."""
        src = _as_points(img_pts)
        dst = _as_points(floor_pts)
        if len(src) < 4 or len(src) != len(dst):
            raise ValueError(f"need >= 4 matching points, got {len(src)} and {len(dst)}")
        if ransac_px:
            # RANSAC threshold is in destination units: convert pixels -> metres roughly
            H0, _ = cv2.findHomography(src, dst, 0)
            scale = math.sqrt(abs(np.linalg.det(H0[:2, :2]))) if H0 is not None else 1e-3
            H, mask = cv2.findHomography(src, dst, cv2.RANSAC, ransac_px * scale)
            if mask is not None and mask.sum() >= 4:
                keep = mask.ravel().astype(bool)
                H, _ = cv2.findHomography(src[keep], dst[keep], 0)
        else:
            H, _ = cv2.findHomography(src, dst, 0)
        if H is None:
            raise ValueError("findHomography failed (degenerate points?)")
        res = cv2.perspectiveTransform(src.reshape(-1, 1, 2), H).reshape(-1, 2) - dst
        rms = float(np.sqrt(np.mean(np.sum(res ** 2, axis=1))))
        C = None
        if K is not None:
            _, _, C = camera_pose_from_homography(H, K)
        return FloorHomography(H, C, rms)

    @staticmethod
    def from_camera_pose(K, rvec, tvec) -> "FloorHomography":
        """Exact homography of the z = 0 plane for a known camera pose."""
        R, _ = cv2.Rodrigues(np.asarray(rvec, float).reshape(3))
        t = np.asarray(tvec, float).reshape(3)
        G = np.asarray(K, float) @ np.c_[R[:, 0], R[:, 1], t]  # floor -> image
        return FloorHomography(np.linalg.inv(G), -R.T @ t, 0.0)

    # ---- use
    @property
    def camera_height_m(self) -> float | None:
        return None if self.camera_position_m is None else float(self.camera_position_m[2])

    def image_to_floor(self, pts, height_m=0.0) -> np.ndarray:
        """Undistorted pixels (N, 2) of points at ``height_m`` above the floor
        -> their floor positions (N, 2).  ``height_m`` may be per point."""
        p = _as_points(pts)
        if len(p) == 0:
            return p.copy()
        q = cv2.perspectiveTransform(p.reshape(-1, 1, 2), self.H).reshape(-1, 2)
        h = np.broadcast_to(np.asarray(height_m, float), (len(q),))
        if np.any(h != 0):
            if self.camera_position_m is None:
                raise ValueError("height correction needs the camera position "
                                 "(build the homography with K)")
            C = self.camera_position_m
            # the ray from C through the marker point hits the floor at q:
            # marker = C + (q - C) * (Cz - h) / Cz
            q = C[:2] + (q - C[:2]) * ((C[2] - h) / C[2])[:, None]
        return q

    def floor_to_image(self, pts, height_m=0.0) -> np.ndarray:
        """Floor positions (N, 2) at ``height_m`` -> undistorted pixels (N, 2)."""
        q = _as_points(pts)
        if len(q) == 0:
            return q.copy()
        h = np.broadcast_to(np.asarray(height_m, float), (len(q),))
        if np.any(h != 0):
            if self.camera_position_m is None:
                raise ValueError("height correction needs the camera position")
            C = self.camera_position_m
            q = C[:2] + (q - C[:2]) * (C[2] / (C[2] - h))[:, None]
        Hinv = np.linalg.inv(self.H)
        return cv2.perspectiveTransform(q.reshape(-1, 1, 2), Hinv).reshape(-1, 2)

    def plane_homography(self, height_m: float) -> np.ndarray:
        """3x3 homography undistorted pixels -> floor (x, y) of points lying on
        the plane z = height_m (equivalent to image_to_floor(..., height_m))."""
        if height_m == 0:
            return self.H.copy()
        if self.camera_position_m is None:
            raise ValueError("plane homography needs the camera position")
        C = self.camera_position_m
        s = (C[2] - height_m) / C[2]
        A = np.array([[s, 0, (1 - s) * C[0]], [0, s, (1 - s) * C[1]], [0, 0, 1.0]])
        return A @ self.H

    # ---- files
    def save(self, path) -> None:
        fs = _open_storage(path, cv2.FILE_STORAGE_WRITE)
        try:
            fs.write("floor_homography", self.H)
            fs.write("units", "undistorted pixels -> floor metres")
            if self.camera_position_m is not None:
                fs.write("camera_position_m", self.camera_position_m.reshape(3, 1))
            if self.rms_m is not None:
                fs.write("rms_m", float(self.rms_m))
        finally:
            fs.release()

    @staticmethod
    def load(path) -> "FloorHomography":
        fs = _open_storage(path, cv2.FILE_STORAGE_READ)
        try:
            H = _read_mat(fs, "floor_homography")
            C = _read_mat(fs, "camera_position_m", required=False)
            rms = _read_real(fs, "rms_m")
        finally:
            fs.release()
        return FloorHomography(H, None if C is None else C.ravel(), rms)


# ------------------------------------------------------------ marker mount
@dataclass(frozen=True)
class MarkerMount:
    """Where a marker sits on its body, in the body frame (metres, radians).

    The marker's "up" edge direction (from its bottom edge to its top edge,
    as printed) is its heading.  A marker with zero mount lies centred on the
    body's origin (a robot's wheel axis centre) with its up edge pointing
    along the body's +x (forward).  ``heading_offset_rad`` is the marker's
    heading relative to the body's; ``height_m`` is the marker plane's height
    above the floor."""

    offset_x_m: float = 0.0
    offset_y_m: float = 0.0
    heading_offset_rad: float = 0.0
    height_m: float = 0.0

    def corners_in_body(self, side_m: float) -> np.ndarray:
        """The marker's 4 corners (ArUco order: top-left, top-right,
        bottom-right, bottom-left as printed) in the body frame, (4, 2)."""
        h = side_m / 2.0
        # marker frame: +x = up edge direction, +y = towards the left edge
        local = np.array([[h, h], [h, -h], [-h, -h], [-h, h]])
        c, s = math.cos(self.heading_offset_rad), math.sin(self.heading_offset_rad)
        R = np.array([[c, -s], [s, c]])
        return local @ R.T + np.array([self.offset_x_m, self.offset_y_m])


# ------------------------------------------------------------ floor marker
@dataclass(frozen=True)
class FloorMarker:
    """A marker fixed on the floor at a surveyed position (arena corners; these
    feed the floor homography): centre (x, y), yaw of its up edge (pi/2: up
    edge towards +y), side length, height of its plane (0 for floor tape)."""

    marker_id: int
    x: float
    y: float
    yaw: float = math.pi / 2
    side_m: float = 0.08
    height_m: float = 0.0

    def corners(self, scale: float = 1.0) -> np.ndarray:
        """Floor positions (4, 2) of the corners, ArUco order (TL, TR, BR, BL)."""
        m = MarkerMount(0.0, 0.0, self.yaw, self.height_m)
        return m.corners_in_body(self.side_m * scale) + np.array([self.x, self.y])
