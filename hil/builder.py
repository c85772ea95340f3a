"""One builder for every trial (DESIGN.md decision 12).

``(mode, lab or scenario, request) -> TrialParts``: the frames (a pose
source), the robot I/O, the clock, the options, the robot names, the wheel
calibration and what to close.  ``hil demo``, ``hil replay``, the
experiments, calibration, ``hil sim2real`` and the server (its hardware
thread and its fallback / replay children) all build their trials here, one
small builder per mode:

* :func:`build_fallback`: the simulated lab (:func:`simulated_lab`: the
  pymunk plant of a scenario, with a lab's plant constants, or of the lab
  twin's typed world settings, the one description the twin builds its
  plant from too: :func:`world_lab`) behind the robot
  I/O of :func:`robot_io` (``direct`` or the e-puck byte path), poses from the
  plant or the virtual camera;
* :func:`build_replay`: a checked recording (:func:`plan_recording`) in open
  loop (the recorded poses, the commands to virtual robots over the byte
  path) or closed loop (the plant seeded from its first frame);
* :func:`build_hardware`: the lab's pose source and robot links on wall time;
* :func:`build_rig_trial`: a trial on a calibration rig's plant and links.

The control rate (:func:`control_period_s`, :func:`hardware_period_s`), the
floor transform (:func:`plan_recording`), the end reasons (:data:`FINISHED`)
and the e-stop latency (:meth:`TrialParts.estop_latency_ticks`) come from here.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from . import clock as clocks
from .limits import OBJECT, robot_names as default_robot_names
from .scenarios import control_period_s  # noqa: F401 (the control rate: one definition, scenarios)
from .trial import TrialOptions, TrialRunner

# ------------------------------------------------------------- end reasons
SOURCE_ENDED = "source_ended"          # a recorded pose source has ended (the runner's own reason)
FINISHED = ("delivered", "timeout", SOURCE_ENDED)   # ends that make a trial "finished" (else stopped)


# ------------------------------------------------------------------- rates
def hardware_period_s(cfg) -> float:
    """A hardware trial's control period: the lab's ``tick_rate_hz``."""
    return 1.0 / float(cfg.tick_rate_hz)


def sim_clock(period_s: float, advance=None, realtime_factor: float | None = None):
    """Simulated time (in lockstep with ``advance``), paced to wall time x factor when one is given."""
    if realtime_factor:
        return clocks.PacedSimClock(period_s, advance, realtime_factor)
    return clocks.SimClock(period_s, advance)


# ------------------------------------------------------------------- parts
class ServedFrames:
    """A frame source that keeps the last frame it served (what a recorder writes beside the tick)."""

    def __init__(self, frames: Callable):
        self._frames = frames
        self.last = None

    def __call__(self):
        f = self._frames()
        if f is not None:
            self.last = f
        return f


def make_runner(scenario, frames, io, clock, options, robot_names, calibration=None) -> TrialRunner:
    """The one place a :class:`TrialRunner` is built (trials, a campaign's runs, its swarm
    return, sim2real's open-loop replay): always with its clock."""
    r = TrialRunner(scenario, frames, io, clock, options, list(robot_names) if robot_names is not None else None,
                    calibration)
    if hasattr(clock, "interrupted"):
        clock.interrupted = r.stopping        # a paced tick wakes on a stop
    return r


@dataclass
class TrialParts:
    """What a trial runs on; :meth:`runner` builds its runner, :meth:`close` ends the rest."""
    mode: str
    scenario: object
    frames: ServedFrames
    io: object
    clock: object
    options: TrialOptions
    robot_names: list[str]
    calibration: list | None = None
    plant: object | None = None              # the simulated lab, when there is one
    plant_stepped: bool = False              # the clock advances the plant (fallback, closed loop)
    closers: list[Callable[[], None]] = field(default_factory=list)   # in order, io first
    latest: object | None = None             # hardware: the pose reader (health panel)

    @property
    def period_s(self) -> float:
        return float(self.clock.period_s)

    @property
    def direct_io(self) -> bool:
        """Commands straight into the plant (no link: stopping it is safe from any thread)."""
        from .fallback_plant import DirectPlantIO
        return isinstance(self.io, DirectPlantIO)

    def runner(self) -> TrialRunner:
        return make_runner(self.scenario, self.frames, self.io, self.clock, self.options, self.robot_names,
                           self.calibration)

    def sim_time_s(self) -> float:
        """The simulated lab's time (the plant's when the clock steps it, else the clock's)."""
        return float(self.plant.time_s) if self.plant_stepped else float(self.clock.now())

    def estop_latency_ticks(self, estop_sim_t: float) -> float | None:
        """Control periods the plant ran between an e-stop and the end (None: no stepped plant)."""
        if not self.plant_stepped:
            return None
        return round((float(self.plant.time_s) - estop_sim_t) / self.period_s, 3)

    def close(self) -> None:
        """Close everything (io first: every robot is sent stop), whatever fails."""
        errors = []
        for c in self.closers:
            try:
                c()
            except Exception as e:
                errors.append(e)
        self.closers = []
        if errors:
            raise errors[0]

    def __enter__(self) -> "TrialParts":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -------------------------------------------------------- the simulated lab
def world_lab(scn, world, settings=None):
    """``scn`` in the lab twin's world (``world``: a
    :class:`sim_fallback.world_settings.WorldSettings` or its dict): the world's
    arena, object and its start pose, robots (count, spec, start poses, names)
    and plant constants, read through the same accessors the twin
    (:class:`sim_fallback.lab_sim.LabSim`) builds its plant with.  The
    scenario keeps its goals and controller.  Returns (scenario, plant settings,
    robot poses, hidden wheel factors, robot names)."""
    from sim_fallback.plant import PlantSettings
    from sim_fallback.world_settings import parse_world
    ws = parse_world(world)
    scn = replace(scn, arena=ws.arena_spec(), obj=ws.object_spec(), object_pose=ws.object_pose(),
                  n_robots=len(ws.robots), robot_spec=ws.robot_spec())
    return scn, ws.plant_settings(settings or PlantSettings()), ws.robot_poses(), ws.wheel_factors(), \
        ws.robot_names()


def simulated_lab(scn, seed: int, settings=None, constants: dict | None = None,
                  robot_poses: np.ndarray | None = None, wheel_factors: np.ndarray | None = None):
    """The pymunk plant of ``scn`` (robots placed from ``seed`` unless
    ``robot_poses``), with a lab's plant ``constants`` applied (the lab file's
    ``plant`` section or a sim-to-real fit).  Returns (scenario, plant): the
    constants may change the scenario's object."""
    from sim_fallback.plant import PlantSettings

    from .fallback_plant import build_plant, with_constants
    settings = settings or PlantSettings()
    if constants:
        scn, settings = with_constants(scn, settings, constants)
    kw = {} if wheel_factors is None else {"wheel_factors": wheel_factors}
    return scn, build_plant(scn, seed, settings, robot_poses=robot_poses, **kw)


def robot_io(plant, link: str = "direct", protocol: str = "epuck1-binary", lockstep: bool = True,
             names: list[str] | None = None):
    """The robot I/O into ``plant``: ``direct`` (wheel commands into the plant,
    no bytes) or virtual e-pucks over the byte path (``loopback``, ``pty``, ``tcp``)."""
    if link == "direct":
        from .fallback_plant import DirectPlantIO
        return DirectPlantIO(plant)
    from .link_io import open_fallback_links
    return open_fallback_links(plant, link, protocol, lockstep=lockstep, names=names)


def build_fallback(scn, options: TrialOptions = TrialOptions(), *, settings=None, constants: dict | None = None,
                   link: str = "direct", protocol: str = "epuck1-binary", realtime: bool = False,
                   realtime_factor: float | None = None, tracking: str = "sim",
                   robot_poses: np.ndarray | None = None, wheel_factors: np.ndarray | None = None,
                   world=None) -> TrialParts:
    """A fallback trial: the simulated lab of ``scn`` on simulated time (paced
    by ``realtime_factor``) or wall time (``realtime``).  ``world`` (the lab
    twin's world settings, :func:`world_lab`): the simulated lab is the twin's
    (its arena, object, robots by name, start poses, plant constants and hidden
    wheel factors) instead of the scenario's seeded one."""
    if tracking not in ("sim", "camera"):
        raise ValueError(f"tracking must be 'sim' or 'camera', got {tracking!r}")
    names = None
    if world is not None:
        scn, settings, robot_poses, wheel_factors, names = world_lab(scn, world, settings)
    scn, plant = simulated_lab(scn, options.seed, settings, constants, robot_poses, wheel_factors)
    names = names or default_robot_names(scn.n_robots)
    io = robot_io(plant, link, protocol, lockstep=not realtime, names=names)
    period = control_period_s(scn)
    if realtime:
        clock = clocks.WallClock(period, advance=plant.step)
    else:
        clock = sim_clock(period, plant.step, realtime_factor)
    frames = lambda: plant.frame(names)     # noqa: E731
    if tracking == "camera":
        from .camera_tracking import CameraPoseStream
        frames = CameraPoseStream(plant, scn, seed=options.seed)
    return TrialParts("fallback", scn, ServedFrames(frames), io, clock, options, names, plant=plant,
                      plant_stepped=True, closers=[io.close])


# ------------------------------------------------------------------- replay
def plan_recording(path, scn, lab=None, map_source=None, identity: str = "roles"):
    """Check a recording for a replay of ``scn`` (:func:`hil.replay.plan_replay`)
    and put ``scn`` in its world.  With ``lab`` (a LabConfig): the
    lab's arena, object, goal, floor transform and (without ``map_source``) body
    map.  A recording the stack wrote (its header says so) is in the arena frame
    already and names its bodies as the trial's robots: no transform, no map.
    Returns (plan, scenario with one robot per mapped robot and the object's
    recorded start pose).  ReplayError / MotiveCsvError on any problem."""
    from pathlib import Path

    from .model import Arena
    from .replay import ReplayError, floor_transform_of, lab_scenario, plan_replay
    from .sources.motive_csv import read_motive_metadata
    from .sources.motive_writer import is_stack_recording
    p = Path(path)
    own = p.is_file() and is_stack_recording(read_motive_metadata(p))
    default_map = order = transform = None
    arena = scn.arena
    if lab is not None:
        order = [r.name for r in lab.robots]
        arena = Arena(float(lab.arena.width_m), float(lab.arena.height_m))
        if not own:
            transform = floor_transform_of(lab)
            default_map = lab.body_map() if map_source is None else None
    plan = plan_replay(p, map_source, arena, transform, default_map, order, "all" if own else identity)
    if lab is not None:
        scn = lab_scenario(scn, lab, plan.robots)
    scn = replace(scn, n_robots=len(plan.robots))
    ob = plan.first.bodies[OBJECT]
    if not all(map(math.isfinite, (ob.x, ob.y, ob.yaw))):
        raise ReplayError(f"{path}: the object's first pose is not finite")
    return plan, replace(scn, object_pose=(ob.x, ob.y, ob.yaw))


def build_replay(plan, scn, options: TrialOptions = TrialOptions(), *, closed_loop: bool = False,
                 link: str = "loopback", protocol: str = "epuck1-binary",
                 realtime_factor: float | None = None) -> TrialParts:
    """A replay of a checked recording (``plan``, ``scn`` from :func:`plan_recording`).

    Open loop: the recorded poses, resampled to the controller profile's rate,
    drive sensing and the controller; the commands go to virtual e-pucks over
    the byte path (they move nothing); the trial runs to the recording's end
    (``source_ended``).  Closed loop: the plant is seeded from the first frame
    and the trial runs from there as a fallback trial."""
    from .replay import RecordedFrames
    robots = plan.robots
    f0 = plan.first
    poses = np.array([(f0.bodies[r].x, f0.bodies[r].y, f0.bodies[r].yaw) for r in robots])
    scn, plant = simulated_lab(scn, options.seed, robot_poses=poses)
    io = robot_io(plant, link, protocol, lockstep=True, names=list(robots))
    period = control_period_s(scn)
    if closed_loop:
        clock = sim_clock(period, plant.step, realtime_factor)
        return TrialParts("replay", scn, ServedFrames(lambda: plant.frame(robots)), io, clock, options,
                          list(robots), plant=plant, plant_stepped=True, closers=[io.close])
    clock = sim_clock(period, None, realtime_factor)
    frames = RecordedFrames(plan.source(), plan.body_map, clock)
    opts = replace(options, stop_on_delivery=False, max_time_s=float("inf"))
    return TrialParts("replay", scn, ServedFrames(frames), io, clock, opts, list(robots), plant=plant,
                      closers=[io.close, frames.close])


def replay(path, scn, map_path=None,
           options: TrialOptions = TrialOptions(), closed_loop: bool = False,
           link: str = "loopback", protocol: str = "epuck1-binary", lab=None):
    """Replay ``path``; ``lab``: a :class:`~hil.lab_config.LabConfig` whose
    arena, object, goal, floor transform and body map are used (built by
    :func:`hil.builder.plan_recording` and :func:`hil.builder.build_replay`)."""
    plan, scn = plan_recording(path, scn, lab, map_path)
    with build_replay(plan, scn, options, closed_loop=closed_loop, link=link, protocol=protocol) as parts:
        return parts.runner().run()


# ----------------------------------------------------------------- hardware
def build_hardware(cfg, scn, names: list[str], options: TrialOptions, *,
                   event: Callable[[str], None] = lambda text: None,
                   opened: Callable[[TrialParts], None] = lambda parts: None,
                   links=None) -> TrialParts:
    """A hardware trial: the lab twin reset (when the lab has one), the lab's
    pose source (marker mounts applied), one link per robot, the lab's wheel
    calibration, wall time at the lab's tick rate.  ``opened(parts)`` is called
    as soon as the links are open (an e-stop may latch on them from then on;
    it may raise to abandon the start); returns once the poses show the lab as
    reset.  On any error everything opened is closed.  ``links``: the
    server's held links (:class:`hil.held_links.HeldLinks`): the trial leases
    them (closing the lease stops the robots, the links stay open) instead of
    opening its own."""
    from .link_io import LinkIO
    from .links import open_robot_links
    from .sources.factory import open_lab_frames
    from .twin import reset_twin
    robots = [cfg.robot(n) for n in names]
    closers: list[Callable[[], None]] = []
    try:
        reset = reset_twin(cfg)
        if reset is not None:
            event("lab twin reset: robots and object at their start poses")
        latest = open_lab_frames(cfg)      # opened after the reset; marker mounts applied
        closers.append(latest.close)
        latest.source.on_alert = event     # refused senders, a second sender: the trial's events
        group = links.lease(list(names)) if links is not None else open_robot_links(robots)
        closers.insert(0, group.close)
        io = LinkIO(group, names, lockstep=False)
        closers[0] = io.close              # stop to every robot, then close
        opts = replace(options, stale_after_s=cfg.pose_source.stale_after_s)
        parts = TrialParts("hardware", scn, ServedFrames(latest), io,
                           clocks.WallClock(hardware_period_s(cfg)), opts, list(names),
                           calibration=cfg.wheel_calibrations(names),   # neutral for an uncalibrated robot
                           closers=closers, latest=latest)
        opened(parts)
        if not latest.wait_first(2.0):
            rejected = getattr(latest.source, "rejected_datagrams", 0)
            why = (f" ({rejected} datagrams rejected: unsigned, wrongly signed or replayed; "
                   "check pose_source.key_file)" if rejected else "")
            raise RuntimeError(f"no poses from the {cfg.pose_source.kind} source on "
                               f"{cfg.pose_source.host}:{cfg.pose_source.port}{why}")
        if reset is not None:
            from .twin import wait_reset_seen
            wait_reset_seen(latest, reset, cfg.pose_source.kind)
            event("poses show the reset: the object is at its start pose")
        return parts
    except BaseException:
        for c in closers:
            try:
                c()
            except Exception:
                pass
        raise


# ---------------------------------------------------------- calibration rig
def build_rig_trial(rig, frames: Callable, options: TrialOptions, calibration=None) -> TrialParts:
    """A trial on a calibration rig's plant and links (:class:`calibration.rig.FallbackRig`),
    poses from ``frames`` (the rig's tracker); the rig closes its own links."""
    clock = sim_clock(rig.dt_s, rig.plant.step)
    return TrialParts("fallback", rig.scn, ServedFrames(frames), rig.io, clock, options,
                      list(rig.robot_names), calibration=calibration, plant=rig.plant, plant_stepped=True)


# ------------------------------------------------------------ server child
def build_child_trial(spec: dict) -> TrialParts:
    """The parts of a server trial run in a child process (fallback or replay), from its spec
    (:meth:`hil.trial_manager.TrialManager._run_child`)."""
    from pathlib import Path
    opts = TrialOptions(seed=spec["seed"], max_time_s=spec.get("max_time_s"),
                        record_path=Path(spec["record_path"]) if spec.get("record_path") else None,
                        live_rerun=tuple(spec["live_rerun"]) if spec.get("live_rerun") else None)
    if spec["mode"] == "fallback":
        return build_fallback(spec["scenario"], opts, constants=spec.get("plant") or {}, link=spec["link"],
                              realtime_factor=spec.get("realtime_factor"))
    return build_replay(spec["replay"], spec["scenario"], opts, link="loopback",
                        realtime_factor=spec.get("realtime_factor"))
