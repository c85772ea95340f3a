"""The trial runner: one loop, pose source -> emulated sensing -> GRF
controller -> wheel commands -> robots, on a clock (DESIGN.md decision 1).

The runner sees robots only through a :class:`RobotIO` (wheel commands out,
stop, lost links) and poses only through a frame callable; in fallback both
are backed by the pymunk plant, on hardware by pose sources and e-puck links.
Every way out of :meth:`TrialRunner.run` (delivered, timeout, exception,
Ctrl-C, stop request) ends in ``io.stop_all()``.
"""
from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import dataclass, field, asdict
from pathlib import Path
from typing import Callable, Protocol

import numpy as np

from .limits import TICK_PERIOD_S, robot_names as default_robot_names
from .grf_controller import GRFParams, choose_velocities, initial_velocities
from .grf_tick import control_tick
from .mocap_emulation import VelocityEstimator, sense
from .model import Frame, outline_segments, transform
from .scenarios import Scenario
from .task import Task
from .wheel_mapping import WheelCalibration, holonomic_to_steps

TOUCH_DISTANCE_M = 0.06
_NO_SEGMENTS = np.zeros((0, 2, 2))


class TrialFailed(RuntimeError):
    """The trial cannot go on safely (e.g. the controller returned a
    non-finite velocity); every robot has been stopped."""


class RobotIO(Protocol):
    """Where wheel commands go: the plant directly, or e-puck links."""

    def command(self, steps: np.ndarray) -> None: ...       # (N, 2) steps/s, row i = robot i
    def stop_all(self) -> None: ...
    def lost(self) -> np.ndarray: ...                        # (N,) bool


@dataclass
class TrialOptions:
    seed: int = 0
    max_time_s: float | None = None         # default: the scenario's
    neighbour_velocities: str = "commanded"  # or "estimated" (from the pose history)
    stale_after_s: float = 0.5
    record_path: Path | None = None          # rerun .rrd recording
    live_rerun: tuple[str, int] | None = None   # also serve the recording live over gRPC on (host, port)
    poses_csv: Path | None = None            # every frame's poses as a Motive-style 1.23 CSV
    poses_csv_decimals: int = 9
    progress: Callable[[float, float], None] | None = None   # (t, distance to goal)
    stop_on_delivery: bool = True


@dataclass
class TickMetrics:
    t: float
    distance_to_goal_m: float
    object_speed_mps: float
    robots_in_contact: int
    robots_pushing: int
    goal_index: int


@dataclass
class TrialResult:
    scenario: str
    seed: int
    robots: int
    delivered: bool
    transport_time_s: float | None
    time_to_first_contact_s: float | None
    sim_time_s: float
    wall_time_s: float
    ended_by: str
    final_distance_m: float
    waypoints_reached_s: list[float] = field(default_factory=list)
    failed_robots: list[int] = field(default_factory=list)
    goal_changed_at_s: float | None = None
    # the controller the trial ran: its profile (paper-sim / paper-real) and the
    # rate of the trial's clock (what `hil sim2real` replays a recording with)
    controller_profile: str | None = None
    control_rate_hz: float | None = None
    ticks: list[TickMetrics] = field(default_factory=list, repr=False)
    chosen_velocities: list[np.ndarray] = field(default_factory=list, repr=False)
    events: list[dict] = field(default_factory=list, repr=False)   # see TrialRunner._emit

    def summary(self) -> dict:
        return {k: v for k, v in asdict(self).items() if k not in ("ticks", "chosen_velocities", "events")}

    def write(self, out_dir: Path) -> None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "summary.json").write_text(json.dumps(self.summary(), indent=2) + "\n")


def object_points_distance(positions: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Distance from each position to the nearest of the outline's segments (M, 2, 2)."""
    ax, ay = segments[:, 0, 0], segments[:, 0, 1]
    abx, aby = segments[:, 1, 0] - ax, segments[:, 1, 1] - ay
    px, py = positions[:, 0:1], positions[:, 1:2]
    t = ((px - ax) * abx + (py - ay) * aby) / (abx * abx + aby * aby)
    t = np.minimum(np.maximum(t, 0.0), 1.0)
    return np.hypot((ax + t * abx) - px, (ay + t * aby) - py).min(axis=1)


class TrialRunner:
    """Runs one trial of a scenario.  Thread-safe controls: stop, e-stop, goal, failure."""

    def __init__(self, scenario: Scenario, frame_source: Callable[[], Frame], io: RobotIO,
                 clock, options: TrialOptions = TrialOptions(), robot_names: list[str] | None = None,
                 calibration: list[WheelCalibration] | None = None):
        self.scn, self.frames, self.io, self.clock, self.opt = scenario, frame_source, io, clock, options
        self.n = scenario.n_robots
        self.names = robot_names or default_robot_names(self.n)
        self.params: GRFParams = scenario.params
        self.calibration = calibration
        seeds = np.random.SeedSequence(options.seed).spawn(3)
        self.rng_control = np.random.default_rng(seeds[1])
        self.rng_failures = np.random.default_rng(seeds[2])
        self.task = Task(scenario.goals, scenario.goal_change, scenario.failures, self.n)
        self._stop = threading.Event()
        self._stop_reason = "stopped"
        self._requests: list[tuple[str, object]] = []
        self._lock = threading.Lock()
        self.velocities = initial_velocities(self.n, self.params)
        self.last_seen = np.full(self.n, -np.inf)   # never seen: stale
        self._last_pose: tuple[np.ndarray, np.ndarray] | None = None   # last known robot poses
        self.estimator = VelocityEstimator(self.n) if options.neighbour_velocities == "estimated" else None
        if options.neighbour_velocities not in ("commanded", "estimated"):
            raise ValueError("neighbour_velocities must be 'commanded' or 'estimated'")
        self.recorder = None
        self.live_rerun_url: str | None = None
        if options.record_path is not None or options.live_rerun is not None:
            from .recording import TrialRecorder
            self.recorder = TrialRecorder(options.record_path, scenario.name, serve=options.live_rerun)
            self.live_rerun_url = self.recorder.live_url
            if options.record_path is None and self.live_rerun_url is None:
                self.recorder.close()      # live only, and the stream could not be served:
                self.recorder = None       # no per-tick logging to nowhere
            else:
                self.recorder.arena(scenario.arena, scenario.goals)
        self.poses_writer = None
        if options.poses_csv is not None:
            from .sources.motive_csv import MotiveCsvWriter
            Path(options.poses_csv).parent.mkdir(parents=True, exist_ok=True)
            self.poses_writer = MotiveCsvWriter(options.poses_csv, self.names + ["object"],
                                                take_name=scenario.name,
                                                frame_rate_hz=1.0 / getattr(clock, "period_s", TICK_PERIOD_S),
                                                decimals=options.poses_csv_decimals, stack=True)
        self.status: dict = {}
        self.on_tick: Callable[[dict], None] | None = None
        # Events (link_lost, link_restored, pose_stale, pose_restored, held,
        # released): kept in self.events and handed out with the tick's status
        # (status["events"]), so whoever records the ticks records them too.
        self.events: list[dict] = []
        self._tick_events: list[dict] = []
        self._was_lost = np.zeros(self.n, bool)
        self._was_bad_pose = np.zeros(self.n, bool)
        self._object_was_missing = False
        self._held: dict[int, str] = {}

    # ------------------------------------------------------------- controls
    def stop(self, reason: str = "stopped") -> None:
        self._stop_reason = reason
        self._stop.set()

    def estop(self) -> None:
        """Stop every robot now (from any thread) and end the trial."""
        self.stop("estop")
        estop = getattr(self.io, "estop", None)     # latched where the I/O has it
        (estop or self.io.stop_all)()

    def change_goal(self, goal) -> None:
        with self._lock:
            self._requests.append(("goal", tuple(goal)))

    def fail_robot(self, i: int) -> None:
        if not 0 <= i < self.n:
            raise ValueError(f"robot index {i} out of range 0..{self.n - 1}")
        with self._lock:
            self._requests.append(("fail", int(i)))

    # ----------------------------------------------------------------- loop
    def _apply_requests(self, t: float) -> None:
        with self._lock:
            reqs, self._requests = self._requests, []
        for kind, arg in reqs:
            if kind == "goal":
                self.task.set_goal(arg)
                self._event(t, f"goal changed to {arg}")
                if self.recorder:
                    self.recorder.goals([self.task.goal])
            elif kind == "fail":
                self.task.dead[arg] = True
                self._event(t, f"robot {arg} failed (request)")

    def _event(self, t, text):
        if self.recorder:
            self.recorder.event(t, text)

    @staticmethod
    def event_text(e: dict) -> str:
        return f"{e['kind']}: {', '.join(e['robots'])}" + (f" ({e['why']})" if e.get("why") else "")

    def _emit(self, t: float, kind: str, robots, why: str = "") -> None:
        e = {"t": round(float(t), 6), "kind": kind, "robots": list(robots), "why": why}
        self.events.append(e)
        self._tick_events.append(e)
        self._event(t, self.event_text(e))

    def _track(self, t: float, lost: np.ndarray, bad_pose: np.ndarray, object_missing: bool,
               held: dict[int, str]) -> None:
        """Emit the events of this tick's changes in links, poses and holds."""
        names = self.names
        if (lost != self._was_lost).any() or (bad_pose != self._was_bad_pose).any():
            for mask, kind in ((lost & ~self._was_lost, "link_lost"), (~lost & self._was_lost, "link_restored"),
                               (bad_pose & ~self._was_bad_pose, "pose_stale"),
                               (~bad_pose & self._was_bad_pose, "pose_restored")):
                if mask.any():
                    self._emit(t, kind, [names[i] for i in np.flatnonzero(mask)])
        if object_missing != self._object_was_missing:
            self._emit(t, "pose_stale" if object_missing else "pose_restored", ["object"])
        self._was_lost, self._was_bad_pose = lost.copy(), bad_pose.copy()
        self._object_was_missing = object_missing
        by_why: dict[str, list[str]] = {}
        for i, why in held.items():
            if self._held.get(i) != why:
                by_why.setdefault(why, []).append(names[i])
        for why, robots in by_why.items():
            self._emit(t, "held", robots, why)
        released = [names[i] for i in self._held if i not in held]
        if released:
            self._emit(t, "released", released)
        self._held = dict(held)

    def _take_tick_events(self, status: dict) -> dict:
        if self._tick_events:
            status["events"], self._tick_events = self._tick_events, []
        return status

    def _held_reasons(self, lost, stale, seen, object_missing: bool) -> dict[int, str]:
        out = {}
        for i, (dead, ls, st, sn) in enumerate(zip(self.task.dead.tolist(), lost.tolist(), stale.tolist(),
                                                   seen.tolist())):
            if dead:
                out[i] = "failed"
            elif ls:
                out[i] = "link lost"
            elif object_missing:
                out[i] = "object pose missing"
            elif st or not sn:
                out[i] = "pose stale"
        return out

    def warm_up(self) -> None:
        """Run the sensing and the controller once on a made-up scene (the
        trial's robots round its object at the arena's centre), with their own
        random numbers: loads the compiled kernels (numba's cache) before the
        wall clock starts, so a fresh server's first tick is not 0.5-1 s late
        while robots drive on tick 0's command.  Changes no trial state."""
        scn, P = self.scn, self.params
        n = self.n
        ang = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
        r = 0.5 * P.sensing_radius_m + 0.1
        pos = np.stack([r * np.cos(ang), r * np.sin(ang)], axis=1)
        yaw = ang + np.pi
        obj_segs = outline_segments(transform(scn.obj.outline, 0.0, 0.0, 0.0))
        goal = np.array([1.0, 0.0])
        obstacles = scn.arena.obstacle_segments()
        sensing = sense(pos, yaw, np.zeros((n, 2)), obj_segs, obstacles, goal, P.sensing_radius_m,
                        object_centre=np.zeros(2))
        choose_velocities(sensing, np.zeros((n, 2)), P, np.random.default_rng(0))
        sense(pos, yaw, np.zeros((n, 2)), np.zeros((0, 2, 2)), np.concatenate([obstacles, obj_segs]),
              goal, P.sensing_radius_m)
        control_tick(pos, yaw, np.zeros((n, 2)), obj_segs, obstacles, goal, np.zeros((n, 2)), P,
                     np.random.default_rng(0), object_centre=np.zeros(2))   # the loop's one call

    def run(self) -> TrialResult:
        wall0 = time.perf_counter()
        max_time = self.opt.max_time_s if self.opt.max_time_s is not None else self.scn.max_time_s
        obstacle_segments = self.scn.arena.obstacle_segments()
        self._ticks: list[TickMetrics] = []
        self._chosen: list[np.ndarray] = []
        self._first_contact = None
        self._dist = float("nan")
        ended_by = "timeout"
        t = 0.0
        try:
            while True:
                t = self.clock.now()
                end = self._tick(t, max_time, obstacle_segments)
                if end is not None:
                    ended_by = end
                    break
                self.clock.tick()
        except KeyboardInterrupt:
            ended_by = "interrupted"
            raise
        except BaseException:
            ended_by = "error"
            raise
        finally:
            try:
                self.io.stop_all()          # first, whatever else fails
            finally:
                self._close_outputs()
            self.result = self._result(t, wall0, ended_by)
        return self.result

    def _result(self, t: float, wall0: float, ended_by: str) -> TrialResult:
        return TrialResult(
            scenario=self.scn.name, seed=self.opt.seed, robots=self.n,
            delivered=self.task.delivered,
            transport_time_s=self.task.delivered_at,
            time_to_first_contact_s=self._first_contact,
            sim_time_s=round(t, 6), wall_time_s=time.perf_counter() - wall0,
            ended_by=ended_by, final_distance_m=self._dist,
            waypoints_reached_s=list(self.task.waypoints_reached),
            failed_robots=[int(i) for i in np.flatnonzero(self.task.dead)],
            goal_changed_at_s=self.task.goal_changed_at,
            controller_profile=self.params.profile, control_rate_hz=self._control_rate_hz(),
            ticks=self._ticks,
            chosen_velocities=self._chosen, events=list(self.events))

    def _tick(self, t: float, max_time: float, obstacle_segments) -> str | None:
        """One tick at time ``t``: the frame, the held robots, the controller and
        the commands; returns why the trial ends now (None: it goes on)."""
        self._apply_requests(t)
        frame = self.frames()
        if frame is None:            # a recorded source has ended
            return "source_ended"
        if self.poses_writer is not None:
            self.poses_writer.write_frame(frame)
        pos, yaw, seen = self._robot_poses(frame)
        self.last_seen[seen] = frame.t
        # stale: not seen for too long, or a source whose clock went backwards
        age = frame.t - self.last_seen
        stale = (age > self.opt.stale_after_s) | (age < 0)
        ob = frame.bodies.get("object")
        lost = np.asarray(self.io.lost(), bool)
        object_missing = ob is None or not ob.valid
        held = stale | ~seen
        self._track(t, lost, held, object_missing,
                    self._held_reasons(lost, stale, seen, object_missing))
        if object_missing:
            self._hold_all(t, pos, lost)
            if t >= max_time or self._stop.is_set():
                return self._stop_reason if self._stop.is_set() else "timeout"
            return None
        delivered = self._control(t, frame, ob, pos, yaw, seen, stale, held, lost, obstacle_segments)
        if delivered and self.opt.stop_on_delivery:
            return "delivered"
        if self._stop.is_set():
            return self._stop_reason
        if t >= max_time:
            return "timeout"
        return None

    def _hold_all(self, t: float, pos, lost) -> None:
        """No object pose: keep the robots still rather than act blind, and
        record the tick (every tick is recorded)."""
        self.io.command(np.zeros((self.n, 2), int))
        self.velocities = np.zeros((self.n, 2))
        self._chosen.append(self.velocities)
        self._ticks.append(TickMetrics(t, float("nan"), float("nan"), 0, 0, self.task.index))
        self.status = self._take_tick_events(
            {"t": t, "distance_to_goal_m": None, "object": None, "robots": pos.tolist(),
             "states": ["lost" if ls else "held" for ls in lost],
             "goal": self.task.goal.tolist(), "delivered": self.task.delivered})
        if self.on_tick:
            self.on_tick(self.status)

    def _control(self, t, frame, ob, pos, yaw, seen, stale, held, lost, obstacle_segments) -> bool:
        """Sense, choose and send this tick's commands; record the tick.  Returns delivered."""
        scn, P = self.scn, self.params
        obj_xy = np.array([ob.x, ob.y])
        outline = transform(scn.obj.outline, ob.x, ob.y, ob.yaw)
        self.task.update(t, obj_xy)
        delivered = self.task.delivered
        goal = self.task.goal
        dist = self._dist = float(np.hypot(*(obj_xy - goal)))
        obj_segs = outline_segments(outline)
        if delivered:  # the object becomes an obstacle to the robots
            sensing, decision = control_tick(pos, yaw, self._neighbour_vel(frame.t, pos), _NO_SEGMENTS,
                                             np.concatenate([obstacle_segments, obj_segs]), goal,
                                             self.velocities, P, self.rng_control)
        else:
            sensing, decision = control_tick(pos, yaw, self._neighbour_vel(frame.t, pos), obj_segs,
                                             obstacle_segments, goal, self.velocities, P, self.rng_control,
                                             object_centre=obj_xy)
        # A robot missing from this frame is held still: its pose is a guess.
        inactive = self.task.dead | held | lost
        v = self._checked_velocities(t, decision.velocities, inactive)
        self.velocities = v
        self._chosen.append(v)
        steps = holonomic_to_steps(v, yaw, scn.robot_spec, P.mapping or scn.mapping, P.vmax_mps,
                                   self.calibration)   # the profile's node mapping first
        steps[inactive] = 0
        self.io.command(steps)

        d_obj = object_points_distance(pos, obj_segs)   # the segments sensing used
        touching = d_obj < TOUCH_DISTANCE_M
        if self._first_contact is None and touching.any():
            self._first_contact = t
        for i in self.task.fail_robots(decision.pushing & touching, self.rng_failures):
            self._event(t, f"robot {i} failed while pushing")
        speed = self._object_speed(frame, ob)
        self._ticks.append(TickMetrics(t, dist, speed, int(touching.sum()),
                                       int((decision.pushing & ~inactive).sum()), self.task.index))
        states = self._states(decision.sees_object, touching, inactive, lost)
        self.status = self._take_tick_events(
            {"t": t, "distance_to_goal_m": dist, "object": [ob.x, ob.y, ob.yaw],
             "robots": pos.tolist(), "yaws": np.round(yaw, 4).tolist(), "states": states,
             "goal": goal.tolist(), "delivered": delivered,
             "roles": self._roles(decision.pushing, decision.sees_object,
                                  self.task.dead, held, lost)})
        if self.on_tick:
            self.on_tick(self.status)
        if self.recorder:
            self.recorder.tick(t, pos, states, outline,
                               sensing.object_points[sensing.object_hit],
                               sensing.obstacle_points[sensing.obstacle_hit], v, dist, speed)
        if self.opt.progress:
            self.opt.progress(t, dist)
        return delivered

    def _checked_velocities(self, t: float, chosen, inactive) -> np.ndarray:
        """The chosen velocities, inactive robots' zeroed; TrialFailed on a
        non-finite velocity of an active robot (never mapped or sent: the
        loop's way out stops every robot first)."""
        chosen_v = np.asarray(chosen, float)
        bad = ~np.isfinite(chosen_v).all(axis=1) & ~inactive
        if bad.any():
            who = ", ".join(f"{self.names[i]} {tuple(chosen_v[i].tolist())}" for i in np.flatnonzero(bad))
            raise TrialFailed(f"the controller returned a non-finite velocity at t={t:.2f} s "
                              f"for {who}: every robot stopped")
        return np.where(inactive[:, None], 0.0, chosen_v)

    # -------------------------------------------------------------- helpers
    def _control_rate_hz(self) -> float | None:
        period = getattr(self.clock, "period_s", None)
        if isinstance(period, (int, float)) and period > 0 and math.isfinite(period):
            return round(1.0 / float(period), 6)
        return None

    def stopping(self) -> bool:
        """True once a stop (or e-stop) has been asked for (clocks poll it)."""
        return self._stop.is_set()

    def _close_outputs(self) -> None:
        for out in (self.recorder, self.poses_writer):
            if out is None:
                continue
            try:
                out.close()
            except Exception as e:           # a full disk must not hide the trial's end
                import logging
                logging.getLogger(__name__).error("closing %s failed: %s", out, e)

    def _robot_poses(self, frame: Frame):
        pos = np.zeros((self.n, 2))
        yaw = np.zeros(self.n)
        seen = np.zeros(self.n, bool)
        prev = self._last_pose
        for i, nm in enumerate(self.names):
            b = frame.bodies.get(nm)
            if b is not None and b.valid:
                pos[i], yaw[i], seen[i] = (b.x, b.y), b.yaw, True
            elif prev is not None:     # last known pose: others still sense the body there
                pos[i], yaw[i] = prev[0][i], prev[1][i]
        self._last_pose = (pos, yaw)
        return pos, yaw, seen

    def _neighbour_vel(self, t, pos):
        if self.estimator is not None:
            return self.estimator.update(t, pos)
        return self.velocities

    _last_obj = None

    def _object_speed(self, frame, ob) -> float:
        last = self._last_obj
        self._last_obj = (frame.t, ob.x, ob.y)
        if last is None or frame.t <= last[0]:
            return 0.0
        return math.hypot(ob.x - last[1], ob.y - last[2]) / (frame.t - last[0])

    @staticmethod
    def _roles(pushing, sees, failed, held, lost) -> list[str]:
        """What each robot does this tick, for the status page's legend:
        lost (link), failed, held (pose stale or missing: commanded still),
        pushing, circling (sees the object, not pushing) or searching."""
        return ["lost" if ls else "failed" if f else "held" if h else "pushing" if p else
                "circling" if s else "searching"
                for p, s, f, h, ls in zip(pushing.tolist(), sees.tolist(), failed.tolist(), held.tolist(),
                                          lost.tolist())]

    @staticmethod
    def _states(sees, touching, inactive, lost):
        return ["lost" if ls else "dead" if ina else "touching" if tch else "sees_object" if s else "searching"
                for s, tch, ina, ls in zip(sees.tolist(), touching.tolist(), inactive.tolist(), lost.tolist())]
