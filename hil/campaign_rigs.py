"""Where a campaign's runs happen: the lab's robots and pose source
(:class:`LabRig`, wall clock at the lab's tick rate: the parts a hardware
trial runs on) or the pymunk plant in simulated time (:class:`PlantRig`,
for fast tests of the campaign machinery; never in a server process).

A rig gives a campaign what a trial needs: ``frames`` (the pose source, robot
names and ``object``), ``io`` (robot I/O through the wheel choke point),
``new_clock()`` (a fresh clock per phase), ``calibration``, ``stale_after_s``,
the trial's scenario for a condition, and the figures the campaign pauses on:
``lost()`` links, ``battery_v()`` with ``battery_min_v`` per robot.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from .limits import BATTERY_LOW_RAW, BATTERY_PLAUSIBLE_MIN_V, BATTERY_V_PER_RAW, robot_names

DEFAULT_BATTERY_MIN_V = round(BATTERY_LOW_RAW * BATTERY_V_PER_RAW, 3)


def _battery_from_health(health: dict) -> dict[str, float | None]:
    out = {}
    for name, h in health.items():
        h = h or {}
        raw = h.get("battery_raw")
        # no reading: none yet, a link that is not connected, or an implausible figure (0 V, a dying link)
        ok = (isinstance(raw, (int, float)) and raw * BATTERY_V_PER_RAW >= BATTERY_PLAUSIBLE_MIN_V
              and h.get("state") in (None, "connected"))
        out[name] = raw * BATTERY_V_PER_RAW if ok else None
    return out


def _scenario_with(scn, settings: dict, max_time_s: float | None):
    if settings.get("controller"):
        scn = dataclasses.replace(scn, params=scn.params.with_(**settings["controller"]))
    if max_time_s is not None:
        scn = dataclasses.replace(scn, max_time_s=float(max_time_s))
    return scn


class LabRig:
    """The lab file's robots (or ``names`` of them) and pose source, opened by
    the one trial builder as a hardware trial opens them
    (:func:`hil.builder.build_hardware`), except that the lab twin's teleport
    reset (``twin.reset_url``) is never asked for: a campaign resets itself."""

    def __init__(self, cfg, names: list[str] | None = None, event=lambda text: None):
        from .builder import build_hardware
        from .scenarios import get_scenario
        from .trial import TrialOptions
        self.cfg = cfg
        self.names = list(names or [r.name for r in cfg.robots])
        self.battery_min_v = {r.name: (r.battery_min_v if r.battery_min_v is not None else DEFAULT_BATTERY_MIN_V)
                              for r in cfg.robots if r.name in self.names}
        self.parts = build_hardware(cfg.model_copy(update={"twin": None}), get_scenario("real-robot"),
                                    self.names, TrialOptions(), event=event)
        self.latest, self.io, self.frames = self.parts.latest, self.parts.io, self.parts.frames
        self.calibration = self.parts.calibration
        self.stale_after_s = self.parts.options.stale_after_s
        self.period_s = self.parts.period_s

    def new_clock(self):
        from .clock import WallClock
        return WallClock(self.period_s)

    def scenario(self, condition: str, settings: dict, max_time_s: float | None):
        """The hardware trial's scenario (the lab's world, the condition's controller)."""
        from .trial_manager import TrialRequest, build_scenario
        scn = build_scenario(TrialRequest(mode="hardware", scenario=condition, robot_names=self.names), self.cfg)
        return _scenario_with(scn, settings, max_time_s)

    def lost(self) -> np.ndarray:
        return self.io.lost()

    def battery_v(self) -> dict[str, float | None]:
        return _battery_from_health(self.io.health())

    def estop(self) -> None:
        self.io.estop()

    def close(self) -> None:
        self.parts.close()           # stop to every robot, then close the links and the pose source


class PlantRig:
    """The plant as a lab (tests): one plant for the whole campaign, robots
    where the last run left them; links ``direct`` or ``loopback`` (virtual
    e-pucks: battery and e-stop as on the links); optionally a scripted
    operator (:class:`sim_fallback.lab_sim.ScriptedOperator`)."""

    def __init__(self, condition: str = "real-robot", seed: int = 0, link: str = "loopback",
                 operator_delay_s: float | None = None, plant=None):
        from sim_fallback.lab_sim import ScriptedOperator

        from .fallback import DirectPlantIO, build_plant, control_period_s
        from .scenarios import get_scenario
        self.base = get_scenario(condition)
        self.plant = plant if plant is not None else build_plant(self.base, seed)
        self.names = robot_names(self.plant.n)
        self.battery_min_v = {n: DEFAULT_BATTERY_MIN_V for n in self.names}
        if link == "direct":
            self.io = DirectPlantIO(self.plant)
        else:
            from .link_io import open_fallback_links
            self.io = open_fallback_links(self.plant, link, "epuck1-binary", lockstep=True, names=self.names)
        self.operator = (ScriptedOperator(self.plant, self.base.object_pose, operator_delay_s)
                         if operator_delay_s is not None else None)
        self.calibration = None
        self.stale_after_s = 0.5
        self.period_s = control_period_s(self.base)

    def frames(self):
        return self.plant.frame(self.names)

    def _advance(self, dt: float) -> None:
        self.plant.step(dt)
        if self.operator is not None:
            self.operator.step(dt)

    def new_clock(self):
        from .clock import SimClock
        return SimClock(self.period_s, advance=self._advance)

    def scenario(self, condition: str, settings: dict, max_time_s: float | None):
        from .scenarios import get_scenario
        return _scenario_with(get_scenario(condition), settings, max_time_s)

    def lost(self) -> np.ndarray:
        return self.io.lost()

    def battery_v(self) -> dict[str, float | None]:
        health = getattr(self.io, "health", None)
        return _battery_from_health(health()) if health else {}

    def estop(self) -> None:
        (getattr(self.io, "estop", None) or self.io.stop_all)()

    def close(self) -> None:
        self.io.close()
