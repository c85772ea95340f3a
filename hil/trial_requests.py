"""A trial request (:class:`hil.api_models.TrialRequest`) in terms of the
stack: its :class:`~hil.scenarios.Scenario` (checked: Invalid on bad input)
and where it serves its live rerun stream."""
from __future__ import annotations

import math
from dataclasses import fields as dc_fields, replace

import numpy as np

from .api_models import TrialRequest
from .lab_config import LabConfig
from .trial_errors import Invalid, ManagerError


def request_goals(req: TrialRequest) -> tuple | None:
    """The request's own goals (its waypoints, else its goal); None when it gives none."""
    if req.waypoints:
        return tuple((float(x), float(y)) for x, y in req.waypoints)
    if req.goal is not None:
        return ((float(req.goal[0]), float(req.goal[1])),)
    return None


def build_scenario(req: TrialRequest, cfg: LabConfig | None):
    """The :class:`~hil.scenarios.Scenario` of a request (Invalid on bad input)."""
    from .grf_controller import GRFParams
    from .model import ObjectSpec
    from .scenarios import ScenarioError, get_scenario, lab_world, list_scenarios

    name = req.scenario or "real-robot"
    if name not in list_scenarios():
        raise Invalid(f"scenario: unknown scenario {name!r}; known: {', '.join(list_scenarios())}")
    try:
        scn = get_scenario(name)
        kw: dict = {}
        if req.mode == "hardware":
            if cfg is None or not cfg.robots:
                raise Invalid("mode hardware: the lab configuration has no robots")
            if cfg.pose_source.kind == "none":
                raise Invalid("mode hardware: the lab configuration has no pose source")
            names = req.robot_names or [r.name for r in cfg.robots]
            known = {r.name for r in cfg.robots}
            bad = [n for n in names if n not in known]
            if bad or len(set(names)) != len(names):
                raise Invalid(f"robot_names: {bad or names} are not distinct configured robots "
                              f"(configured: {sorted(known)})")
            # the lab's arena, object, mapping, robot spec and goal / waypoints
            # (the request's goal / waypoints, below, come first)
            kw.update(lab_world(cfg, names))
            kw["n_robots"] = len(names)
        elif req.robots is not None:
            kw["n_robots"] = req.robots
        if req.object is not None:
            ob = req.object
            kw["obj"] = ObjectSpec.make(ob.shape, _size(ob.shape, ob.size), ob.mass_kg, ob.friction,
                                        ob.vertices)
            kw["object_pose"] = tuple(ob.pose)
        if request_goals(req):
            kw["goals"] = request_goals(req)
        ctrl = req.controller.overrides()
        if cfg is not None and cfg.controller.profile is not None:
            ctrl.setdefault("profile", cfg.controller.profile)     # the lab's default profile
        if ctrl:
            known_p = {f.name for f in dc_fields(GRFParams)}
            for k in ctrl:
                if k not in known_p:
                    raise Invalid(f"controller.{k}: not a controller parameter (known: {sorted(known_p)})")
            try:
                kw["params"] = scn.params.with_(**ctrl)             # a profile brings its constants
            except (TypeError, ValueError) as e:
                raise Invalid(f"controller: {e}") from None
        if req.max_time_s is not None:
            kw["max_time_s"] = float(req.max_time_s)
        scn = replace(scn, **kw)
    except (ScenarioError, ValueError, TypeError) as e:
        if isinstance(e, ManagerError):
            raise
        raise Invalid(f"scenario: {e}") from None
    if scn.params.keep_index > scn.params.n_proposals:
        raise Invalid(f"controller.keep_from: {scn.params.keep_from} keeps no sample of a chain of "
                      f"{scn.params.n_proposals + 1}")
    outline = np.asarray(scn.obj.outline, float)
    if not np.isfinite(outline).all() or _area(outline) < 1e-6:
        raise Invalid("object: the outline must have a positive area (at least 1e-6 m^2)")
    for g in scn.goals:
        if not all(map(math.isfinite, g)) or not scn.arena.contains(*g):
            raise Invalid(f"goal: {g} lies outside the {scn.arena.width_m} x {scn.arena.height_m} m arena")
    x, y, yaw = scn.object_pose
    if not all(map(math.isfinite, (x, y, yaw))) or not scn.arena.contains(x, y):
        raise Invalid(f"object.pose: {scn.object_pose} lies outside the arena")
    return scn


def _area(outline: np.ndarray) -> float:
    x, y = outline[:, 0], outline[:, 1]
    return abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))) / 2.0


def _size(shape, size):
    if size is None:
        if shape == "polygon":
            return None
        raise Invalid("object.size: required for shape " + shape)
    if any(not (0 < s <= 100) for s in size):
        raise Invalid("object.size: sizes must be in (0, 100] m")
    if shape == "rectangle":
        if len(size) != 2:
            raise Invalid("object.size: a rectangle needs [width, height]")
        return size
    return size[0]


def live_rerun_target(req: TrialRequest) -> tuple[str, int] | None:
    """Where a trial serves its live rerun stream: loopback, a free port; None when off."""
    on = req.live_rerun if req.live_rerun is not None else (req.mode == "hardware" or bool(req.realtime_factor))
    if not on:
        return None
    from .recording import free_loopback_port
    return ("127.0.0.1", free_loopback_port())
