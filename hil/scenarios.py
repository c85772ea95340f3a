"""Named scenarios (``scenarios.yaml``) and seeded robot placement."""
from __future__ import annotations

import copy
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import numpy as np
import yaml

from .grf_controller import GRFParams
from .model import EPUCK1, EPUCK2, Arena, ObjectSpec, RobotSpec, as_outline, transform

ROBOT_SPECS = {"epuck1": EPUCK1, "epuck2": EPUCK2}


class ScenarioError(ValueError):
    pass


@dataclass(frozen=True)
class GoalChange:
    trigger_distance_m: float
    new_goal: tuple[float, float]


@dataclass(frozen=True)
class Failures:
    max_failures: int
    probability_per_tick: float


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    arena: Arena
    obj: ObjectSpec
    object_pose: tuple[float, float, float]
    goals: tuple[tuple[float, float], ...]   # one goal, or a waypoint sequence
    n_robots: int
    robot_spec: RobotSpec
    params: GRFParams
    mapping: str
    max_time_s: float
    robot_region: tuple[float, float, float, float] | None = None
    goal_change: GoalChange | None = None
    failures: Failures | None = None
    paper_transport_time_s: float | None = None


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


@lru_cache(maxsize=1)
def _raw() -> dict:
    text = resources.files("hil").joinpath("scenarios.yaml").read_text()
    return yaml.safe_load(text)


def _resolve(name: str, raw: dict, seen=()) -> dict:
    if name not in raw:
        raise ScenarioError(f"unknown scenario {name!r}; known: {', '.join(list_scenarios())}")
    if name in seen:
        raise ScenarioError(f"scenario {name!r} inherits from itself")
    entry = dict(raw[name])
    base = entry.pop("base", None)
    return _merge(_resolve(base, raw, seen + (name,)), entry) if base else entry


def list_scenarios() -> list[str]:
    return [k for k in _raw() if not k.startswith("_")]


def scenario_from_dict(name: str, d: dict) -> Scenario:
    """Build a scenario from its data (also used by lab configurations)."""
    try:
        a = d["arena"]
        arena = Arena(float(a["width_m"]), float(a["height_m"]),
                      tuple(as_outline(o) for o in a.get("obstacles") or ()))
        o = d["object"]
        size = o.get("size")
        obj = ObjectSpec.make(o["shape"], size, float(o["mass_kg"]), float(o.get("friction", 0.5)),
                              vertices=o.get("vertices"))
        pose = tuple(float(x) for x in o["pose"])
        if d.get("waypoints"):
            goals = tuple((float(x), float(y)) for x, y in d["waypoints"])
        elif d.get("goal") is not None:
            goals = ((float(d["goal"][0]), float(d["goal"][1])),)
        else:
            raise ScenarioError(f"scenario {name!r} has neither goal nor waypoints")
        r = d.get("robots", {})
        spec_name = r.get("spec", "epuck1")
        if spec_name not in ROBOT_SPECS:
            raise ScenarioError(f"scenario {name!r}: robots.spec must be one of {sorted(ROBOT_SPECS)}")
        params = GRFParams().with_(**(d.get("controller") or {}))   # a profile first, then its keys
        gc = d.get("goal_change")
        fl = d.get("failures")
        scn = Scenario(
            name=name, description=d.get("description", ""), arena=arena, obj=obj,
            object_pose=pose, goals=goals, n_robots=int(r.get("count", 5)),
            robot_spec=ROBOT_SPECS[spec_name], params=params, mapping=d.get("mapping", "sim"),
            max_time_s=float(d.get("max_time_s", 900.0)),
            robot_region=tuple(r["region"]) if r.get("region") else None,
            goal_change=GoalChange(float(gc["trigger_distance_m"]), tuple(gc["new_goal"])) if gc else None,
            failures=Failures(int(fl["max_failures"]), float(fl["probability_per_tick"])) if fl else None,
            paper_transport_time_s=d.get("paper_transport_time_s"),
        )
    except KeyError as e:
        raise ScenarioError(f"scenario {name!r}: missing field {e.args[0]!r}") from None
    except (TypeError, ValueError) as e:
        if isinstance(e, ScenarioError):
            raise
        raise ScenarioError(f"scenario {name!r}: {e}") from None
    for g in scn.goals:
        if not arena.contains(*g):
            raise ScenarioError(f"scenario {name!r}: goal {g} lies outside the arena")
    return scn


def get_scenario(name: str, **overrides) -> Scenario:
    """A named scenario; ``overrides`` replace dataclass fields (e.g. n_robots)."""
    from dataclasses import replace
    scn = scenario_from_dict(name, _resolve(name, _raw()))
    return replace(scn, **overrides) if overrides else scn


def lab_world(cfg, robots) -> dict:
    """The :class:`Scenario` fields a lab configuration (:class:`hil.lab_config.LabConfig`)
    defines, for a trial of the configured ``robots`` (names): the arena with its
    obstacles, the object and its pose, the mapping, the goals (the lab's
    waypoints, else its goal, if it has any) and the robot spec of the first
    configured robot among ``robots``.  ValueError on an object that cannot be made."""
    a = cfg.arena
    o = cfg.object
    size = o.size
    if o.shape != "rectangle" and size is not None:
        size = size[0]
    kw = {"arena": Arena(float(a.width_m), float(a.height_m), tuple(as_outline(p) for p in a.obstacles)),
          "obj": ObjectSpec.make(o.shape, size, o.mass_kg, o.friction, o.vertices),
          "object_pose": tuple(o.pose), "mapping": cfg.mapping}
    if a.waypoints:
        kw["goals"] = tuple((float(x), float(y)) for x, y in a.waypoints)
    elif a.goal is not None:
        kw["goals"] = ((float(a.goal[0]), float(a.goal[1])),)
    specs = {r.name: r.spec for r in cfg.robots}
    spec = next((specs[r] for r in robots if r in specs), None)
    if spec is not None:
        kw["robot_spec"] = ROBOT_SPECS[spec]
    return kw


def control_period_s(scn: Scenario) -> float:
    """A simulated or replayed trial's control period: the controller
    profile's rate (10 Hz paper-sim, 15 Hz paper-real: real.cpp main(), ros::Rate rate(15))."""
    return 1.0 / scn.params.control_rate_hz


def place_robots(scn: Scenario, rng: np.random.Generator, n: int | None = None,
                 clearance_m: float = 0.05, max_tries: int = 20000) -> np.ndarray:
    """(n, 3) random robot poses clear of walls, obstacles, object and each other."""
    n = scn.n_robots if n is None else n
    r = scn.robot_spec.radius_m
    w, h = scn.arena.width_m / 2 - r - clearance_m, scn.arena.height_m / 2 - r - clearance_m
    x0, y0, x1, y1 = scn.robot_region or (-w, -h, w, h)
    x0, y0, x1, y1 = max(x0, -w), max(y0, -h), min(x1, w), min(y1, h)
    obj_world = transform(scn.obj.outline, *scn.object_pose)
    keep_out = [obj_world] + list(scn.arena.obstacles)
    poses: list[tuple[float, float, float]] = []
    for _ in range(max_tries):
        if len(poses) == n:
            break
        x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
        yaw = rng.uniform(-np.pi, np.pi)
        p = np.array([x, y])
        if any(np.hypot(x - q[0], y - q[1]) < 2 * r + clearance_m for q in poses):
            continue
        if any(_point_near_polygon(p, poly, r + clearance_m) for poly in keep_out):
            continue
        poses.append((x, y, yaw))
    if len(poses) < n:
        raise ScenarioError(f"could not place {n} robots in scenario {scn.name!r} (placed {len(poses)})")
    return np.array(poses)


def _point_near_polygon(p: np.ndarray, poly: np.ndarray, margin: float) -> bool:
    """Inside the polygon or within ``margin`` of its outline."""
    a = poly
    b = np.roll(poly, -1, axis=0)
    inside = np.all((b[:, 0] - a[:, 0]) * (p[1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (p[0] - a[:, 0]) >= 0)
    if inside:
        return True
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, axis=1) / np.sum(ab * ab, axis=1), 0, 1)
    d = np.hypot(*(a + t[:, None] * ab - p).T)
    return bool(d.min() < margin)
