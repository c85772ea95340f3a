"""The lab configuration (one YAML file): camera files, the arena (walls,
fixed obstacles, goal or waypoints, surveyed floor markers), the pushed
object's markers and, per robot, its marker id, marker mount (offset from
the wheel axis, heading offset) and wheel calibration.

Example::

    camera: {intrinsics: camera.yaml, floor: floor.yaml}
    markers: {dictionary: DICT_4X4_100, robot_side_m: 0.045, robot_height_m: 0.05}
    arena:
      width_m: 2.0
      height_m: 2.0
      obstacles: [[[0.3, 0.3], [0.5, 0.3], [0.5, 0.5], [0.3, 0.5]]]
      goal: [0.65, 0.0]            # or waypoints: [[x, y], ...]
      object: {shape: rectangle, size: [0.14, 0.48], pose: [-0.45, 0.0, 0.0]}   # optional
      floor_markers:
        - {id: 0, x: -1.06, y: -1.06, yaw: 1.5708, side_m: 0.08}
    robots:
      r0:
        marker_id: 12
        mount: {offset_x_m: 0.004, offset_y_m: -0.002, heading_offset_rad: 0.05, height_m: 0.05}
        wheels: {left_factor: 0.97, right_factor: 1.02, axle_m: 0.053}

:func:`check_arena` lists every inconsistency; :func:`write_config`
replaces the file atomically (a temporary file renamed over it), so a failed
calibration never leaves a half-written file.  Sections a calibration does
not own are kept as they were.
"""
from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path
from typing import Mapping

import numpy as np
import yaml

from hil.model import ObjectSpec, transform
from hil.sources.camera_model import FloorMarker, MarkerMount
from hil.wheel_mapping import WheelCalibration

from .errors import CalibrationError

__all__ = ["example_config", "load_config", "write_config", "update_config", "floor_markers", "check_arena",
           "robot_mounts", "wheel_calibrations", "robot_marker_ids", "mount_to_dict",
           "merge_robot_results", "store_robot_results",
           "wheels_to_dict"]


def example_config(width_m: float = 2.0, height_m: float = 2.0) -> dict:
    """A starting lab configuration: the paper's 2 x 2 m arena, goal 1.1 m
    ahead of the object, four 80 mm floor markers 6 cm outside the corners
    (ids 0-3, counter-clockwise from bottom-left) -- survey and edit them."""
    dx, dy = width_m / 2 + 0.06, height_m / 2 + 0.06
    fm = [{"id": i, "x": x, "y": y, "yaw": round(math.pi / 2, 6), "side_m": 0.08}
          for i, (x, y) in enumerate([(-dx, -dy), (dx, -dy), (dx, dy), (-dx, dy)])]
    return {"camera": {"intrinsics": None, "floor": None},
            "markers": {"dictionary": "DICT_4X4_100", "robot_side_m": 0.045, "robot_height_m": 0.05,
                        "robot_ids": "10-14"},
            "arena": {"width_m": width_m, "height_m": height_m, "obstacles": [], "goal": [0.65, 0.0],
                      "object": {"shape": "rectangle", "size": [0.14, 0.48], "pose": [-0.45, 0.0, 0.0]},
                      "floor_markers": fm},
            "robots": {}}


def load_config(path) -> dict:
    """The configuration as a plain dict ({} for a missing file)."""
    p = Path(path)
    if not p.exists():
        return {}
    data = yaml.safe_load(p.read_text()) or {}
    if not isinstance(data, dict):
        raise CalibrationError(f"{p}: the lab configuration must be a mapping")
    return data


def write_config(path, cfg: Mapping) -> Path:
    """Atomically write ``cfg`` as YAML."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=p.name + ".", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "w") as f:
            yaml.safe_dump(_plain(cfg), f, sort_keys=False)
        os.replace(tmp, p)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return p


def update_config(path, section: str, value) -> Path:
    """Replace (or for a mapping, merge into) one top-level section."""
    cfg = load_config(path)
    if isinstance(value, Mapping) and isinstance(cfg.get(section), Mapping):
        merged = dict(cfg[section])
        merged.update(value)
        value = merged
    cfg[section] = value
    return write_config(path, cfg)


def _plain(x):
    """numpy scalars / arrays / tuples -> YAML-safe Python types."""
    if isinstance(x, Mapping):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    return x


# ------------------------------------------------------------------ arena
def floor_markers(cfg: Mapping) -> list[FloorMarker]:
    out = []
    for f in (cfg.get("arena") or {}).get("floor_markers") or []:
        try:
            out.append(FloorMarker(int(f["id"]), float(f["x"]), float(f["y"]),
                                   float(f.get("yaw", math.pi / 2)), float(f.get("side_m", 0.08)),
                                   float(f.get("height_m", 0.0))))
        except KeyError as e:
            raise CalibrationError(f"floor marker {f}: missing {e.args[0]!r}") from None
    return out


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
    obj = a.get("object")
    if not obj and isinstance(cfg.get("objects"), list) and cfg["objects"]:
        obj = cfg["objects"][0]          # the server's layout: top-level objects list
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
    else:
        problems.append("arena has neither goal nor waypoints")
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
        fms = floor_markers(cfg)
    except CalibrationError as e:
        problems.append(str(e))
        fms = []
    ids = [f.marker_id for f in fms]
    if len(set(ids)) != len(ids):
        problems.append(f"floor marker ids repeat: {ids}")
    if len(fms) < min_floor_markers:
        problems.append(f"{len(fms)} floor markers surveyed; the homography needs >= {min_floor_markers}")
    robot_ids = list(robot_marker_ids(cfg).values())
    clash = sorted(set(ids) & set(int(i) for i in robot_ids))
    if clash:
        problems.append(f"marker ids used both on the floor and on robots: {clash}")
    return problems


# ----------------------------------------------------------------- robots
# ``robots`` may be a mapping name -> entry (this package's layout) or a list
# of entries with a ``name`` (the server's :mod:`hil.lab_config` layout,
# where the wheel constants live in ``calibration``).  Both are read; results
# are written back in the layout the file already has.
def _robot_entries(cfg: Mapping) -> dict[str, dict]:
    robots = cfg.get("robots") or {}
    if isinstance(robots, list):
        return {str(r["name"]): r for r in robots if isinstance(r, Mapping) and "name" in r}
    return {str(n): (r or {}) for n, r in robots.items()}


def _wheels_of(entry: Mapping) -> Mapping:
    return entry.get("wheels") or entry.get("calibration") or {}


def merge_robot_results(cfg: dict, section: Mapping[str, Mapping]) -> dict:
    """``cfg`` with the routine's per-robot entries (``marker_id``, ``mount``,
    ``wheels``, fit figures) merged in, keeping every other key."""
    out = dict(cfg)
    robots = out.get("robots")
    if isinstance(robots, list):
        robots = [dict(r) for r in robots]
        by_name = {r.get("name"): r for r in robots}
        for name, res in section.items():
            r = by_name.get(name)
            if r is None:
                r = {"name": name}
                robots.append(r)
            r["marker_id"] = res["marker_id"]
            r.pop("rigid_body", None)
            w = dict(res["wheels"])
            if w.get("axle_m") is None:
                w.pop("axle_m", None)
            r["calibration"] = w
            r["marker_mount"] = dict(res["mount"])
        out["robots"] = robots
    else:
        robots = {str(k): dict(v or {}) for k, v in (robots or {}).items()}
        for name, res in section.items():
            robots.setdefault(name, {}).update(res)
        out["robots"] = robots
    return out


def store_robot_results(path, section: Mapping[str, Mapping]) -> Path:
    return write_config(path, merge_robot_results(load_config(path), section))


def mount_to_dict(m: MarkerMount) -> dict:
    return {"offset_x_m": float(m.offset_x_m), "offset_y_m": float(m.offset_y_m),
            "heading_offset_rad": float(m.heading_offset_rad), "height_m": float(m.height_m)}


def wheels_to_dict(w: WheelCalibration) -> dict:
    return {"left_factor": float(w.left_factor), "right_factor": float(w.right_factor),
            "axle_m": None if w.axle_m is None else float(w.axle_m)}


def robot_marker_ids(cfg: Mapping) -> dict[str, int]:
    return {n: int(r["marker_id"]) for n, r in _robot_entries(cfg).items()
            if isinstance(r, Mapping) and r.get("marker_id") is not None}


def robot_mounts(cfg: Mapping) -> dict[str, MarkerMount]:
    """Robot name -> calibrated MarkerMount (for ``ArucoTracker(calibration=...)``)."""
    out = {}
    for n, r in _robot_entries(cfg).items():
        m = r.get("mount") or r.get("marker_mount")
        if m:
            out[str(n)] = MarkerMount(float(m.get("offset_x_m", 0.0)), float(m.get("offset_y_m", 0.0)),
                                      float(m.get("heading_offset_rad", 0.0)), float(m.get("height_m", 0.0)))
    return out


def wheel_calibrations(cfg: Mapping, names) -> list[WheelCalibration]:
    """Per robot (in ``names`` order) the WheelCalibration for the
    TrialRunner; uncalibrated robots get the neutral one."""
    robots = _robot_entries(cfg)
    out = []
    for n in names:
        w = _wheels_of(robots.get(n) or {})
        out.append(WheelCalibration(float(w.get("left_factor", 1.0)), float(w.get("right_factor", 1.0)),
                                    None if w.get("axle_m") is None else float(w["axle_m"])))
    return out
