"""Calibration's view of the lab configuration: the one model of
:mod:`hil.lab_config`, read and updated in place.

Each calibration owns a part of the file and changes only that part:

* ``hil calibrate camera``: ``camera.intrinsics``;
* ``hil calibrate arena``: ``camera.floor`` (``--init`` writes a new file with
  an example arena: walls, goal, object, four floor markers to survey);
* ``hil calibrate robots``: per robot ``calibration`` (wheel factors, axle,
  fit figures), ``marker_mount`` (marker offset and heading offset) and, for
  a marker-tracked robot, ``marker_id``.

Example (the parts calibration reads and writes)::

    camera: {intrinsics: /lab/camera.yaml, floor: /lab/floor.yaml}
    markers: {dictionary: DICT_4X4_100, robot_side_m: 0.045, robot_height_m: 0.05, robot_ids: "10-14"}
    arena:
      width_m: 2.0
      height_m: 2.0
      obstacles: [[[0.3, 0.3], [0.5, 0.3], [0.5, 0.5], [0.3, 0.5]]]
      goal: [0.65, 0.0]            # or waypoints: [[x, y], ...]
      floor_markers:
        - {id: 0, x: -1.06, y: -1.06, yaw: 1.5708, side_m: 0.08}
    objects: [{name: object, marker_id: 20, shape: rectangle, size: [0.14, 0.48], pose: [-0.45, 0.0, 0.0]}]
    robots:
      - name: e1
        port: /dev/rfcomm0
        marker_id: 12
        marker_mount: {offset_x_m: 0.004, offset_y_m: -0.002, heading_offset_rad: 0.05, height_m: 0.05}
        calibration: {left_factor: 0.97, right_factor: 1.02, axle_m: 0.053}

Writes are atomic (:func:`hil.lab_config.save_lab_config`) and validated
first, so a failed calibration never leaves a half-written or invalid file.
A file in the old calibration layout (robots as a mapping) is refused with
the command that converts it.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping

import numpy as np

from hil.limits import MARKER_DICTIONARY
from hil.lab_config import (LabConfig, LabConfigError, lab_config_dict, load_lab_config, parse_lab_config,
                            save_lab_config, updated, with_robot_results)
from hil.model import ObjectSpec, transform
from hil.sources.camera_model import MarkerMount
from hil.wheel_mapping import WheelCalibration

from .errors import CalibrationError

__all__ = ["example_config", "load_config", "write_config", "update_config", "check_arena",
           "robot_marker_ids", "mount_to_dict",
           "store_robot_results", "wheels_to_dict", "as_config", "read_camera_file"]


def example_config(width_m: float = 2.0, height_m: float = 2.0) -> dict:
    """A starting lab configuration: the paper's 2 x 2 m arena, goal 1.1 m
    ahead of the object, four 80 mm floor markers 6 cm outside the corners
    (ids 0-3, counter-clockwise from bottom-left) -- survey and edit them --
    and no robots yet (add each robot's ``name`` and ``port``)."""
    dx, dy = width_m / 2 + 0.06, height_m / 2 + 0.06
    fm = [{"id": i, "x": x, "y": y, "yaw": round(math.pi / 2, 6), "side_m": 0.08}
          for i, (x, y) in enumerate([(-dx, -dy), (dx, -dy), (dx, dy), (-dx, dy)])]
    return {"name": "lab",
            "markers": {"dictionary": MARKER_DICTIONARY, "robot_side_m": 0.045, "robot_height_m": 0.05,
                        "robot_ids": "10-14"},
            "arena": {"width_m": width_m, "height_m": height_m, "obstacles": [], "goal": [0.65, 0.0],
                      "floor_markers": fm},
            "objects": [{"name": "object", "shape": "rectangle", "size": [0.14, 0.48], "mass_kg": 0.55,
                         "friction": 0.5, "pose": [-0.45, 0.0, 0.0]}],
            "robots": [],
            "pose_source": {"kind": "camera", "device": "0"}}


def as_config(cfg) -> LabConfig:
    """A LabConfig from a LabConfig or a dict (CalibrationError naming the field)."""
    if isinstance(cfg, LabConfig):
        return cfg
    try:
        return parse_lab_config(dict(cfg) if cfg is not None else {})
    except LabConfigError as e:
        raise CalibrationError(str(e)) from None


def load_config(path, missing_ok: bool = False) -> LabConfig | None:
    """The lab configuration at ``path`` (None for a missing file when ``missing_ok``)."""
    p = Path(path)
    if missing_ok and not p.exists():
        return None
    try:
        return load_lab_config(p)
    except LabConfigError as e:
        raise CalibrationError(str(e)) from None


def write_config(path, cfg) -> Path:
    """Validate ``cfg`` (a LabConfig or a dict) and write it atomically."""
    try:
        return save_lab_config(as_config(cfg), path)
    except OSError as e:
        raise CalibrationError(f"{path}: cannot write: {e.strerror or e}") from None


def update_config(path, section: str, value) -> Path:
    """Merge ``value`` into one top-level section of the file (a mapping is
    merged key by key), keeping everything else; validated, atomic.  A
    missing file starts from the default configuration."""
    cfg = load_config(path, missing_ok=True) or LabConfig()
    cur = getattr(cfg, section, None)
    if isinstance(value, Mapping) and cur is not None and hasattr(cur, "model_dump"):
        value = {**cur.model_dump(), **value}
    try:
        new = updated(cfg, **{section: value})
    except LabConfigError as e:
        raise CalibrationError(f"{path}: {e}") from None
    return write_config(path, new)


def store_robot_results(path, section: Mapping[str, Mapping]) -> Path:
    """Merge the robot routine's results (:meth:`RobotsCalibration.config_section`)
    into the robots of the file at ``path`` (by name), keeping everything else."""
    cfg = load_config(path)
    try:
        new = with_robot_results(cfg, {n: dict(r) for n, r in section.items()})
    except LabConfigError as e:
        raise CalibrationError(f"{path}: {e}") from None
    return write_config(path, new)


def _plain(cfg) -> dict:
    return lab_config_dict(cfg) if isinstance(cfg, LabConfig) else dict(cfg or {})


# ----------------------------------------------------------- camera files
_CAMERA_FILES = {"intrinsics": ("camera intrinsics", "hil calibrate camera"),
                 "floor": ("floor homography", "hil calibrate arena")}


def read_camera_file(path, what: str, kind: str = "intrinsics"):
    """The camera intrinsics (``kind`` "intrinsics") or floor homography
    ("floor") in ``path``; a missing or unreadable file is a CalibrationError
    naming ``what`` (an argument or a lab-file field) and the file."""
    from hil.sources.camera_model import CameraIntrinsics, FloorHomography
    name, how = _CAMERA_FILES[kind]
    p = Path(path)
    if not p.is_file():
        raise CalibrationError(f"{what} {p}: no such file (calibrate first: {how})")
    try:
        return (CameraIntrinsics if kind == "intrinsics" else FloorHomography).load(p)
    except CalibrationError:
        raise
    except Exception as e:  # noqa: BLE001 - OpenCV / YAML errors of a bad file, shown in one line
        raise CalibrationError(f"{what} {p}: not a readable {name} file ({type(e).__name__})") from None


# ------------------------------------------------------------------ arena
def _inside_poly(pt, poly) -> bool:
    x, y = pt
    inside = False
    n = len(poly)
    for i in range(n):
        (x1, y1), (x2, y2) = poly[i], poly[(i + 1) % n]
        if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
            inside = not inside
    return inside


def _segments_intersect(p1, p2, q1, q2) -> bool:
    def orient(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    d1, d2 = orient(q1, q2, p1), orient(q1, q2, p2)
    d3, d4 = orient(p1, p2, q1), orient(p1, p2, q2)
    return (d1 * d2 < 0) and (d3 * d4 < 0)


def polygons_overlap(a, b) -> bool:
    a, b = np.asarray(a, float), np.asarray(b, float)
    for i in range(len(a)):
        for j in range(len(b)):
            if _segments_intersect(a[i], a[(i + 1) % len(a)], b[j], b[(j + 1) % len(b)]):
                return True
    return _inside_poly(a.mean(axis=0), b) or _inside_poly(b.mean(axis=0), a) \
        or _inside_poly(a[0], b) or _inside_poly(b[0], a)


def check_arena(cfg: Mapping, min_floor_markers: int = 4) -> list[str]:
    """Every inconsistency of the arena definition, as messages ([] = fine)."""
    problems: list[str] = []
    cfg = _plain(cfg)
    a = cfg.get("arena")
    if not isinstance(a, Mapping):
        return ["no 'arena' section"]
    try:
        w, h = float(a["width_m"]), float(a["height_m"])
    except (KeyError, TypeError, ValueError):
        return ["arena needs numeric width_m and height_m"]
    if w <= 0 or h <= 0:
        problems.append(f"arena size must be positive, got {w} x {h} m")

    def inside(p, margin=0.0):
        return abs(p[0]) <= w / 2 - margin and abs(p[1]) <= h / 2 - margin

    outlines: list[tuple[str, np.ndarray]] = []
    for k, o in enumerate(a.get("obstacles") or []):
        poly = np.asarray(o, float)
        if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3:
            problems.append(f"obstacle {k}: needs >= 3 (x, y) vertices")
            continue
        if not all(inside(p) for p in poly):
            problems.append(f"obstacle {k} reaches outside the arena")
        outlines.append((f"obstacle {k}", poly))
    obj = cfg["objects"][0] if isinstance(cfg.get("objects"), list) and cfg["objects"] else None
    if obj:
        try:
            spec = ObjectSpec.make(obj["shape"], obj.get("size"), float(obj.get("mass_kg", 1.0)),
                                   vertices=obj.get("vertices"))
            pose = [float(v) for v in obj["pose"]]
            poly = transform(spec.outline, *pose)
            if not all(inside(p) for p in poly):
                problems.append("the object's start outline reaches outside the arena")
            outlines.append(("the object", poly))
        except (KeyError, ValueError, TypeError) as e:
            problems.append(f"object: {e}")
    for i in range(len(outlines)):
        for j in range(i + 1, len(outlines)):
            if polygons_overlap(outlines[i][1], outlines[j][1]):
                problems.append(f"{outlines[i][0]} overlaps {outlines[j][0]}")
    goals = []
    if a.get("waypoints"):
        goals = [("waypoint %d" % k, p) for k, p in enumerate(a["waypoints"])]
    elif a.get("goal") is not None:
        goals = [("goal", a["goal"])]
    # no goal is fine: the trial request names it (hil serve takes such a file)
    for name, g in goals:
        try:
            g = (float(g[0]), float(g[1]))
        except (TypeError, ValueError, IndexError):
            problems.append(f"{name}: needs (x, y)")
            continue
        if not inside(g):
            problems.append(f"{name} {g} is outside the {w} x {h} m arena")
        for oname, poly in outlines:
            if oname != "the object" and _inside_poly(g, poly):
                problems.append(f"{name} {g} lies inside {oname}")
    try:
        fms = as_config(cfg).floor_markers()
    except CalibrationError as e:
        problems.append(str(e))
        fms = []
    ids = [f.marker_id for f in fms]
    if len(set(ids)) != len(ids):
        problems.append(f"floor marker ids repeat: {ids}")
    if len(fms) < min_floor_markers:
        problems.append(f"{len(fms)} floor markers surveyed; the homography needs >= {min_floor_markers}")
    robot_ids = [r["marker_id"] for r in cfg.get("robots") or [] if isinstance(r, Mapping)
                 and r.get("marker_id") is not None]
    clash = sorted(set(ids) & set(int(i) for i in robot_ids))
    if clash:
        problems.append(f"marker ids used both on the floor and on robots: {clash}")
    return problems


# ----------------------------------------------------------------- robots
def mount_to_dict(m: MarkerMount) -> dict:
    return {"offset_x_m": float(m.offset_x_m), "offset_y_m": float(m.offset_y_m),
            "heading_offset_rad": float(m.heading_offset_rad), "height_m": float(m.height_m)}


def wheels_to_dict(w: WheelCalibration) -> dict:
    d = {"left_factor": float(w.left_factor), "right_factor": float(w.right_factor)}
    if w.axle_m is not None:
        d["axle_m"] = float(w.axle_m)
    return d


def robot_marker_ids(cfg) -> dict[str, int]:
    return {r.name: int(r.marker_id) for r in as_config(cfg).robots if r.marker_id is not None}
