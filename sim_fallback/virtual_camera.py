"""A simulated overhead camera: renders true floor poses into camera images
that carry ArUco markers, through a pinhole camera with lens distortion, blur,
noise and uneven lighting.  The images go into the same ArUco tracker as a
real camera's, so the fallback exercises the real vision path.

How the image is made (and why it is geometrically exact):

1. Every marker is a plane square whose true 3-D corners (floor position,
   yaw, height above the floor) are projected with the *ideal* pinhole camera
   (no distortion) onto a slightly larger "ideal canvas".  A plane maps to the
   pinhole image by a homography, so warping the marker bitmap with the
   perspective transform of its 4 projected corners is exact.  Warps are
   supersampled (``supersample`` x) inside a small ROI and area-averaged down,
   which anti-aliases the edges without shifting them.
2. Lens distortion is applied once per frame with ``cv2.remap`` through a map
   computed at construction: for every *distorted* output pixel the map holds
   the *undistorted* canvas pixel it sees (``cv2.undistortPoints`` with
   ``P=K``, iterated to convergence).  So an output pixel at
   ``cv2.projectPoints(X)`` shows the scene point X (tested).
3. Then Gaussian blur, lighting (gain, offset, linear gradient, vignetting)
   and Gaussian noise from a seeded RNG, clipped to uint8.

World: :mod:`hil.model` floor frame (metres, x right, y up, z up).  The
default camera looks straight down from the height at which the arena plus a
margin for the corner markers fills the image height.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from hil.model import BodyPose, Frame
from hil.limits import MARKER_DICTIONARY
from hil.sources.camera_model import (UNDISTORT_CRITERIA, CameraIntrinsics,
                                      FloorHomography, FloorMarker, MarkerMount)

__all__ = ["VirtualCamera", "ImageEffects", "FixedMarker", "FloorMarker", "BodyMarker",
           "default_corner_markers", "look_down_pose"]


# --------------------------------------------------------------- settings
@dataclass
class ImageEffects:
    """Image degradations, applied after distortion.

    Intensities are grey levels 0..255.  ``gradient`` is the change of the
    gain across the image (fraction per half image width / height), e.g.
    (0.15, -0.1).  ``vignetting`` is the gain loss at the image corners."""

    blur_sigma_px: float = 0.0
    noise_sigma: float = 0.0
    gain: float = 1.0
    offset: float = 0.0
    gradient: tuple[float, float] = (0.0, 0.0)
    vignetting: float = 0.0


FixedMarker = FloorMarker  # a marker fixed on the floor (arena corners)


@dataclass(frozen=True)
class BodyMarker:
    """A marker on the pushed object: id and mount in the object frame."""

    marker_id: int
    mount: MarkerMount
    side_m: float = 0.05


def default_corner_markers(arena_size=(2.0, 2.0), side_m=0.08, outside_m=0.06,
                           first_id: int = 0) -> list[FixedMarker]:
    """Four floor markers just outside the arena corners (ids first_id..+3,
    counter-clockwise from the bottom-left)."""
    w, h = arena_size
    dx, dy = w / 2 + outside_m, h / 2 + outside_m
    pos = [(-dx, -dy), (dx, -dy), (dx, dy), (-dx, dy)]
    return [FixedMarker(first_id + i, x, y, math.pi / 2, side_m) for i, (x, y) in enumerate(pos)]


def _rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def look_down_pose(height_m: float, tilt_x_deg=0.0, tilt_y_deg=0.0, roll_deg=0.0,
                   target_xy=(0.0, 0.0)):
    """Camera pose (rvec, tvec; world -> camera) for a camera above the floor
    looking down, image x along world +x and image up along world +y, tilted
    by small angles about the camera's own x / y axes and rolled about its
    optical axis.  The optical axis goes through ``target_xy`` and the optical
    centre is at ``height_m`` above the floor."""
    R_down = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # camera axes in world
    R_wc = R_down @ _rot_x(math.radians(tilt_x_deg)) @ _rot_y(math.radians(tilt_y_deg)) \
        @ _rot_z(math.radians(roll_deg))
    axis = R_wc[:, 2]
    if axis[2] >= -1e-6:
        raise ValueError("camera must look down at the floor")
    C = np.array([target_xy[0], target_xy[1], 0.0]) - axis * (height_m / -axis[2])
    R = R_wc.T  # world -> camera
    t = -R @ C
    rvec, _ = cv2.Rodrigues(R)
    return rvec.ravel(), t


# ----------------------------------------------------------------- camera
class VirtualCamera:
    """Render floor poses into camera images with ArUco markers.

    Parameters
    ----------
    arena_size : (width, height) of the arena in metres.
    image_size : (width, height) in pixels.
    K : 3x3 camera matrix; default from ``hfov_deg`` (70 deg, f ~ 1371 px at 1920).
    dist : OpenCV distortion (k1, k2, p1, p2, k3).
    height_m : camera optical-centre height; default fits the arena plus
        ``view_margin_m`` into the image height.
    tilt_deg : (about camera x, about camera y) tilt; roll_deg about the axis.
    robot_ids : robot name -> marker id.
    robot_mounts : robot name -> true :class:`MarkerMount` (hidden offsets the
        calibration has to find); default: centred, aligned, on the robot top.
    robot_marker_side_m, robot_radius_m, robot_height_m : robot geometry.
    object_name, object_outline, object_markers, object_height_m : the pushed
        object (outline in its own frame, (N, 2)).
    corner_markers : fixed floor markers; default 4 outside the arena corners.
    effects : :class:`ImageEffects`.
    supersample : anti-aliasing factor for the marker / shape warps.
    seed : RNG seed for the noise.
    """

    # reflectances (0..1) of the things in the scene
    FLOOR = 0.55
    WALL = 0.25
    BLACK = 0.06
    WHITE = 0.92
    ROBOT_SIDE = 0.22
    ROBOT_TOP = 0.35
    OBJECT_TOP = 0.72
    OBJECT_SIDE = 0.45

    def __init__(self, arena_size=(2.0, 2.0), image_size=(1920, 1080), K=None, dist=None,
                 hfov_deg: float = 70.0, height_m: float | None = None,
                 view_margin_m: float = 0.16, tilt_deg=(0.0, 0.0), roll_deg: float = 0.0,
                 dictionary: int = getattr(cv2.aruco, MARKER_DICTIONARY),
                 robot_ids: dict[str, int] | None = None,
                 robot_mounts: dict[str, MarkerMount] | None = None,
                 robot_marker_side_m: float = 0.045, robot_radius_m: float = 0.035,
                 robot_height_m: float = 0.05,
                 object_name: str = "object", object_outline=None,
                 object_markers: list[BodyMarker] | None = None,
                 object_height_m: float = 0.05,
                 corner_markers: list[FixedMarker] | None = None,
                 marker_margin_cells: float = 1.0,
                 effects: ImageEffects | None = None, supersample: int = 4, seed: int = 0):
        self.arena_size = (float(arena_size[0]), float(arena_size[1]))
        w, h = int(image_size[0]), int(image_size[1])
        self.image_size = (w, h)
        if K is None:
            base = CameraIntrinsics.from_fov((w, h), hfov_deg)
            K = base.K
        self.K = np.asarray(K, float).reshape(3, 3)
        self.dist = np.zeros(5) if dist is None else np.asarray(dist, float).ravel()
        if height_m is None:
            half_view = self.arena_size[1] / 2 + view_margin_m
            height_m = self.K[1, 1] * half_view / (h / 2.0)
        self.height_m = float(height_m)
        self.rvec, self.tvec = look_down_pose(self.height_m, tilt_deg[0], tilt_deg[1], roll_deg)
        self.R, _ = cv2.Rodrigues(self.rvec)

        self.dictionary = cv2.aruco.getPredefinedDictionary(dictionary)
        self.robot_ids = dict(robot_ids or {})
        self.robot_mounts = dict(robot_mounts or {})
        self.robot_marker_side_m = float(robot_marker_side_m)
        self.robot_radius_m = float(robot_radius_m)
        self.robot_height_m = float(robot_height_m)
        self.object_name = object_name
        self.object_outline = None if object_outline is None else np.asarray(object_outline, float)
        self.object_markers = list(object_markers or [])
        self.object_height_m = float(object_height_m)
        self.corner_markers = (default_corner_markers(self.arena_size)
                               if corner_markers is None else list(corner_markers))
        self.marker_margin_cells = float(marker_margin_cells)
        self.effects = effects or ImageEffects()
        self.supersample = max(1, int(supersample))
        self.rng = np.random.default_rng(seed)
        self._bitmaps: dict[int, np.ndarray] = {}
        self._build_distortion_map()
        self._lighting = None

    # ------------------------------------------------------------ truth
    @property
    def intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics(self.K.copy(), self.dist.copy(), self.image_size)

    @property
    def camera_position_m(self) -> np.ndarray:
        return (-self.R.T @ self.tvec).ravel()

    def floor_homography(self) -> FloorHomography:
        """Ground truth: undistorted pixels -> floor metres, with the camera position."""
        return FloorHomography.from_camera_pose(self.K, self.rvec, self.tvec)

    def project(self, pts3d) -> np.ndarray:
        """World points (N, 3) -> distorted image pixels (N, 2) (cv2.projectPoints)."""
        p = np.asarray(pts3d, float).reshape(-1, 1, 3)
        out, _ = cv2.projectPoints(p, self.rvec, self.tvec, self.K, self.dist)
        return out.reshape(-1, 2)

    def project_ideal(self, pts3d) -> np.ndarray:
        """World points (N, 3) -> undistorted pixels (N, 2)."""
        p = np.asarray(pts3d, float).reshape(-1, 3)
        c = p @ self.R.T + self.tvec.reshape(1, 3)
        uv = c @ self.K.T
        return uv[:, :2] / uv[:, 2:3]

    def mount_of(self, robot: str) -> MarkerMount:
        m = self.robot_mounts.get(robot)
        if m is None:
            return MarkerMount(height_m=self.robot_height_m)
        return m

    def marker_corners_world(self, bodies) -> dict[int, np.ndarray]:
        """True 3-D corners (4, 3), ArUco order, of every marker in the scene."""
        bodies = bodies.bodies if isinstance(bodies, Frame) else bodies
        out: dict[int, np.ndarray] = {}
        for fm in self.corner_markers:
            out[fm.marker_id] = self._fixed_corners(fm, 1.0)
        for name, mid in self.robot_ids.items():
            pose = bodies.get(name)
            if pose is None or not pose.valid:
                continue
            out[mid] = self._body_marker_corners(pose, self.mount_of(name),
                                                 self.robot_marker_side_m, 1.0)
        opose = bodies.get(self.object_name)
        if opose is not None and opose.valid:
            for bm in self.object_markers:
                out[bm.marker_id] = self._body_marker_corners(opose, bm.mount, bm.side_m, 1.0)
        return out


    # --------------------------------------------------------- geometry
    @staticmethod
    def _fixed_corners(fm: FloorMarker, scale):
        return np.c_[fm.corners(scale), np.full(4, fm.height_m)]

    def _body_marker_corners(self, pose: BodyPose, mount: MarkerMount, side, scale):
        loc = mount.corners_in_body(side * scale)
        c, s = math.cos(pose.yaw), math.sin(pose.yaw)
        xy = loc @ np.array([[c, s], [-s, c]]) + [pose.x, pose.y]
        return np.c_[xy, np.full(4, mount.height_m)]

    # ---------------------------------------------------- distortion map
    def _build_distortion_map(self):
        w, h = self.image_size
        uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        pts = np.stack([uu.ravel(), vv.ravel()], axis=1)
        if np.any(self.dist != 0):
            und = cv2.undistortPoints(pts.reshape(-1, 1, 2), self.K, self.dist, P=self.K,
                                      criteria=UNDISTORT_CRITERIA).reshape(-1, 2)
        else:
            und = pts
        lo = np.floor(und.min(axis=0)) - 8
        hi = np.ceil(und.max(axis=0)) + 8
        self._canvas_origin = lo  # canvas pixel = undistorted pixel - origin
        self._canvas_size = (int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1)
        self._map_x = (und[:, 0] - lo[0]).reshape(h, w).astype(np.float32)
        self._map_y = (und[:, 1] - lo[1]).reshape(h, w).astype(np.float32)
        self._identity_map = not np.any(self.dist != 0)

    def distortion_map_error_px(self) -> float:
        """Max error of the distortion map: re-distort the map's undistorted
        points with cv2.projectPoints and compare to the output pixel grid."""
        w, h = self.image_size
        und = np.c_[self._map_x.ravel() + self._canvas_origin[0],
                    self._map_y.ravel() + self._canvas_origin[1]].astype(np.float64)
        back = self.intrinsics.distort_points(und)
        uu, vv = np.meshgrid(np.arange(w), np.arange(h))
        return float(np.max(np.hypot(back[:, 0] - uu.ravel(), back[:, 1] - vv.ravel())))

    # ---------------------------------------------------------- drawing
    def _to_canvas(self, pts3d):
        return self.project_ideal(pts3d) - self._canvas_origin

    def _roi(self, pts, pad=3):
        cw, ch = self._canvas_size
        x0 = max(int(math.floor(pts[:, 0].min())) - pad, 0)
        y0 = max(int(math.floor(pts[:, 1].min())) - pad, 0)
        x1 = min(int(math.ceil(pts[:, 0].max())) + pad, cw)
        y1 = min(int(math.ceil(pts[:, 1].max())) + pad, ch)
        if x1 <= x0 or y1 <= y0:
            return None
        return x0, y0, x1, y1

    def _composite(self, canvas, roi, value_ss, alpha_ss):
        x0, y0, x1, y1 = roi
        size = (x1 - x0, y1 - y0)
        a = cv2.resize(alpha_ss, size, interpolation=cv2.INTER_AREA)
        if np.isscalar(value_ss):
            v = value_ss
        else:
            v = cv2.resize(value_ss, size, interpolation=cv2.INTER_AREA)
            v = v / np.maximum(a, 1e-6)  # un-premultiply
        sub = canvas[y0:y1, x0:x1]
        sub *= (1.0 - a)
        sub += a * v

    def _fill_polygon(self, canvas, pts, value):
        roi = self._roi(pts)
        if roi is None:
            return
        s = self.supersample
        x0, y0, x1, y1 = roi
        mask = np.zeros(((y1 - y0) * s, (x1 - x0) * s), np.uint8)
        # supersampled pixel centre j <-> canvas coordinate (j + 0.5) / s - 0.5
        q = (s * (pts - [x0, y0] + 0.5) - 0.5) * 256.0
        cv2.fillPoly(mask, [np.round(q).astype(np.int32).reshape(-1, 1, 2)], 255,
                     lineType=cv2.LINE_8, shift=8)
        self._composite(canvas, roi, float(value), mask.astype(np.float32) / 255.0)

    def _bitmap(self, marker_id):
        bm = self._bitmaps.get(marker_id)
        if bm is None:
            cells = self.dictionary.markerSize + 2
            px = 16
            img = self.dictionary.generateImageMarker(marker_id, cells * px)
            pad = int(round(self.marker_margin_cells * px))
            img = cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
            bm = np.where(img > 127, self.WHITE, self.BLACK).astype(np.float32)
            self._bitmaps[marker_id] = bm
        return bm

    def _card_scale(self):
        cells = self.dictionary.markerSize + 2
        return (cells + 2 * self.marker_margin_cells) / cells

    def _draw_marker(self, canvas, corners3d_card, marker_id):
        """Warp the marker bitmap (with its white margin) onto the canvas;
        ``corners3d_card`` are the card's 4 corners (TL, TR, BR, BL)."""
        dst = self._to_canvas(corners3d_card)
        roi = self._roi(dst)
        if roi is None:
            return
        s = self.supersample
        x0, y0, x1, y1 = roi
        bm = self._bitmap(marker_id)
        n = bm.shape[0]
        src = np.array([[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]],
                       np.float32)
        dst_ss = (s * (dst - [x0, y0] + 0.5) - 0.5).astype(np.float32)
        M = cv2.getPerspectiveTransform(src, dst_ss)
        size = ((x1 - x0) * s, (y1 - y0) * s)
        val = cv2.warpPerspective(bm, M, size, flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        alpha = cv2.warpPerspective(np.ones_like(bm), M, size, flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        self._composite(canvas, roi, val, alpha)

    def _draw_prism(self, canvas, outline_world, z_top, top_value, side_value):
        """A vertical prism (robot body, object) seen from the camera: the hull
        of its bottom and top outlines in side shade, then the top face."""
        n = len(outline_world)
        bottom = self._to_canvas(np.c_[outline_world, np.zeros(n)])
        top = self._to_canvas(np.c_[outline_world, np.full(n, z_top)])
        hull = cv2.convexHull(np.r_[bottom, top].astype(np.float32)).reshape(-1, 2)
        self._fill_polygon(canvas, hull.astype(np.float64), side_value)
        self._fill_polygon(canvas, top, top_value)

    # ----------------------------------------------------------- render
    def render_ideal(self, bodies, object_outline=None) -> np.ndarray:
        """The undistorted, noise-free canvas (float32, 0..1 reflectance),
        covering every distorted pixel; canvas pixel = undistorted pixel - origin."""
        bodies = bodies.bodies if isinstance(bodies, Frame) else bodies
        outline = self.object_outline if object_outline is None else np.asarray(object_outline, float)
        cw, ch = self._canvas_size
        canvas = np.full((ch, cw), self.FLOOR, np.float32)
        # arena walls: a dark band along the border on the floor
        aw, ah = self.arena_size
        t = 0.012
        for (xa, ya, xb, yb) in [(-aw / 2 - t, -ah / 2 - t, aw / 2 + t, -ah / 2),
                                 (-aw / 2 - t, ah / 2, aw / 2 + t, ah / 2 + t),
                                 (-aw / 2 - t, -ah / 2, -aw / 2, ah / 2),
                                 (aw / 2, -ah / 2, aw / 2 + t, ah / 2)]:
            rect = np.array([[xa, ya, 0], [xb, ya, 0], [xb, yb, 0], [xa, yb, 0]])
            self._fill_polygon(canvas, self._to_canvas(rect), self.WALL)
        for fm in self.corner_markers:
            self._draw_marker(canvas, self._fixed_corners(fm, self._card_scale()), fm.marker_id)
        # the object
        opose = bodies.get(self.object_name)
        if opose is not None and opose.valid and outline is not None:
            c, s = math.cos(opose.yaw), math.sin(opose.yaw)
            ow = outline @ np.array([[c, s], [-s, c]]) + [opose.x, opose.y]
            self._draw_prism(canvas, ow, self.object_height_m, self.OBJECT_TOP, self.OBJECT_SIDE)
        if opose is not None and opose.valid:
            for bm in self.object_markers:
                corners = self._body_marker_corners(opose, bm.mount, bm.side_m, self._card_scale())
                self._draw_marker(canvas, corners, bm.marker_id)
        # robots
        ang = np.linspace(0, 2 * np.pi, 48, endpoint=False)
        circle = np.c_[np.cos(ang), np.sin(ang)] * self.robot_radius_m
        for name, mid in self.robot_ids.items():
            pose = bodies.get(name)
            if pose is None or not pose.valid:
                continue
            self._draw_prism(canvas, circle + [pose.x, pose.y], self.robot_height_m,
                             self.ROBOT_TOP, self.ROBOT_SIDE)
            corners = self._body_marker_corners(pose, self.mount_of(name),
                                                self.robot_marker_side_m, self._card_scale())
            self._draw_marker(canvas, corners, mid)
        return canvas

    NOISE_POOL = 4
    NOISE_PAD = 61

    def _noise(self, shape) -> np.ndarray:
        """Unit Gaussian sensor noise for one frame: a random window of one of a
        few pre-drawn, padded noise fields (seeded).  Drawing 2 M normals per
        frame cost more than the rest of the render; a window at a random offset
        of a random pool field is as good for tracking tests."""
        h, w = shape
        pool = getattr(self, "_noise_pool", None)
        if pool is None or pool[0].shape != (h + self.NOISE_PAD, w + self.NOISE_PAD):
            pool = [self.rng.standard_normal((h + self.NOISE_PAD, w + self.NOISE_PAD), dtype=np.float32)
                    for _ in range(self.NOISE_POOL)]
            self._noise_pool = pool
        k, oy, ox = (int(v) for v in self.rng.integers(0, [self.NOISE_POOL, self.NOISE_PAD, self.NOISE_PAD]))
        return pool[k][oy:oy + h, ox:ox + w]

    def _lighting_field(self):
        if self._lighting is None:
            e = self.effects
            w, h = self.image_size
            xn = (np.arange(w, dtype=np.float32) - (w - 1) / 2) / ((w - 1) / 2)
            yn = (np.arange(h, dtype=np.float32) - (h - 1) / 2) / ((h - 1) / 2)
            X, Y = np.meshgrid(xn, yn)
            g = e.gain * (1.0 + e.gradient[0] * X + e.gradient[1] * Y)
            if e.vignetting:
                r2 = (X ** 2 + (Y * h / w) ** 2) / (1 + (h / w) ** 2)
                g = g * (1.0 - e.vignetting * r2)
            self._lighting = (255.0 * g).astype(np.float32)
        return self._lighting

    def render(self, bodies, color: bool = False, object_outline=None) -> np.ndarray:
        """Render the camera image (uint8, grey (H, W), or BGR with color=True)
        of the true floor poses ``bodies`` (name -> BodyPose, or a Frame).
        Robots are the bodies named in ``robot_ids``; the body named
        ``object_name`` is the pushed object, drawn with ``object_outline``
        ((N, 2) in its own frame; default: the constructor's); other names and
        invalid poses are not drawn."""
        out = self.expose(self.render_ideal(bodies, object_outline))
        if color:
            out = cv2.cvtColor(out, cv2.COLOR_GRAY2BGR)
        return out

    def expose(self, canvas: np.ndarray) -> np.ndarray:
        """An undistorted ideal canvas (see :meth:`render_ideal`) through the
        lens distortion, blur, lighting and sensor noise: the uint8 grey image.
        Other renderers (e.g. a calibration board) use it too."""
        if self._identity_map:
            ox, oy = int(-self._canvas_origin[0]), int(-self._canvas_origin[1])
            w, h = self.image_size
            img = canvas[oy:oy + h, ox:ox + w].copy()
        else:
            img = cv2.remap(canvas, self._map_x, self._map_y, interpolation=cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REPLICATE)
        e = self.effects
        if e.blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), e.blur_sigma_px)
        img = img * self._lighting_field()
        if e.offset:
            img += e.offset
        if e.noise_sigma > 0:
            img += self._noise(img.shape) * e.noise_sigma
        return np.clip(img + 0.5, 0, 255).astype(np.uint8)
