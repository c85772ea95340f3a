"""What an experiment is: its conditions (named scenarios), the seed of each
run, and the variant settings (``--set key=value``) it runs with."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import typing
from collections.abc import Mapping
from dataclasses import dataclass

from ..grf_controller import PROFILES, GRFParams
from ..scenarios import list_scenarios
from ..trial import TrialOptions


class ExperimentError(ValueError):
    """A bad experiment name, condition or variant setting (shown to the user)."""


@dataclass(frozen=True)
class Experiment:
    name: str
    description: str
    conditions: tuple[str, ...]


def _robustness_conditions() -> tuple[str, ...]:
    return tuple(n for n in list_scenarios() if n.startswith("robustness-"))


def experiments() -> dict[str, Experiment]:
    """The paper's experiments, each a list of named scenarios (its conditions)."""
    exps = [
        Experiment("scalability", "transport time against swarm size (2, 4, 10, 20 robots)",
                   ("scalability-2", "scalability-4", "scalability-10", "scalability-20")),
        Experiment("adaptability", "10 robots, 2.6 m around corners: ideal, robot failures, goal change",
                   ("adaptability-ideal", "adaptability-failures", "adaptability-goal-change")),
        Experiment("robustness", "rectangle, octagon, triangle at 1x/2x size and 1x/2x mass",
                   _robustness_conditions()),
        Experiment("waypoints", "a sequence of goals in an arena with obstacles", ("waypoints",)),
        Experiment("real-robot", "the paper's e-puck run (5 robots, 2 x 2 m arena), in the fallback",
                   ("real-robot",)),
    ]
    return {e.name: e for e in exps}


def get_experiment(name: str) -> Experiment:
    exps = experiments()
    if name not in exps:
        raise ExperimentError(f"unknown experiment {name!r}; known: {', '.join(exps)}")
    return exps[name]


# Paper's 95 % CI half-widths (grf_controller_spec.md, "Paper results"); the
# means are the scenarios' paper_transport_time_s.
PAPER_CI_HALF_WIDTH_S = {
    "scalability-2": 74.0, "scalability-4": 96.0, "scalability-10": 18.0, "scalability-20": 14.0,
    "adaptability-ideal": 13.0, "adaptability-failures": 21.0, "adaptability-goal-change": 11.0,
    "real-robot": 8.0,
}


# ------------------------------------------------------------------ seeds
def derive_seed(experiment: str, condition: str, run: int) -> int:
    """A 32-bit seed from (experiment, condition, run index): the same on every
    machine, for every number of workers and every backend."""
    key = f"{experiment}/{condition}/{int(run)}".encode()
    return int.from_bytes(hashlib.sha256(key).digest()[:4], "big")


# --------------------------------------------------------------- variants
def _plant_settings() -> type:
    """The plant's settings type, imported when first needed: importing this
    module (``hil --help``, the server) loads no physics (pymunk)."""
    from sim_fallback.plant import PlantSettings
    return PlantSettings


class _Sections(Mapping):
    """Sections a ``--set`` key may belong to, with the dataclass that types it
    (the plant's resolved on first use)."""
    _TYPES = {"controller": lambda: GRFParams, "plant": _plant_settings, "trial": lambda: TrialOptions}

    def __getitem__(self, section: str) -> type:
        return self._TYPES[section]()

    def __iter__(self):
        return iter(self._TYPES)

    def __len__(self) -> int:
        return len(self._TYPES)


SECTIONS: Mapping[str, type] = _Sections()
# Trial options that the sweep itself owns.
_TRIAL_RESERVED = {"seed", "record_path", "progress"}
_CHOICES = {("trial", "neighbour_velocities"): ("commanded", "estimated"),
            ("controller", "saturation"): ("linf", "euclidean"),
            ("controller", "profile"): PROFILES}


# Bounds of every numeric ``--set`` key: (low, high, low open, high open).
# A run with a value outside them is refused before anything runs (a run with
# max_time_s = -1 would otherwise be recorded as a 0 % success).
_BOUNDS: dict[tuple[str, str], tuple[float, float, bool, bool]] = {
    ("controller", "sensing_radius_m"): (0.0, 5.0, True, False),
    ("controller", "horizon_s"): (0.0, 10.0, True, False),
    ("controller", "safezone_m"): (0.0, 2.0, False, False),
    ("controller", "vmax_mps"): (0.0, 1.0, True, False),
    ("controller", "mass"): (0.0, 1e6, True, False),
    ("controller", "n_proposals"): (1, 1000, False, False),
    ("controller", "proposal_std_mps"): (0.0, 1.0, True, False),
    ("controller", "keep_from"): (0.0, 1.0, False, True),
    ("controller", "temperature"): (0.0, 1e6, True, False),
    ("controller", "rho"): (0.0, 1.0, False, False),
    ("controller", "grad_saturation"): (0.0, 1e6, True, False),
    ("controller", "lost_energy"): (0.0, 1e9, False, False),
    ("controller", "push_goal_margin_m"): (0.0, 1.0, False, False),
    ("controller", "collinear_tol"): (0.0, 1e-3, False, True),
    ("controller", "control_rate_hz"): (1.0, 50.0, False, False),
    ("plant", "physics_dt_s"): (0.0, 0.1, True, False),
    ("plant", "traction_force_n"): (0.0, 100.0, True, False),
    ("plant", "traction_torque_nm"): (0.0, 10.0, True, False),
    ("plant", "robot_object_friction"): (0.0, 5.0, False, False),
    ("plant", "robot_robot_friction"): (0.0, 5.0, False, False),
    ("plant", "wall_friction"): (0.0, 5.0, False, False),
    ("plant", "wall_radius_m"): (0.0, 0.1, True, False),
    ("plant", "solver_iterations"): (1, 1000, False, False),
    ("plant", "gravity_mps2"): (0.0, 100.0, True, False),
    ("trial", "max_time_s"): (0.0, 86_400.0, True, False),
    ("trial", "stale_after_s"): (0.0, 10.0, True, False),
    ("trial", "poses_csv_decimals"): (1, 12, False, False),
}


def bounds_of(section: str, name: str) -> tuple[float, float, bool, bool] | None:
    return _BOUNDS.get((section, name))


def _check_bounds(key: str, section: str, name: str, value) -> None:
    b = _BOUNDS.get((section, name))
    if b is None or value is None or isinstance(value, (bool, str)):
        return
    lo, hi, lo_open, hi_open = b
    if value < lo or value > hi or (lo_open and value == lo) or (hi_open and value == hi):
        raise ExperimentError(f"--set {key}: must be in {'(' if lo_open else '['}{lo:g}, {hi:g}"
                              f"{')' if hi_open else ']'}, got {value!r}")


def _fields(section: str) -> dict[str, object]:
    cls = SECTIONS[section]
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        if section == "trial" and f.name in _TRIAL_RESERVED:
            continue
        out[f.name] = hints[f.name]
    return out


def settable_keys() -> dict[str, list[str]]:
    return {s: sorted(_fields(s)) for s in SECTIONS}


def _parse_value(key: str, text: str, tp) -> object:
    optional = False
    args = typing.get_args(tp)
    if args and type(None) in args:      # X | None
        optional = True
        rest = [a for a in args if a is not type(None)]
        tp = rest[0] if len(rest) == 1 else str
    t = text.strip()
    if optional and t.lower() in ("none", "null", ""):
        return None
    if tp is bool:
        low = t.lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ExperimentError(f"--set {key}: expected true or false, got {text!r}")
    if tp is int:
        try:
            return int(t)
        except ValueError:
            raise ExperimentError(f"--set {key}: expected an integer, got {text!r}") from None
    if tp is float:
        try:
            v = float(t)
        except ValueError:
            raise ExperimentError(f"--set {key}: expected a number, got {text!r}") from None
        if not math.isfinite(v):
            raise ExperimentError(f"--set {key}: expected a finite number, got {text!r}")
        return v
    if tp is str:
        return t
    raise ExperimentError(f"--set {key}: cannot be set from the command line")


def parse_settings(items: typing.Iterable[str]) -> dict[str, dict[str, object]]:
    """``["saturation=euclidean", "plant.traction_force_n=1.2"]`` ->
    ``{"controller": {"saturation": "euclidean"}, "plant": {...}}``.

    A key may carry its section (``controller.``, ``plant.``, ``trial.``);
    without one it is looked up in each section (the names do not overlap).
    Values are typed from the dataclass fields and checked by building the
    dataclass, so every error names the key.
    """
    out: dict[str, dict[str, object]] = {}
    for item in items:
        if "=" not in item:
            raise ExperimentError(f"--set {item!r}: expected key=value")
        key, text = item.split("=", 1)
        key = key.strip()
        if "." in key:
            section, name = key.split(".", 1)
            if section not in SECTIONS:
                raise ExperimentError(f"--set {key}: unknown section {section!r}; "
                                      f"use one of {', '.join(SECTIONS)}")
            if name not in _fields(section):
                raise ExperimentError(f"--set {key}: unknown key {name!r} in {section}; "
                                      f"known: {', '.join(sorted(_fields(section)))}")
            sections = [section]
        else:
            name = key
            sections = [s for s in SECTIONS if name in _fields(s)]
            if not sections:
                raise ExperimentError(f"--set {key}: unknown key {key!r}; known: " + "; ".join(
                    f"{s}: {', '.join(k)}" for s, k in settable_keys().items()))
        section = sections[0]
        value = _parse_value(key, text, _fields(section)[name])
        _check_bounds(key, section, name, value)
        choices = _CHOICES.get((section, name))
        if choices and value not in choices:
            raise ExperimentError(f"--set {key}: must be one of {', '.join(choices)}, got {value!r}")
        out.setdefault(section, {})[name] = value
    for section, kv in out.items():   # let the dataclasses check the values
        try:
            SECTIONS[section](**kv)
        except (TypeError, ValueError) as e:
            raise ExperimentError(f"--set {', '.join(kv)}: {e}") from None
    return out


def merge_settings(*parts: dict[str, dict[str, object]]) -> dict[str, dict[str, object]]:
    out: dict[str, dict[str, object]] = {}
    for p in parts:
        for section, kv in p.items():
            out.setdefault(section, {}).update(kv)
    return {s: kv for s, kv in out.items() if kv}


def canonical(settings: dict[str, dict[str, object]]) -> str:
    return json.dumps({s: dict(sorted(kv.items())) for s, kv in sorted(settings.items()) if kv},
                      sort_keys=True, separators=(",", ":"))


def variant_hash(settings: dict[str, dict[str, object]]) -> str:
    """12 hex digits identifying the variant settings (the default: ``{}``)."""
    return hashlib.sha256(canonical(settings).encode()).hexdigest()[:12]


def variant_label(settings: dict[str, dict[str, object]]) -> str:
    items = [f"{k}={v}" for _, kv in sorted(settings.items()) for k, v in sorted(kv.items())]
    return ", ".join(items) if items else "default"


def effective_config(condition: str, settings: dict[str, dict[str, object]]) -> dict:
    """The controller, plant and trial settings a run of ``condition`` gets
    under ``settings`` (the scenario's own controller constants included)."""
    from ..scenarios import get_scenario
    scn = get_scenario(condition)
    params = scn.params.with_(**settings.get("controller", {}))
    plant = _plant_settings()(**settings.get("plant", {}))
    trial = {k: v for k, v in dataclasses.asdict(TrialOptions(**settings.get("trial", {}))).items()
             if k not in _TRIAL_RESERVED}
    if trial["max_time_s"] is None:
        trial["max_time_s"] = scn.max_time_s
    return {"controller": dataclasses.asdict(params), "plant": dataclasses.asdict(plant), "trial": trial}
