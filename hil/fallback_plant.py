"""The fallback's plant side: the pymunk plant of a scenario (seeded robot
placement, a physics step that divides the control period), a lab's plant
constants applied to it, and the robot I/O straight into it (no bytes).

The builder (:mod:`hil.builder`) composes fallback trials from these;
:mod:`hil.fallback` runs one to the end.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from sim_fallback.plant import Plant, PlantSettings

from .epuck_codec import check_wheel_steps
from .scenarios import Scenario, control_period_s, place_robots

__all__ = ["DirectPlantIO", "build_plant", "plant_settings_for", "with_constants"]


class DirectPlantIO:
    """Wheel commands straight into the plant (no bytes): tests and baselines."""

    def __init__(self, plant: Plant):
        self.plant = plant
        self._lost = np.zeros(plant.n, bool)

    def command(self, steps: np.ndarray) -> None:
        # the same choke point as every link's (no bytes here, same check)
        lim = self.plant.spec.max_steps_per_s
        checked = [check_wheel_steps(l, r, lim) for l, r in np.asarray(steps).reshape(-1, 2).tolist()]
        self.plant.set_all_wheel_speeds(np.array(checked, int).reshape(-1, 2))

    def stop_all(self) -> None:
        self.plant.set_all_wheel_speeds(np.zeros((self.plant.n, 2)))

    def lost(self) -> np.ndarray:
        return self._lost

    def close(self) -> None:
        self.stop_all()


def with_constants(scn: Scenario, settings: PlantSettings, c: dict) -> tuple[Scenario, PlantSettings]:
    """Scenario and plant settings with a lab's plant constants applied (the lab
    configuration's ``plant`` section, or a sim-to-real fit): ``traction_force_n``
    (the torque limit follows: the same traction at the wheel contact),
    ``object_friction`` (ground mu), ``robot_object_friction``."""
    from dataclasses import replace

    from sim_fallback.plant import with_lab_constants
    if c.get("object_friction") is not None:
        scn = replace(scn, obj=replace(scn.obj, friction=float(c["object_friction"])))
    # the same constants, applied the same way, as the lab twin's hidden plant
    return scn, with_lab_constants(settings, scn.robot_spec.axle_m, c)


def plant_settings_for(scn: Scenario, settings: PlantSettings) -> PlantSettings:
    """``settings`` with a physics step that divides the control period (the
    plant advances whole steps per tick), never longer than the configured
    step: 20 ms at 10 Hz (unchanged), 1/60 s (4 per tick) at 15 Hz."""
    period = control_period_s(scn)
    k = max(1, math.ceil(period / settings.physics_dt_s - 1e-9))
    dt = period / k
    return settings if abs(dt - settings.physics_dt_s) < 1e-12 else dataclasses.replace(settings, physics_dt_s=dt)


def build_plant(scn: Scenario, seed: int, settings: PlantSettings = PlantSettings(),
                robot_poses: np.ndarray | None = None, **plant_kw) -> Plant:
    if robot_poses is None:
        rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(3)[0])
        robot_poses = place_robots(scn, rng)
    return Plant(scn.arena, scn.obj, scn.object_pose, robot_poses, scn.robot_spec,
                 plant_settings_for(scn, settings), **plant_kw)
