"""ArUco pose source: camera images -> floor poses of robots and the object.

Pipeline per image (``ArucoTracker.process``):

1. ``cv2.aruco.ArucoDetector`` (OpenCV 5 API) on the grey image, inside the
   image region where the arena appears, with sub-pixel corner refinement
   (CORNER_REFINE_CONTOUR line fits; the larger floor markers get
   ``cv2.cornerSubPix`` during floor calibration).  Candidates it could not
   read are re-read in small crops (the rescue pass, :mod:`hil.sources.aruco_rescue`).
   ``ids`` may come back
   shaped (N,) (OpenCV 5) or (N, 1) (4.x): both are accepted.
2. Unregistered ids and ids seen twice in one image are dropped.
3. Corners are undistorted with the calibrated intrinsics
   (``cv2.undistortPoints(..., P=K)``, iterated to convergence).
4. The floor homography maps them to the floor; each corner is corrected for
   the marker's height above the floor using the camera's optical centre
   (a marker top at height h is seen where the ray through it meets z = 0).
5. Markers whose centre lies outside the arena (plus a margin) are dropped.
6. Each body's pose is the least-squares rigid fit of its markers' known
   corner layout (body frame, from the marker mount: offset from the wheel
   axis and heading offset, per-robot calibration applied) to the observed
   floor corners.  So heading comes from the marker's orientation ("up"
   edge), and an object with several markers uses all of them.
7. Registered bodies not seen are reported invalid (last pose, valid=False).

The processing time of every call is recorded (``last_latency_s``,
``latency_summary()``).

``VideoFrameSource`` (:mod:`hil.sources.aruco_video`, re-exported here) wraps a
``cv2.VideoCapture`` and feeds its images to a tracker.
"""
from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Iterable, Mapping

import cv2
import numpy as np

from hil.model import Arena, BodyPose, Frame
from hil.limits import MARKER_DICTIONARY
from hil.sources.aruco_rescue import (RescuePass, _has_cells_of_two_shades,  # noqa: F401
                                      fast_detector_parameters, normalise_ids,
                                      rescue_detector_parameters)
from hil.sources.camera_model import (CameraIntrinsics, FloorHomography, FloorMarker,
                                      MarkerMount)
from hil.sources.aruco_video import VideoFrameSource

__all__ = ["MarkerSpec", "MarkerRegistry", "ArucoTracker", "TrackResult", "Detection",
           "VideoFrameSource", "normalise_ids", "fast_detector_parameters",
           "rescue_detector_parameters", "aruco_dictionary", "DICTIONARY_NAMES",
           "tracker_from_lab_config"]

#: every predefined OpenCV ArUco / AprilTag dictionary, by name -> id
DICTIONARY_NAMES: dict[str, int] = {
    n: int(getattr(cv2.aruco, n)) for n in dir(cv2.aruco)
    if n.startswith("DICT_") and isinstance(getattr(cv2.aruco, n), int)}


def aruco_dictionary(dictionary) -> "cv2.aruco.Dictionary":
    """A predefined dictionary from its name (``"DICT_6X6_250"``, case-insensitive,
    the ``DICT_`` prefix optional), its OpenCV id, or a Dictionary (returned as is)."""
    if isinstance(dictionary, cv2.aruco.Dictionary):
        return dictionary
    if isinstance(dictionary, str):
        key = dictionary.strip().upper()
        key = key if key.startswith("DICT_") else "DICT_" + key
        ids = {n.upper(): i for n, i in DICTIONARY_NAMES.items()}
        if key not in ids:
            raise ValueError(f"unknown ArUco dictionary {dictionary!r}; predefined: "
                             + ", ".join(sorted(n for n in DICTIONARY_NAMES if n == n.upper())))
        dictionary = ids[key]
    return cv2.aruco.getPredefinedDictionary(int(dictionary))


# ----------------------------------------------------------------- registry
@dataclass(frozen=True)
class MarkerSpec:
    """A registered marker: which body carries it, its side, its mount on the
    body (offset, heading offset, height above the floor) and the body kind."""

    marker_id: int
    body: str
    side_m: float
    mount: MarkerMount
    kind: str = "robot"  # "robot" | "object"


class MarkerRegistry:
    """Marker id -> body (robot or object), plus the fixed floor markers."""

    def __init__(self):
        self.markers: dict[int, MarkerSpec] = {}
        self.floor_markers: dict[int, FloorMarker] = {}

    def _check_free(self, marker_id: int):
        if marker_id in self.markers or marker_id in self.floor_markers:
            raise ValueError(f"marker id {marker_id} registered twice")

    def add_robot(self, name: str, marker_id: int, side_m: float = 0.045,
                  height_m: float = 0.05, mount: MarkerMount | None = None) -> "MarkerRegistry":
        """A robot's top marker; ``mount`` is the nominal mount (default:
        centred on the wheel axis, aligned, at ``height_m``); per-robot
        calibration given to the tracker overrides offset and heading."""
        self._check_free(int(marker_id))
        m = mount if mount is not None else MarkerMount(height_m=height_m)
        self.markers[int(marker_id)] = MarkerSpec(int(marker_id), name, float(side_m), m, "robot")
        return self

    def add_object(self, name: str, markers: Iterable[tuple[int, MarkerMount]],
                   side_m: float = 0.05) -> "MarkerRegistry":
        """The pushed object's markers: (id, mount in the object frame)."""
        for mid, mount in markers:
            self._check_free(int(mid))
            self.markers[int(mid)] = MarkerSpec(int(mid), name, float(side_m), mount, "object")
        return self

    def add_floor_marker(self, marker: FloorMarker) -> "MarkerRegistry":
        self._check_free(int(marker.marker_id))
        self.floor_markers[int(marker.marker_id)] = marker
        return self

    @property
    def bodies(self) -> list[str]:
        seen: dict[str, None] = {}
        for s in self.markers.values():
            seen.setdefault(s.body, None)
        return list(seen)

    @property
    def robots(self) -> list[str]:
        return [b for b in self.bodies
                if any(s.body == b and s.kind == "robot" for s in self.markers.values())]

    # ---- plain config (YAML / JSON friendly)
    def to_config(self) -> dict:
        def mount(m):
            return {"offset_x_m": m.offset_x_m, "offset_y_m": m.offset_y_m,
                    "heading_offset_rad": m.heading_offset_rad, "height_m": m.height_m}
        return {
            "markers": [{"id": s.marker_id, "body": s.body, "kind": s.kind, "side_m": s.side_m,
                         "mount": mount(s.mount)} for s in self.markers.values()],
            "floor_markers": [{"id": f.marker_id, "x": f.x, "y": f.y, "yaw": f.yaw,
                               "side_m": f.side_m, "height_m": f.height_m}
                              for f in self.floor_markers.values()],
        }

    @staticmethod
    def from_config(cfg: Mapping) -> "MarkerRegistry":
        reg = MarkerRegistry()
        for m in cfg.get("markers", []):
            mount = MarkerMount(**m.get("mount", {}))
            spec = MarkerSpec(int(m["id"]), str(m["body"]), float(m.get("side_m", 0.045)),
                              mount, str(m.get("kind", "robot")))
            reg._check_free(spec.marker_id)
            reg.markers[spec.marker_id] = spec
        for f in cfg.get("floor_markers", []):
            reg.add_floor_marker(FloorMarker(int(f["id"]), float(f["x"]), float(f["y"]),
                                             float(f.get("yaw", math.pi / 2)),
                                             float(f.get("side_m", 0.08)),
                                             float(f.get("height_m", 0.0))))
        return reg


# ------------------------------------------------------------------ results
@dataclass
class Detection:
    """One accepted marker: distorted and undistorted image corners (4, 2),
    floor corners corrected for height (4, 2)."""

    marker_id: int
    body: str
    corners_px: np.ndarray
    corners_undist_px: np.ndarray
    corners_floor_m: np.ndarray


@dataclass
class TrackResult:
    frame: Frame
    latency_s: float
    detections: list[Detection] = field(default_factory=list)
    rejected: dict[str, list[int]] = field(default_factory=dict)  # reason -> ids
    fit_rms_m: dict[str, float] = field(default_factory=dict)


def _rigid_fit(model: np.ndarray, obs: np.ndarray):
    """Least-squares 2-D rotation + translation taking model points to
    observed points: returns (x, y, yaw, rms)."""
    mm, mo = model.mean(axis=0), obs.mean(axis=0)
    a, b = model - mm, obs - mo
    dot = float(np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]))
    cross = float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
    yaw = math.atan2(cross, dot)
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s], [s, c]])
    t = mo - R @ mm
    res = model @ R.T + t - obs
    rms = float(np.sqrt(np.mean(np.sum(res ** 2, axis=1))))
    return float(t[0]), float(t[1]), yaw, rms


# ------------------------------------------------------------------ tracker
class ArucoTracker(RescuePass):
    """Camera images -> :class:`hil.model.Frame` of floor poses.

    Parameters
    ----------
    registry : marker id -> body, and the floor markers.
    intrinsics : calibrated camera (corners are undistorted with it); None
        for an image that is already undistorted.
    homography : floor homography (undistorted px -> floor m); or call
        :meth:`calibrate_floor` on images showing the floor markers.
    arena : an :class:`hil.model.Arena` or (width, height); markers whose
        floor centre is outside it (by more than ``arena_margin_m``) are
        rejected.  None: no check.
    calibration : robot name -> :class:`MarkerMount` (or a dict with
        ``offset_x_m``, ``offset_y_m``, ``heading_offset_rad``) measured by the
        calibration; overrides the registry's nominal offsets (the marker
        height stays the registry's unless the dict gives ``height_m``).
    dictionary : predefined ArUco dictionary: a name ("DICT_6X6_250"), an
        OpenCV id, or a ``cv2.aruco.Dictionary`` (default :data:`hil.limits.MARKER_DICTIONARY`).
    detector_params : ``cv2.aruco.DetectorParameters``; default
        :func:`fast_detector_parameters`.
    detect_scale : < 1 detects on a downscaled image and refines the corners
        with ``cv2.cornerSubPix`` at full resolution (for large markers).
    roi : "auto" (default) detects only inside the image region where the
        arena (plus margin) appears, computed from the homography and the
        intrinsics -- about half the pixels of a 16:9 frame over a square
        arena; None: the whole image; or an (x0, y0, x1, y1) pixel box.
    rescue_rejected : the rescue pass (:mod:`hil.sources.aruco_rescue`): candidate
        quads the first pass did not read are re-read in small crops (at most
        ``max_rescue`` per image).  A read with no more bit correction than the
        first pass allows (by :func:`rescue_detector_parameters` or OpenCV's
        default detector) counts as a first-pass detection; one that needs the
        permissive correction counts only for a configured body marker within
        ``rescue_radius_m`` (plus the marker's offset) of where that body was
        tracked at most ``rescue_max_age_s`` before, else "rescue_unconfirmed".
        Attributes ``half_scale_candidates`` (outlines found at half size join
        the candidates) and ``plain_fallback`` (a crop the rescue reads nothing
        in is read by OpenCV's default detector too) are on by default: they
        catch the markers plain OpenCV reads that the fast pass does not; off,
        the rescue costs less on cluttered 1080p images (about 12 instead of
        19 ms per frame of CPU at load 10, first pass 5 ms).  ``small_window_pass`` (on):
        when the crop re-reads leave a wanted marker unfound, OpenCV's detector
        with its 3 px threshold window reads the whole image (markers only that
        window outlines: touched by a finger, an edge), its rejected quads
        re-read in crops.  The rescue stops as soon as every wanted marker (when
        tracking: every body marker) is found.
    max_fit_rms_frac : reject a body whose rigid-fit residual exceeds this
        fraction of its marker side (a mangled detection).
    report_missing : registered bodies not seen appear with valid=False (their
        last pose, or NaN before the first sighting); False: left out.
    clock : the clock used for latency measurement only.
    """

    def __init__(self, registry: MarkerRegistry, intrinsics: CameraIntrinsics | None = None,
                 homography: FloorHomography | None = None, arena=None,
                 calibration: Mapping[str, object] | None = None,
                 dictionary: int = getattr(cv2.aruco, MARKER_DICTIONARY), detector_params=None,
                 refine_params=None, detect_scale: float = 1.0, arena_margin_m: float = 0.02,
                 roi="auto", rescue_rejected: bool = True, max_rescue: int = 40,
                 rescue_params=None, rescue_radius_m: float = 0.1, rescue_max_age_s: float = 1.0,
                 max_fit_rms_frac: float = 0.15, report_missing: bool = True,
                 latency_window: int = 1000, clock: Callable[[], float] = time.perf_counter):
        self.registry = registry
        self.intrinsics = intrinsics
        self.roi = roi
        self._roi_cache: dict = {}
        self.homography = homography
        if arena is not None and not isinstance(arena, Arena):
            arena = Arena(float(arena[0]), float(arena[1]))
        self.arena = arena
        self.arena_margin_m = float(arena_margin_m)
        self.dictionary = aruco_dictionary(dictionary)
        self.params = detector_params if detector_params is not None else fast_detector_parameters()
        self.detect_scale = float(detect_scale)
        if refine_params is None:
            self.detector = cv2.aruco.ArucoDetector(self.dictionary, self.params)
        else:
            self.detector = cv2.aruco.ArucoDetector(self.dictionary, self.params, refine_params)
        self.max_fit_rms_frac = float(max_fit_rms_frac)
        self.rescue_rejected = bool(rescue_rejected)
        self.max_rescue = int(max_rescue)
        self._init_rescue(rescue_params if rescue_params is not None else rescue_detector_parameters())
        self.last_rescued = 0
        self._wanted = None      # ids the rescue looks for (None: every configured one)
        self.last_rescue_reads = 0   # crops re-read by the last rescue pass
        self.detect_errors = 0   # OpenCV assertions inside detectMarkers (frame or crop skipped)
        self.rescue_radius_m = float(rescue_radius_m)
        self.rescue_max_age_s = float(rescue_max_age_s)
        self._rescued_ids: set[int] = set()   # rescued with corrected bits (need a prior)
        self._last_tracked: dict[str, tuple[float, float, float]] = {}  # body -> (t, x, y)
        self.report_missing = bool(report_missing)
        self.clock = clock
        self.latencies_s: deque[float] = deque(maxlen=int(latency_window))
        self.last_latency_s: float | None = None
        self.last_result: TrackResult | None = None
        self._last_pose: dict[str, BodyPose] = {}
        self._frame_count = 0
        self.calibration: dict[str, MarkerMount] = {}
        for name, cal in (calibration or {}).items():
            self.set_calibration(name, cal)

    # ---------------------------------------------------------- config
    @property
    def homography(self) -> FloorHomography | None:
        return self._homography

    @homography.setter
    def homography(self, value: FloorHomography | None) -> None:
        self._homography = value
        self._roi_cache = {}

    def detection_roi(self, image_shape) -> tuple[int, int, int, int] | None:
        """Pixel box (x0, y0, x1, y1) searched for markers, or None (all)."""
        h_img, w_img = image_shape[:2]
        if self.roi is None:
            return None
        if self.roi != "auto":
            x0, y0, x1, y1 = (int(v) for v in self.roi)
            return max(0, x0), max(0, y0), min(w_img, x1), min(h_img, y1)
        if self._homography is None or self.arena is None:
            return None
        key = (h_img, w_img)
        if key not in self._roi_cache:
            self._roi_cache[key] = self._auto_roi(w_img, h_img)
        return self._roi_cache[key]

    def _auto_roi(self, w_img, h_img, pad_px: int = 24):
        specs = list(self.registry.markers.values())
        reach = max([s.side_m for s in specs] + [0.05]) + self.arena_margin_m + 0.05
        hw, hh = self.arena.width_m / 2 + reach, self.arena.height_m / 2 + reach
        s = np.linspace(-1.0, 1.0, 41)
        border = np.concatenate([np.c_[s * hw, np.full_like(s, -hh)], np.c_[s * hw, np.full_like(s, hh)],
                                 np.c_[np.full_like(s, -hw), s * hh], np.c_[np.full_like(s, hw), s * hh]])
        heights = {0.0} | {self.mount_for(sp).height_m for sp in specs}
        pts = []
        try:
            for hgt in heights:
                und = self._homography.floor_to_image(border, hgt)
                pts.append(self.intrinsics.distort_points(und) if self.intrinsics is not None else und)
        except ValueError:  # no camera position: height ignored
            und = self._homography.floor_to_image(border)
            pts = [self.intrinsics.distort_points(und) if self.intrinsics is not None else und]
        p = np.concatenate(pts)
        if not np.all(np.isfinite(p)):
            return None
        x0 = max(0, int(np.floor(p[:, 0].min())) - pad_px)
        y0 = max(0, int(np.floor(p[:, 1].min())) - pad_px)
        x1 = min(w_img, int(np.ceil(p[:, 0].max())) + pad_px)
        y1 = min(h_img, int(np.ceil(p[:, 1].max())) + pad_px)
        if x1 - x0 < 32 or y1 - y0 < 32:
            return None
        return x0, y0, x1, y1

    def set_calibration(self, robot: str, cal) -> None:
        """Per-robot marker offset / heading offset (MarkerMount or dict)."""
        if isinstance(cal, MarkerMount):
            cal = {"offset_x_m": cal.offset_x_m, "offset_y_m": cal.offset_y_m,
                   "heading_offset_rad": cal.heading_offset_rad}
        spec = next((s for s in self.registry.markers.values() if s.body == robot), None)
        if spec is None:
            raise KeyError(f"robot {robot!r} is not in the marker registry")
        self.calibration[robot] = MarkerMount(
            float(cal.get("offset_x_m", 0.0)), float(cal.get("offset_y_m", 0.0)),
            float(cal.get("heading_offset_rad", 0.0)),
            float(cal.get("height_m", spec.mount.height_m)))
        self._roi_cache = {}

    def mount_for(self, spec: MarkerSpec) -> MarkerMount:
        if spec.kind == "robot" and spec.body in self.calibration:
            return self.calibration[spec.body]
        return spec.mount

    # -------------------------------------------------------- detection
    @staticmethod
    def _gray(image) -> np.ndarray:
        if image.ndim == 3:
            if image.shape[2] == 4:
                return cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
            return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        return image

    def detect(self, image, use_roi: bool = True) -> tuple[list[np.ndarray], np.ndarray]:
        """Raw detection: list of (4, 2) float64 corners (distorted pixels of
        the full image) and ids (N,).  The rescue stops once every configured
        marker is found (inside :meth:`process_detailed`: every body marker)."""
        gray = self._gray(image)
        roi = self.detection_roi(gray.shape) if use_roi else None
        if roi is None:
            return self._detect(gray)
        x0, y0, x1, y1 = roi
        corners, ids = self._detect(np.ascontiguousarray(gray[y0:y1, x0:x1]))
        off = np.array([x0, y0], np.float64)
        return [c + off for c in corners], ids

    def _detect(self, gray) -> tuple[list[np.ndarray], np.ndarray]:
        s = self.detect_scale
        if s < 1.0:
            small = cv2.resize(gray, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
            corners, ids, _ = self.detector.detectMarkers(small)
            ids = normalise_ids(ids)
            if len(ids) == 0:
                return [], ids
            pts = np.concatenate([np.asarray(c, np.float32).reshape(4, 2) for c in corners])
            pts = ((pts + 0.5) / s - 0.5).astype(np.float32).reshape(-1, 1, 2)
            win = max(2, int(round(1.5 / s)))
            cv2.cornerSubPix(gray, pts, (win, win), (-1, -1),
                             (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
            pts = pts.reshape(-1, 4, 2).astype(np.float64)
            return [p for p in pts], ids
        try:
            corners, ids, rejected = self.detector.detectMarkers(gray)
        except cv2.error:       # an OpenCV assertion on a degenerate contour: no markers
            self.detect_errors += 1
            corners, ids, rejected = (), None, None
        ids = normalise_ids(ids)
        out = [np.asarray(c, np.float64).reshape(4, 2) for c in corners]
        self.last_rescued = 0
        self._rescued_ids = set()
        if self.rescue_rejected:
            out, ids = self._rescue_all(gray, rejected, out, ids, self._wanted)
        return out, ids

    def undistort(self, pts) -> np.ndarray:
        p = np.asarray(pts, np.float64).reshape(-1, 2)
        if self.intrinsics is None:
            return p
        return self.intrinsics.undistort_points(p)

    # ------------------------------------------------------ floor setup
    def calibrate_floor(self, images, min_markers: int = 4,
                        ransac_px: float | None = None) -> FloorHomography:
        """Fit the floor homography from the registry's floor markers seen in
        one image or a list of images (all their corners), recover the camera
        position when intrinsics are known, and use it from now on."""
        if isinstance(images, np.ndarray):
            images = [images]
        img_pts, floor_pts, seen = [], [], set()
        cells = self.dictionary.markerSize + 2
        for image in images:
            gray = self._gray(image)
            corners, ids = self.detect(gray, use_roi=False)
            counts = {int(i): int(np.sum(ids == i)) for i in ids}
            for c, i in zip(corners, ids):
                fm = self.registry.floor_markers.get(int(i))
                if fm is None or counts[int(i)] > 1:
                    continue
                # the floor markers are larger: refine the corners with a
                # window that stays inside the one-cell black border
                side_px = float(np.mean(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1)))
                win = int(0.45 * side_px / cells)
                if win >= 2:
                    pts = np.asarray(c, np.float32).reshape(-1, 1, 2)
                    cv2.cornerSubPix(gray, pts, (win, win), (-1, -1),
                                     (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-3))
                    c = pts.reshape(4, 2).astype(np.float64)
                img_pts.append(self.undistort(c))
                floor_pts.append(fm.corners())
                seen.add(int(i))
        if len(seen) < min_markers:
            raise RuntimeError(f"floor calibration needs {min_markers} floor markers, "
                               f"saw {sorted(seen)} of {sorted(self.registry.floor_markers)}")
        K = None if self.intrinsics is None else self.intrinsics.K
        self.homography = FloorHomography.from_correspondences(
            np.concatenate(img_pts), np.concatenate(floor_pts), K=K, ransac_px=ransac_px)
        return self.homography

    # ---------------------------------------------------------- process
    def process(self, image, t: float, index: int | None = None) -> Frame:
        """One image -> Frame of floor poses at time ``t``."""
        return self.process_detailed(image, t, index).frame

    def process_detailed(self, image, t: float, index: int | None = None) -> TrackResult:
        t0 = self.clock()
        if self.homography is None:
            raise RuntimeError("no floor homography: pass one or call calibrate_floor()")
        self._wanted = self.registry.markers.keys()   # the rescue's targets: body markers
        try:
            corners, ids = self.detect(image)
        finally:
            self._wanted = None
        rejected: dict[str, list[int]] = {}
        reg = self.registry.markers
        counts: dict[int, int] = {}
        for i in ids:
            counts[int(i)] = counts.get(int(i), 0) + 1

        keep = []
        for c, i in zip(corners, ids):
            i = int(i)
            if i in self.registry.floor_markers:
                continue
            if i not in reg:
                rejected.setdefault("unregistered", []).append(i)
            elif counts[i] > 1:
                rejected.setdefault("duplicate", []).append(i)
            else:
                keep.append((i, c))

        detections: list[Detection] = []
        if keep:
            px = np.concatenate([c for _, c in keep])
            und = self.undistort(px)
            heights = np.repeat([self.mount_for(reg[i]).height_m for i, _ in keep], 4)
            floor = self.homography.image_to_floor(und, heights)
            for k, (i, c) in enumerate(keep):
                fc = floor[4 * k:4 * k + 4]
                if self.arena is not None:
                    cx, cy = fc.mean(axis=0)
                    if not self.arena.contains(cx, cy, margin=-self.arena_margin_m):
                        rejected.setdefault("outside_arena", []).append(i)
                        continue
                if i in self._rescued_ids and not self._rescue_plausible(reg[i], fc, float(t)):
                    rejected.setdefault("rescue_unconfirmed", []).append(i)
                    continue
                detections.append(Detection(i, reg[i].body, c, und[4 * k:4 * k + 4], fc))

        bodies, fit_rms = self._fit_bodies(detections, float(t), rejected)
        if self.report_missing:
            for body in self.registry.bodies:
                if body not in bodies:
                    last = self._last_pose.get(body)
                    bodies[body] = (BodyPose(last.x, last.y, last.yaw, False) if last is not None
                                    else BodyPose(math.nan, math.nan, math.nan, False))

        if index is None:
            index = self._frame_count
        self._frame_count += 1
        frame = Frame(float(t), bodies, index)
        latency = self.clock() - t0
        self.last_latency_s = latency
        self.latencies_s.append(latency)
        result = TrackResult(frame, latency, detections, rejected, fit_rms)
        self.last_result = result
        return result

    def _fit_bodies(self, detections, t: float, rejected) -> tuple[dict[str, BodyPose], dict[str, float]]:
        """Each body's pose from its accepted markers (rigid fit of their corner layout);
        a fit worse than ``max_fit_rms_frac`` of the marker side is rejected ("bad_fit")."""
        reg = self.registry.markers
        by_body: dict[str, list[Detection]] = {}
        for d in detections:
            by_body.setdefault(d.body, []).append(d)
        bodies: dict[str, BodyPose] = {}
        fit_rms: dict[str, float] = {}
        for body, dets in by_body.items():
            model = np.concatenate([self.mount_for(reg[d.marker_id]).corners_in_body(
                reg[d.marker_id].side_m) for d in dets])
            obs = np.concatenate([d.corners_floor_m for d in dets])
            x, y, yaw, rms = _rigid_fit(model, obs)
            side = min(reg[d.marker_id].side_m for d in dets)
            if rms > self.max_fit_rms_frac * side:
                rejected.setdefault("bad_fit", []).extend(d.marker_id for d in dets)
                continue
            fit_rms[body] = rms
            pose = BodyPose(x, y, yaw, True)
            bodies[body] = pose
            self._last_pose[body] = pose
            self._last_tracked[body] = (t, x, y)
        return bodies, fit_rms

    def latency_summary(self) -> dict[str, float]:
        """Processing time over the recent frames: median, p99, max (seconds)."""
        if not self.latencies_s:
            return {"n": 0}
        a = np.asarray(self.latencies_s)
        return {"n": len(a), "median_s": float(np.median(a)),
                "p99_s": float(np.percentile(a, 99)), "max_s": float(a.max())}


# ------------------------------------------------------- from the lab file
def tracker_from_lab_config(cfg, intrinsics: CameraIntrinsics | None = None,
                            homography: FloorHomography | None = None, **kw) -> ArucoTracker:
    """The tracker a lab configuration (:class:`hil.lab_config.LabConfig`) describes.

    * dictionary: ``markers.dictionary`` (any predefined OpenCV dictionary by
      name; default :data:`hil.limits.MARKER_DICTIONARY`);
    * marker sizes: ``markers.robot_side_m`` / ``robot_height_m`` for the
      robots, ``markers.object_side_m`` for the object's marker, each floor
      marker's ``side_m`` (``arena.floor_markers``);
    * robots by ``marker_id`` (tracking name: the id as a string), each
      robot's ``marker_mount`` as its calibration; the object by its
      ``marker_id``;
    * intrinsics / floor homography: given, or loaded from
      ``camera.intrinsics`` / ``camera.floor``.
    """
    mk = cfg.marker_settings
    dictionary, side, height, obj_side = mk.dictionary, mk.robot_side_m, mk.robot_height_m, mk.object_side_m
    reg = MarkerRegistry()
    mounts = {}
    for r in cfg.robots:
        if r.marker_id is None:
            raise ValueError(f"robots.{r.name}.marker_id: a camera-tracked robot needs a marker id")
        name = str(r.marker_id)
        m = r.marker_mount
        reg.add_robot(name, r.marker_id, side_m=side, height_m=m.height_m if m is not None else height)
        if m is not None:
            mounts[name] = m.mount()
    obj = cfg.object
    if obj.marker_id is None:
        raise ValueError("objects.0.marker_id: a camera-tracked object needs a marker id")
    reg.add_object(str(obj.marker_id), [(obj.marker_id, MarkerMount(0.0, 0.0, 0.0, height))],
                   side_m=obj_side)
    for fm in cfg.floor_markers():
        reg.add_floor_marker(fm)
    cam = cfg.camera
    if intrinsics is None and cam is not None and cam.intrinsics:
        intrinsics = CameraIntrinsics.load(cfg.checked_file("camera.intrinsics"))
    if homography is None and cam is not None and cam.floor:
        homography = FloorHomography.load(cfg.checked_file("camera.floor"))
    try:
        d = aruco_dictionary(dictionary)
    except ValueError as e:
        raise ValueError(f"markers.dictionary: {e}") from None
    n = d.bytesList.shape[0]
    for mid in list(reg.markers) + list(reg.floor_markers):
        if mid >= n:
            raise ValueError(f"marker id {mid} does not exist in {dictionary} (ids 0-{n - 1})")
    return ArucoTracker(reg, intrinsics=intrinsics, homography=homography,
                        arena=(cfg.arena.width_m, cfg.arena.height_m), calibration=mounts,
                        dictionary=d, **kw)
