"""Sim-to-real: how far is the fallback plant from a lab, and a fit that closes it.

Given a recorded trial (its ``poses.csv``, and its ``summary.json`` for the
scenario and seed):

* :func:`closed_loop_runs` starts the fallback plant from the recording's first
  frame with the same controller, seed and goal (and further seeds);
* :func:`fit_plant` fits the plant constants that decide pushing (traction
  force, object ground friction, robot-object friction) by one-step prediction
  ("teacher forcing"): for every recorded tick with a robot touching the
  object, a plant is put in the recorded state (poses, and velocities from the
  previous frame), given the wheel commands the controller gave on that tick
  (the controller replayed open loop on the recorded poses with the trial's
  seed, profile and control rate, as the trial computed them) and stepped one
  tick; the loss is the distance between predicted and recorded next poses,
  minimised with scipy.optimize (Nelder-Mead in log space).  Unlike comparing
  whole closed-loop runs, this loss is deterministic and does not drown in the
  controller's chaos.
* timing: a tick's command reaches the robots later than the pose it was
  computed from (the pose's age, the controller's time, the radio's latency);
  the one-step model runs the previous tick's command for that long first
  (``latency_s``, given or fitted: :func:`fit_latency`).  Without it the
  delays are read as contact friction.
* per-robot wheel factors are not fitted here: ``hil calibrate robots`` measures
  them with a driving routine made for it; a fit can take them as given
  (``wheel_factors``).

Identifiability (measured, see README "Sim-to-real"): while robots push the
object quasi-statically, the recording decides the ratio of traction force to
ground friction, not each alone; the object's acceleration when few robots
push (k F - mu m g over the moving mass) decides each.  :func:`sensitivity`
shows how sharply a set of recordings decides each constant.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from sim_fallback.plant import Plant, PlantSettings

from .builder import build_fallback, control_period_s, make_runner, sim_clock
from .fallback import with_constants
from .limits import TICK_PERIOD_S
from .model import Frame, outline_segments, transform
from .scenarios import Scenario, get_scenario
from .sources.base import BodyMap
from .sources.motive_csv import MotiveCsvSource
from .trial import TOUCH_DISTANCE_M, TrialOptions, object_points_distance

TICK_S = TICK_PERIOD_S        # a recording without a controller profile: the default rate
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
    profile: str | None = None       # the controller profile the trial ran (summary's controller_profile)
    period_s: float = TICK_S         # the trial's control period (summary's control_rate_hz)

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
        if not isinstance(summary, dict):
            raise Sim2RealError(f"{sp}: not a trial summary (a JSON object)")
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
    recorded = set(names_all)
    present = {role for name, role in body_map.as_dict().items() if name in recorded}
    # the trial's robots: a trial may drive a subset of the lab's robots
    robots = sorted((r for r in present if r != "object" and r[:1] == "r" and r[1:].isdigit()),
                    key=lambda r: int(r[1:]))
    if "object" not in present or not robots:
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
    profile, period = _controller_of(summary, sp)
    t = np.asarray(rows_t) - rows_t[0]
    if np.median(np.diff(t)) < 0.9 * period:
        # a denser take (a Motive export): the last frame at or before each tick time
        ticks = np.arange(0.0, t[-1] + 1e-9, period)
        idx = np.searchsorted(t, ticks + 1e-6, side="right") - 1
    else:
        # a trial's own record, one row per tick: keep its times (a wall-clock tick jitters)
        ticks, idx = t, np.arange(len(t))
    seed = summary.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise Sim2RealError(f"{sp}: seed must be an integer, got {seed!r}")
    return Recording(csv, ticks, np.asarray(rows_r)[idx], np.asarray(rows_o)[idx], robots, seed,
                     summary.get("scenario"), summary, profile, period)


def _controller_of(summary: dict, sp: Path) -> tuple[str | None, float]:
    """The recorded controller profile and control period (the trial record's
    ``controller_profile`` and ``control_rate_hz``); a record without them (older
    trials, a bare CSV): no profile (the scenario's) and the profile's rate, else 10 Hz."""
    from .grf_controller import PROFILE_CONSTANTS, PROFILES
    profile = summary.get("controller_profile")
    if profile is not None and profile not in PROFILES:
        raise Sim2RealError(f"{sp}: controller_profile must be one of {', '.join(PROFILES)}, "
                            f"got {profile!r}")
    rate = summary.get("control_rate_hz")
    if rate is None:
        rate = PROFILE_CONSTANTS[profile]["control_rate_hz"] if profile else 1.0 / TICK_S
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not (1.0 <= rate <= 50.0):
        raise Sim2RealError(f"{sp}: control_rate_hz must be a number in [1, 50], got {rate!r}")
    return profile, 1.0 / float(rate)


def scenario_for(rec: Recording, scn: Scenario | None = None) -> Scenario:
    """The recording's scenario (named in its summary unless given), started where it started."""
    if scn is None:
        if not rec.scenario:
            raise Sim2RealError(f"{rec.path}: the recording names no scenario: give --scenario")
        try:
            scn = get_scenario(rec.scenario)
        except (KeyError, ValueError) as e:
            raise Sim2RealError(f"{rec.path}: scenario {rec.scenario!r}: {e}") from None
    params = scn.params
    if rec.profile is not None and rec.profile != params.profile:
        params = params.with_(profile=rec.profile)        # the profile's constants, as the trial ran
    rate = round(1.0 / rec.period_s, 6)
    if abs(params.control_rate_hz - rate) > 1e-6:
        params = params.with_(control_rate_hz=rate)        # the fallback ticks at the trial's rate
    return replace(scn, n_robots=rec.n, params=params,
                   object_pose=tuple(float(v) for v in rec.obj[0]))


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
    clock = sim_clock(rec.period_s)         # the recording's own rate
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
    if calibration is not None and len(calibration) != rec.n:
        # the lab's calibration (every configured robot, r0.. in order): the trial's robots'
        calibration = [calibration[int(r[1:])] for r in rec.names]
    make_runner(scn, frames, io, clock, opts, rec.names, calibration).run()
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


def _place(plant: Plant, rec: Recording, k: int) -> None:
    """Put every body at its recorded pose of tick k, keeping the plant's velocities."""
    space = plant.space
    ob = plant.object_body
    ob.position, ob.angle = (float(rec.obj[k, 0]), float(rec.obj[k, 1])), float(rec.obj[k, 2])
    space.reindex_shapes_for_body(ob)
    for i, (b, c) in enumerate(zip(plant.robot_bodies, plant.control_bodies)):
        x, y, a = (float(v) for v in rec.robots[k, i])
        b.position, b.angle = (x, y), a
        c.position, c.angle = (x, y), a
        space.reindex_shapes_for_body(b)


def advance_with_latency(plant: Plant, previous: np.ndarray, command: np.ndarray, step_s: float,
                         latency_s: float, max_dt_s: float) -> None:
    """Step ``plant`` one control tick of ``step_s`` whose new wheel ``command`` reaches
    the robots ``latency_s`` late: the ``previous`` command runs until then.  Physics
    steps of at most ``max_dt_s``, as many as each part needs (20 ms steps on a 20 ms
    latency are the lab twin's own grid)."""
    lat = min(max(float(latency_s), 0.0), step_s)
    for steps, dur in ((previous, lat), (command, step_s - lat)):
        if dur <= 1e-9:
            continue
        n = max(1, math.ceil(dur / max_dt_s - 1e-9))
        plant.settings = replace(plant.settings, physics_dt_s=dur / n)
        plant.set_all_wheel_speeds(steps)
        plant.step(dur)


def one_step_residuals(rec: Recording, cmds: np.ndarray, scn: Scenario, settings: PlantSettings,
                       ticks: Sequence[int], wheel_factors: np.ndarray | None = None,
                       latency_s: float = 0.0, warmup: bool = True) -> np.ndarray:
    """Per tick: squared error (m^2) of the predicted object pose (yaw weighted by the
    object's size) plus a fifth of the robots' squared position errors.

    The plant starts in the recorded state at tick k: its poses, and (``warmup``) the
    velocities the model itself reaches over tick k - 1 started from that tick's
    recorded poses, else differences of the frames k - 1 and k.  The command of tick k
    reaches the robots ``latency_s`` into the tick (pose age, the controller's time and
    the radio's latency), the command of tick k - 1 running until then."""
    scn = scenario_for(rec, scn)
    r_obj = float(np.hypot(*scn.obj.outline.T).mean())
    out = np.empty(len(ticks))
    for j, k in enumerate(ticks):
        # the tick as long as it really was (a wall-clock tick jitters)
        step_s = min(max(float(rec.t[k + 1] - rec.t[k]), 0.02), 0.5)
        if warmup and k >= 2:
            # the velocities at tick k: the model's own, from the recorded tick before
            # (its poses and commands), the bodies then put at their recorded poses
            p = Plant(scn.arena, scn.obj, tuple(rec.obj[k - 1]), rec.robots[k - 1], scn.robot_spec,
                      settings, wheel_factors=wheel_factors)
            _prime(p, rec, k - 1)
            prev_s = min(max(float(rec.t[k] - rec.t[k - 1]), 0.02), 0.5)
            advance_with_latency(p, cmds[k - 2], cmds[k - 1], prev_s, latency_s, settings.physics_dt_s)
            _place(p, rec, k)
        else:
            p = Plant(scn.arena, scn.obj, tuple(rec.obj[k]), rec.robots[k], scn.robot_spec,
                      settings, wheel_factors=wheel_factors)
            _prime(p, rec, k)
        advance_with_latency(p, cmds[k - 1] if k > 0 else cmds[k], cmds[k], step_s, latency_s,
                             settings.physics_dt_s)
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
    latency_s: float = 0.0          # the command latency the one-step model used
    latency_fitted: bool = False
    sensitivity: dict | None = None  # see :func:`sensitivity`
    robust_scale_m2: float | None = None   # the Cauchy loss's c^2 (None: mean squared error)

    def as_dict(self) -> dict:
        return {"constants": self.constants, "fitted": self.fitted, "loss_m2": self.loss,
                "loss_start_m2": self.loss_start, "evaluations": self.evaluations,
                "ticks": self.ticks, "wheel_factors": self.wheel_factors,
                "command_latency_s": self.latency_s, "command_latency_fitted": self.latency_fitted,
                "sensitivity": self.sensitivity, "robust_scale_m2": self.robust_scale_m2}


LATENCY_MAX_S = 0.1     # a command later than this is a broken link, not a latency
# The robust loss's scale: this many times the median one-step error.  A lab's ticks have
# a heavy tail (a radio stall holds a command 80-300 ms, a late tick under load): on the
# twin the worst 5 % of ticks made 50-97 % of the plain mean and decided the fit.
ROBUST_FACTOR = 10.0


@dataclass
class _Prepared:
    """The recordings of a fit with their commands and the ticks that decide pushing."""
    items: list                       # (rec, cmds, scenario, ticks, wheel_factors)
    settings: PlantSettings
    start: dict
    n_ticks: int
    warmup: bool = True
    # robust loss: per tick c^2 log(1 + e / c^2) (Cauchy) with this c^2 (m^2); None: the mean
    scale_m2: float | None = None

    def residuals(self, c: dict, latency_s: float) -> np.ndarray:
        out = []
        for rec, cmds, s, ticks, wf in self.items:
            s2, st2 = with_constants(s, self.settings, c)
            out.append(one_step_residuals(rec, cmds, s2, st2, ticks, wf, latency_s, self.warmup))
        return np.concatenate(out)

    def loss(self, c: dict, latency_s: float) -> float:
        e = self.residuals(c, latency_s)
        if self.scale_m2 is None:
            return float(e.mean())
        c2 = self.scale_m2
        return float(np.mean(c2 * np.log1p(e / c2)))

    def robust(self, c: dict, latency_s: float, factor: float = ROBUST_FACTOR) -> float:
        """Switch to the robust loss, its scale ``factor`` x the median tick error at ``c``."""
        self.scale_m2 = max(factor * float(np.median(self.residuals(c, latency_s))), 1e-12)
        return self.scale_m2


def prepare_fit(recs: Sequence[Recording], scn: Scenario | None = None,
                settings: PlantSettings = PlantSettings(), fixed: dict | None = None,
                max_ticks: int = 400, wheel_factors: Sequence[np.ndarray | None] | None = None,
                calibration=None) -> _Prepared:
    """Commands (open-loop replay) and contact ticks of each recording, thinned to
    ``max_ticks`` per recording; starting constants from ``settings`` and ``fixed``."""
    items = []
    for i, rec in enumerate(recs):
        s = scenario_for(rec, scn)
        ticks = contact_ticks(rec, s)
        if len(ticks) > max_ticks:      # evenly thinned: cost bounded, whole trial covered
            ticks = ticks[np.linspace(0, len(ticks) - 1, max_ticks).round().astype(int)]
        wf = None if wheel_factors is None else wheel_factors[i]
        items.append((rec, commanded_steps(rec, s, calibration), s, ticks, wf))
    n_ticks = sum(len(p[3]) for p in items)
    if n_ticks == 0:
        raise Sim2RealError("no recorded tick has a robot touching the object: nothing decides "
                            "pushing in these recordings")
    start = {**constants_of(items[0][2], settings), **dict(fixed or {})}
    return _Prepared(items, settings, start, n_ticks)


def _check_names(params, fixed) -> list[str]:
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
    return free


def fit_latency(prep: _Prepared, c: dict, max_s: float = LATENCY_MAX_S,
                count: Callable[[float], None] | None = None) -> float:
    """The command latency (s) that best explains the recordings at constants ``c``
    (bounded scalar search, to 2 ms)."""
    from scipy.optimize import minimize_scalar

    def f(lat):
        v = prep.loss(c, float(lat))
        if count:
            count(v)
        return v * 1e6
    res = minimize_scalar(f, bounds=(0.0, max_s), method="bounded", options={"xatol": 0.002, "maxiter": 20})
    return float(res.x)


def _search_axes(free: Sequence[str]) -> tuple[np.ndarray, np.ndarray, int | None]:
    """The search runs in coordinates u with log constants z = M u: each constant's log,
    except that traction and ground friction (when both are free) become their
    (half log) product and ratio.  The ratio decides whether k robots move the object
    (sharp); the product only the transients (a long shallow valley, in which a
    simplex on the raw axes stalls).  Initial steps: 25 %, the product 20 %, the ratio 5 %.
    Returns (M, initial steps, the product's axis or None)."""
    n = len(free)
    M = np.eye(n)
    steps = np.full(n, 0.25)
    scale_axis = None
    if "traction_force_n" in free and "object_friction" in free:
        i, j = free.index("traction_force_n"), free.index("object_friction")
        M[i, i], M[i, j], M[j, i], M[j, j] = 1.0, 1.0, 1.0, -1.0
        steps[i], steps[j] = 0.2, 0.05
        scale_axis = i
    return M, steps, scale_axis


@dataclass
class _Search:
    """The constants' search in the coordinates of :func:`_search_axes`, within
    the bounds of FIT_PARAMS; every loss it evaluates goes to ``count``."""

    prep: _Prepared
    free: list[str]
    count: Callable[[float], None]
    loss0: float = 0.0

    def __post_init__(self) -> None:
        self.M, self.steps, self.scale_axis = _search_axes(self.free)
        self.lo = np.log([max(FIT_PARAMS[p][0], 1e-3) for p in self.free])
        self.hi = np.log([FIT_PARAMS[p][1] for p in self.free])

    def start_u(self) -> np.ndarray:
        z0 = np.log([max(self.prep.start[p], 1e-3) for p in self.free])
        return np.linalg.inv(self.M) @ z0

    def constants(self, u) -> dict:
        z = np.clip(self.M @ np.asarray(u, float), self.lo, self.hi)
        return {**self.prep.start, **dict(zip(self.free, np.exp(z)))}

    def nelder_mead(self, u_from, budget: int, lat: float) -> tuple[np.ndarray, float]:
        """A simplex from ``u_from`` (at most ``budget`` evaluations): (u, loss)."""
        from scipy.optimize import minimize
        n = len(self.free)

        def objective(u):
            v = self.prep.loss(self.constants(u), lat)
            self.count(v)
            return v * 1e6          # mm^2: keeps Nelder-Mead's tolerances meaningful
        simplex = np.vstack([u_from] + [u_from + self.steps[i] * np.eye(n)[i] for i in range(n)])
        res = minimize(objective, u_from, method="Nelder-Mead",
                       options={"xatol": 0.003, "fatol": max(1e-4 * self.loss0 * 1e6, 1e-9),
                                "maxfev": max(budget, n + 2), "initial_simplex": simplex})
        return self.polish_scale(np.asarray(res.x, float), float(res.fun) / 1e6, lat)

    def polish_scale(self, u, best: float, lat: float) -> tuple[np.ndarray, float]:
        """A line search along the product (the weakest direction) from the simplex's end."""
        if self.scale_axis is None:
            return u, best
        from scipy.optimize import minimize_scalar
        k = self.scale_axis

        def f(x):
            uu = u.copy()
            uu[k] = x
            v = self.prep.loss(self.constants(uu), lat)
            self.count(v)
            return v
        x0 = u[k]
        r = minimize_scalar(f, bounds=(x0 - 0.3, x0 + 0.3), method="bounded",
                            options={"xatol": 0.004, "maxiter": 14})
        if r.fun < best:
            u = u.copy()
            u[k] = r.x
            return u, float(r.fun)
        return u, best


def _check_latency(latency_s) -> None:
    if latency_s is not None and not (isinstance(latency_s, (int, float)) and math.isfinite(latency_s)
                                      and 0.0 <= latency_s <= LATENCY_MAX_S):
        raise Sim2RealError(f"command latency {latency_s!r}: must be 0..{LATENCY_MAX_S} s")


def fit_plant(recs: Sequence[Recording], scn: Scenario | None = None,
              settings: PlantSettings = PlantSettings(), fixed: dict | None = None,
              params: Sequence[str] = tuple(FIT_PARAMS), max_evals: int = 150,
              max_ticks: int = 400, progress: Callable[[int, float], None] | None = None,
              wheel_factors: Sequence[np.ndarray | None] | None = None,
              calibration=None, latency_s: float | None = None,
              with_sensitivity: bool = False, robust: bool = True) -> FitResult:
    """Fit ``params`` (names from FIT_PARAMS) to one or more recordings of the same lab.

    ``latency_s``: the command latency of the one-step model (s); None fits it too
    (a bounded search at the starting constants, then at the fitted ones, each
    followed by the constants' fit).  ``robust``: the Cauchy loss (scale ROBUST_FACTOR
    x the median tick error at the start) instead of the mean squared error."""
    fixed = dict(fixed or {})
    free = _check_names(params, fixed)
    _check_latency(latency_s)
    prep = prepare_fit(recs, scn, settings, fixed, max_ticks, wheel_factors, calibration)
    start = prep.start
    period = min(r.period_s for r in recs)
    evals = {"n": 0}

    def count(v):
        evals["n"] += 1
        if progress:
            progress(evals["n"], v)

    search = _Search(prep, free, count)
    if robust:
        prep.robust(start, 0.03 if latency_s is None else latency_s)
        count(0.0)
    lat = latency_s
    if lat is None:
        lat = fit_latency(prep, start, min(LATENCY_MAX_S, period), count)
    search.loss0 = loss0 = prep.loss(start, lat)
    count(loss0)
    budget = max_evals if latency_s is not None else max(max_evals * 2 // 3, 10)
    u, best = search.nelder_mead(search.start_u(), budget, lat)
    if latency_s is None:
        # the latency again at the fitted constants; the constants again if it moved
        lat2 = fit_latency(prep, search.constants(u), min(LATENCY_MAX_S, period), count)
        if abs(lat2 - lat) > 0.003:
            lat = lat2
            u, best = search.nelder_mead(u, max(max_evals - evals["n"], 10), lat)
    z = np.clip(search.M @ u, search.lo, search.hi)
    fitted = {**start, **{p: float(v) for p, v in zip(free, np.exp(z))}}
    sens = sensitivity(prep, fitted, free, lat, count) if with_sensitivity else None
    return FitResult(fitted, free, best, loss0, evals["n"], prep.n_ticks,
                     latency_s=float(lat), latency_fitted=latency_s is None, sensitivity=sens,
                     robust_scale_m2=prep.scale_m2)


def sensitivity(prep: _Prepared, c: dict, free: Sequence[str], latency_s: float,
                count: Callable[[float], None] | None = None, h: float = 0.05) -> dict:
    """How sharply the recordings decide each fitted constant: the one-step loss's
    curvature in log space at ``c`` (central differences, step ``h`` = 5 %), its
    eigen-directions, and the loss rise for a 10 % change along each.  A direction
    whose 10 % rise is tiny against the loss is one the recordings do not decide
    (e.g. traction and ground friction scaled together)."""
    free = list(free)
    z0 = np.log([c[p] for p in free])
    memo = {}

    def L(dz):
        key = tuple(np.round(dz / h).astype(int))
        if key not in memo:
            v = prep.loss({**c, **dict(zip(free, np.exp(z0 + dz)))}, latency_s)
            if count:
                count(v)
            memo[key] = v
        return memo[key]

    n = len(free)
    e = np.eye(n) * h
    l0 = L(np.zeros(n))
    H = np.zeros((n, n))
    for i in range(n):
        H[i, i] = (L(e[i]) - 2 * l0 + L(-e[i])) / h ** 2
        for j in range(i):
            H[i, j] = H[j, i] = (L(e[i] + e[j]) - L(e[i] - e[j]) - L(-e[i] + e[j])
                                 + L(-e[i] - e[j])) / (4 * h ** 2)
    w, V = np.linalg.eigh(H)
    d10 = math.log(1.1)
    return {"params": free, "loss_m2": l0, "hessian_log": H.tolist(),
            "rise_10pct_each": {p: 0.5 * H[i, i] * d10 ** 2 for i, p in enumerate(free)},
            "directions": [{"vector": V[:, k].tolist(), "curvature": float(w[k]),
                            "rise_10pct": 0.5 * float(w[k]) * d10 ** 2} for k in range(n)]}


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
        parts = build_fallback(s, TrialOptions(seed=seed, max_time_s=horizon), settings=settings,
                               robot_poses=rec.robots[0], wheel_factors=wheel_factors)
        objs, ts = [], []
        plant_frames = parts.frames

        def frames(objs=objs, ts=ts, plant_frames=plant_frames):
            f = plant_frames()
            ob = f.bodies["object"]
            objs.append((ob.x, ob.y, ob.yaw))
            ts.append(f.t)
            return f
        parts.frames = frames
        with parts:
            res = parts.runner().run()
        obj = np.asarray(objs)
        goal = np.asarray(s.goals[-1])
        speed = np.r_[0.0, np.hypot(*np.diff(obj[:, :2], axis=0).T) / control_period_s(s)]
        runs.append(SimRun(seed, np.asarray(ts), obj, np.hypot(*(obj[:, :2] - goal).T), speed,
                           res.time_to_first_contact_s, res.transport_time_s))
        if progress:
            progress(j + 1)
    return runs
