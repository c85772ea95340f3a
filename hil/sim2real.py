"""Sim-to-real: how far is the fallback plant from a lab, and a fit that closes it.

Given a recorded trial (its ``poses.csv``, and its ``summary.json`` for the
scenario and seed):

* :func:`closed_loop_runs` starts the fallback plant from the recording's first
  frame with the same controller, seed and goal (and further seeds), and
  :func:`divergence` compares object path, object speed, distance to goal,
  time to first contact and transport time over time;
* :func:`fit_plant` fits the plant constants that decide pushing (traction
  force, object ground friction, robot-object friction) by one-step prediction
  ("teacher forcing"): for every recorded tick with a robot touching the
  object, a plant is put in the recorded state (poses, and velocities from the
  previous frame), given the wheel commands the controller gave on that tick
  (the controller replayed open loop on the recorded poses with the trial's
  seed, as the trial computed them) and stepped one tick; the loss is the
  distance between predicted and recorded next poses, minimised with
  scipy.optimize (Nelder-Mead in log space).  Unlike comparing whole closed-loop
  runs, this loss is deterministic and does not drown in the controller's chaos.
* per-robot wheel factors are not fitted here: ``hil calibrate robots`` measures
  them with a driving routine made for it; a fit can take them as given
  (``wheel_factors``).

Identifiability (measured, see README "Sim-to-real"): while robots push the
object quasi-statically, the recording decides the ratio of traction force to
ground friction, not each alone, so one of the two should be fixed from a
measurement (``fixed={"object_friction": 0.35}``, e.g. from a spring-scale pull
of the object) while the other is fitted.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from sim_fallback.plant import Plant, PlantSettings

from .clock import SimClock
from .fallback import DirectPlantIO, build_plant, with_constants
from .model import Frame, outline_segments, transform
from .scenarios import Scenario, get_scenario
from .sources.base import BodyMap
from .sources.motive_csv import MotiveCsvSource
from .trial import TOUCH_DISTANCE_M, TrialOptions, TrialRunner, object_points_distance

TICK_S = 0.1
# The constants the fit can change, with their bounds (SI units; frictions are coefficients).
FIT_PARAMS = {
    "traction_force_n": (0.1, 10.0),
    "object_friction": (0.02, 2.0),
    "robot_object_friction": (0.0, 2.0),
}


class Sim2RealError(ValueError):
    """A recording or setting that cannot be used; the message names it."""


@dataclass
class Recording:
    """A recorded trial resampled to the 10 Hz tick: poses per tick."""

    path: Path
    t: np.ndarray            # (T,) s from the first frame
    robots: np.ndarray       # (T, N, 3) x, y, yaw
    obj: np.ndarray          # (T, 3)
    names: list[str]
    seed: int
    scenario: str | None
    summary: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return self.robots.shape[1]


def _wrap(a):
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def load_recording(path: str | Path, body_map: BodyMap | None = None) -> Recording:
    """A trial folder (``poses.csv`` and ``summary.json``) or a poses CSV."""
    path = Path(path)
    folder = path if path.is_dir() else path.parent
    csv = path / "poses.csv" if path.is_dir() else path
    if not csv.is_file():
        raise Sim2RealError(f"{csv}: no such file (a recording is a trial folder with poses.csv, "
                            "or a poses CSV)")
    summary: dict = {}
    sp = folder / "summary.json"
    if sp.is_file():
        try:
            summary = json.loads(sp.read_text())
        except (OSError, ValueError) as e:
            raise Sim2RealError(f"{sp}: not a readable JSON summary ({e})") from None
    try:
        with MotiveCsvSource(csv) as src:
            names_all = list(src.metadata.rigid_bodies)
            if body_map is None:
                body_map = BodyMap.from_dict({n: n for n in names_all})
            frames = [body_map.apply(f) for f in src]
    except Sim2RealError:
        raise
    except (OSError, ValueError) as e:
        raise Sim2RealError(f"{csv}: {e}") from None
    robots = sorted((r for r in body_map.roles if r != "object" and r[:1] == "r" and r[1:].isdigit()),
                    key=lambda r: int(r[1:]))
    if "object" not in body_map.roles or not robots:
        raise Sim2RealError(f"{csv}: the recording needs bodies r0..rN and object "
                            f"(recorded: {names_all}); give a body map")
    rows_t, rows_r, rows_o = [], [], []
    for f in frames:
        if all(r in f.bodies and f.bodies[r].valid for r in robots + ["object"]):
            rows_t.append(f.t)
            rows_r.append([(f.bodies[r].x, f.bodies[r].y, f.bodies[r].yaw) for r in robots])
            ob = f.bodies["object"]
            rows_o.append((ob.x, ob.y, ob.yaw))
    if len(rows_t) < 3:
        raise Sim2RealError(f"{csv}: fewer than 3 frames with every body tracked")
    t = np.asarray(rows_t) - rows_t[0]
    if np.median(np.diff(t)) < 0.9 * TICK_S:
        # a denser take (a Motive export): the last frame at or before each tick time
        ticks = np.arange(0.0, t[-1] + 1e-9, TICK_S)
        idx = np.searchsorted(t, ticks + 1e-6, side="right") - 1
    else:
        # a trial's own record, one row per tick: keep its times (a wall-clock tick jitters)
        ticks, idx = t, np.arange(len(t))
    seed = summary.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise Sim2RealError(f"{sp}: seed must be an integer, got {seed!r}")
    return Recording(csv, ticks, np.asarray(rows_r)[idx], np.asarray(rows_o)[idx], robots, seed,
                     summary.get("scenario"), summary)


def scenario_for(rec: Recording, scn: Scenario | None = None) -> Scenario:
    """The recording's scenario (named in its summary unless given), started where it started."""
    if scn is None:
        if not rec.scenario:
            raise Sim2RealError(f"{rec.path}: the recording names no scenario: give --scenario")
        try:
            scn = get_scenario(rec.scenario)
        except (KeyError, ValueError) as e:
            raise Sim2RealError(f"{rec.path}: scenario {rec.scenario!r}: {e}") from None
    return replace(scn, n_robots=rec.n, object_pose=tuple(float(v) for v in rec.obj[0]))


def constants_of(scn: Scenario, settings: PlantSettings) -> dict:
    return {"traction_force_n": settings.traction_force_n, "object_friction": scn.obj.friction,
            "robot_object_friction": settings.robot_object_friction}


# ----------------------------------------------------------------- commands
class _CaptureIO:
    """Robot I/O that keeps the commands (the recording moves nothing)."""

    def __init__(self, n: int):
        self.commands: list[np.ndarray] = []
        self._lost = np.zeros(n, bool)

    def command(self, steps):
        self.commands.append(np.array(steps, float))

    def stop_all(self):
        pass

    def lost(self):
        return self._lost

    def close(self):
        pass


def commanded_steps(rec: Recording, scn: Scenario, calibration=None) -> np.ndarray:
    """(T, N, 2) wheel commands the controller gives on each recorded tick (open-loop
    replay of the recording with the trial's seed)."""
    scn = scenario_for(rec, scn)
    clock = SimClock(TICK_S)
    k = {"i": 0}

    def frames() -> Frame | None:
        i = k["i"]
        if i >= len(rec.t):
            return None
        k["i"] = i + 1
        from .model import BodyPose
        bodies = {nm: BodyPose(*map(float, rec.robots[i, j])) for j, nm in enumerate(rec.names)}
        bodies["object"] = BodyPose(*map(float, rec.obj[i]))
        return Frame(float(rec.t[i]), bodies)

    io = _CaptureIO(rec.n)
    opts = TrialOptions(seed=rec.seed, stop_on_delivery=False, max_time_s=float("inf"))
    TrialRunner(scn, frames, io, clock, opts, [f"r{i}" for i in range(rec.n)], calibration).run()
    cmds = np.zeros((len(rec.t), rec.n, 2))
    m = min(len(io.commands), len(rec.t))
    if m:
        cmds[:m] = np.asarray(io.commands[:m])
    return cmds


def contact_ticks(rec: Recording, scn: Scenario, margin_m: float = TOUCH_DISTANCE_M) -> np.ndarray:
    """Ticks (with a previous and a next frame) on which a robot touches the object."""
    out = []
    for k in range(1, len(rec.t) - 1):
        seg = outline_segments(transform(scn.obj.outline, *rec.obj[k]))
        if (object_points_distance(rec.robots[k, :, :2], seg) < margin_m).any():
            out.append(k)
    return np.asarray(out, int)


# ----------------------------------------------------------- one-step loss
def _prime(plant: Plant, rec: Recording, k: int) -> None:
    """Give the plant the recorded velocities at tick k (backward difference)."""
    dt = max(float(rec.t[k] - rec.t[k - 1]), 1e-3)
    vo = (rec.obj[k] - rec.obj[k - 1]) / dt
    plant.object_body.velocity = (float(vo[0]), float(vo[1]))
    plant.object_body.angular_velocity = float(_wrap(rec.obj[k, 2] - rec.obj[k - 1, 2]) / dt)
    for i, b in enumerate(plant.robot_bodies):
        d = rec.robots[k, i] - rec.robots[k - 1, i]
        b.velocity = (float(d[0] / dt), float(d[1] / dt))
        b.angular_velocity = float(_wrap(d[2]) / dt)


def one_step_residuals(rec: Recording, cmds: np.ndarray, scn: Scenario, settings: PlantSettings,
                       ticks: Sequence[int], wheel_factors: np.ndarray | None = None) -> np.ndarray:
    """Per tick: squared error (m^2) of the predicted object pose (yaw weighted by the
    object's size) plus a fifth of the robots' squared position errors."""
    scn = scenario_for(rec, scn)
    r_obj = float(np.hypot(*scn.obj.outline.T).mean())
    out = np.empty(len(ticks))
    for j, k in enumerate(ticks):
        # the tick as long as it really was (a wall-clock tick jitters), in 5 physics steps
        step_s = min(max(float(rec.t[k + 1] - rec.t[k]), 0.02), 0.5)
        p = Plant(scn.arena, scn.obj, tuple(rec.obj[k]), rec.robots[k], scn.robot_spec,
                  replace(settings, physics_dt_s=step_s / 5), wheel_factors=wheel_factors)
        _prime(p, rec, k)
        p.set_all_wheel_speeds(cmds[k])
        p.step(step_s)
        x, y, a = p.object_state()
        e = ((x - rec.obj[k + 1, 0]) ** 2 + (y - rec.obj[k + 1, 1]) ** 2
             + (r_obj * _wrap(a - rec.obj[k + 1, 2])) ** 2)
        rs = p.robot_states()
        e += 0.2 * float(np.sum((rs[:, :2] - rec.robots[k + 1, :, :2]) ** 2))
        out[j] = e
    return out


@dataclass
class FitResult:
    constants: dict                 # every fitted and fixed constant
    fitted: list[str]
    loss: float                     # mean one-step squared error (m^2) at the fit
    loss_start: float               # at the starting constants
    evaluations: int
    ticks: int
    wheel_factors: list | None = None

    def as_dict(self) -> dict:
        return {"constants": self.constants, "fitted": self.fitted, "loss_m2": self.loss,
                "loss_start_m2": self.loss_start, "evaluations": self.evaluations,
                "ticks": self.ticks, "wheel_factors": self.wheel_factors}


def fit_plant(recs: Sequence[Recording], scn: Scenario | None = None,
              settings: PlantSettings = PlantSettings(), fixed: dict | None = None,
              params: Sequence[str] = tuple(FIT_PARAMS), max_evals: int = 150,
              max_ticks: int = 400, progress: Callable[[int, float], None] | None = None,
              wheel_factors: Sequence[np.ndarray | None] | None = None,
              calibration=None) -> FitResult:
    """Fit ``params`` (names from FIT_PARAMS) to one or more recordings of the same lab."""
    from scipy.optimize import minimize

    fixed = dict(fixed or {})
    for name in list(params) + list(fixed):
        if name not in FIT_PARAMS:
            raise Sim2RealError(f"unknown plant constant {name!r} (one of {', '.join(FIT_PARAMS)})")
    for name, v in fixed.items():
        lo, hi = FIT_PARAMS[name]
        if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
            raise Sim2RealError(f"fixed {name}={v!r}: must be a number in [{lo}, {hi}]")
    free = [p for p in params if p not in fixed]
    if not free:
        raise Sim2RealError("nothing to fit: every constant is fixed")
    prepared = []
    for i, rec in enumerate(recs):
        s = scenario_for(rec, scn)
        ticks = contact_ticks(rec, s)
        if len(ticks) > max_ticks:      # evenly thinned: cost bounded, whole trial covered
            ticks = ticks[np.linspace(0, len(ticks) - 1, max_ticks).round().astype(int)]
        wf = None if wheel_factors is None else wheel_factors[i]
        prepared.append((rec, commanded_steps(rec, s, calibration), s, ticks, wf))
    n_ticks = sum(len(p[3]) for p in prepared)
    if n_ticks == 0:
        raise Sim2RealError("no recorded tick has a robot touching the object: nothing decides "
                            "pushing in these recordings")
    start = {**constants_of(prepared[0][2], settings), **fixed}

    def loss_of(c: dict) -> float:
        total = 0.0
        for rec, cmds, s, ticks, wf in prepared:
            s2, st2 = with_constants(s, settings, c)
            total += float(one_step_residuals(rec, cmds, s2, st2, ticks, wf).sum())
        return total / n_ticks

    lo = np.log([max(FIT_PARAMS[p][0], 1e-3) for p in free])
    hi = np.log([FIT_PARAMS[p][1] for p in free])
    evals = {"n": 0}

    def objective(z):
        z = np.clip(z, lo, hi)
        c = {**start, **dict(zip(free, np.exp(z)))}
        v = loss_of(c)
        evals["n"] += 1
        if progress:
            progress(evals["n"], v)
        return v * 1e6          # mm^2: keeps Nelder-Mead's tolerances meaningful

    z0 = np.log([max(start[p], 1e-3) for p in free])
    loss0 = objective(z0) / 1e6
    res = minimize(objective, z0, method="Nelder-Mead",
                   options={"xatol": 0.005, "fatol": 1e-4, "maxfev": max_evals,
                            "initial_simplex": np.vstack([z0] + [z0 + 0.25 * np.eye(len(z0))[i]
                                                                  for i in range(len(z0))])})
    z = np.clip(res.x, lo, hi)
    fitted = {**start, **{p: float(v) for p, v in zip(free, np.exp(z))}}
    return FitResult(fitted, free, float(res.fun) / 1e6, loss0, evals["n"], n_ticks)


# -------------------------------------------------------------- closed loop
@dataclass
class SimRun:
    seed: int
    t: np.ndarray
    obj: np.ndarray                 # (T, 3)
    distance_m: np.ndarray
    speed_mps: np.ndarray
    first_contact_s: float | None
    transport_time_s: float | None


def recorded_run(rec: Recording, scn: Scenario) -> SimRun:
    s = scenario_for(rec, scn)
    goal = np.asarray(s.goals[-1])
    dist = np.hypot(*(rec.obj[:, :2] - goal).T)
    speed = np.r_[0.0, np.hypot(*np.diff(rec.obj[:, :2], axis=0).T) / np.maximum(np.diff(rec.t), 1e-3)]
    touch = contact_ticks(rec, s)
    tt = rec.summary.get("transport_time_s")
    return SimRun(rec.seed, rec.t, rec.obj, dist, speed,
                  float(rec.t[touch[0]]) if len(touch) else rec.summary.get("time_to_first_contact_s"),
                  tt if isinstance(tt, (int, float)) else None)


def closed_loop_runs(rec: Recording, scn: Scenario | None = None,
                     settings: PlantSettings = PlantSettings(), seeds: Sequence[int] | None = None,
                     max_time_s: float | None = None, wheel_factors: np.ndarray | None = None,
                     progress: Callable[[int], None] | None = None) -> list[SimRun]:
    """The fallback from the recording's first frame; the recording's seed first."""
    s = scenario_for(rec, scn)
    seeds = [rec.seed] if seeds is None else list(seeds)
    horizon = max_time_s if max_time_s is not None else max(float(rec.t[-1]) * 1.5, 60.0)
    runs = []
    for j, seed in enumerate(seeds):
        plant = build_plant(s, seed, settings, robot_poses=rec.robots[0], wheel_factors=wheel_factors)
        objs, ts = [], []

        def frames(plant=plant, objs=objs, ts=ts):
            f = plant.frame()
            ob = f.bodies["object"]
            objs.append((ob.x, ob.y, ob.yaw))
            ts.append(f.t)
            return f

        res = TrialRunner(s, frames, DirectPlantIO(plant), SimClock(TICK_S, plant.step),
                          TrialOptions(seed=seed, max_time_s=horizon)).run()
        obj = np.asarray(objs)
        goal = np.asarray(s.goals[-1])
        speed = np.r_[0.0, np.hypot(*np.diff(obj[:, :2], axis=0).T) / TICK_S]
        runs.append(SimRun(seed, np.asarray(ts), obj, np.hypot(*(obj[:, :2] - goal).T), speed,
                           res.time_to_first_contact_s, res.transport_time_s))
        if progress:
            progress(j + 1)
    return runs


def divergence(real: SimRun, sims: Sequence[SimRun]) -> dict:
    """Per-time divergence of each simulated run from the recording, and scalar gaps."""
    t = real.t
    rows = []
    for s in sims:
        m = min(len(t), len(s.t))
        rows.append({
            "seed": s.seed,
            "object_path_error_m": np.hypot(*(s.obj[:m, :2] - real.obj[:m, :2]).T),
            "distance_gap_m": s.distance_m[:m] - real.distance_m[:m],
        })
    def gap(a, b):
        return None if a is None or b is None else float(a - b)
    return {
        "per_run": rows,
        "transport_time_s": {"recorded": real.transport_time_s,
                             "sim": [s.transport_time_s for s in sims]},
        "time_to_first_contact_s": {"recorded": real.first_contact_s,
                                    "sim": [s.first_contact_s for s in sims]},
        "transport_gap_s": [gap(s.transport_time_s, real.transport_time_s) for s in sims],
        "first_contact_gap_s": [gap(s.first_contact_s, real.first_contact_s) for s in sims],
        "mean_object_speed_mps": {"recorded": float(real.speed_mps.mean()),
                                  "sim": [float(s.speed_mps.mean()) for s in sims]},
    }
