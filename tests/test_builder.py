"""The builder gives every trial its rate, clock and e-stop latency from one
place (hil.builder)."""
from __future__ import annotations

import pytest

from hil.builder import FINISHED, SOURCE_ENDED, build_fallback, control_period_s, hardware_period_s
from hil.lab_config import LabConfig
from hil.scenarios import get_scenario
from hil.trial import TrialOptions


@pytest.mark.parametrize("scenario, rate_hz", [("real-robot", 10.0), ("real-robot-paper-real", 15.0)])
def test_a_fallback_trial_runs_at_its_profiles_rate_and_counts_estop_latency_in_its_periods(scenario, rate_hz):
    scn = get_scenario(scenario, n_robots=2)
    assert control_period_s(scn) == pytest.approx(1 / rate_hz)
    with build_fallback(scn, TrialOptions(seed=1, max_time_s=1.0)) as parts:
        assert parts.period_s == pytest.approx(1 / rate_hz)
        at = parts.sim_time_s()
        for _ in range(3):                 # the plant ran three ticks after the e-stop reached the trial
            parts.clock.tick()
        assert parts.estop_latency_ticks(at) == pytest.approx(3.0)
        result = parts.runner().run()
    assert result.control_rate_hz == rate_hz


def test_a_hardware_trial_runs_at_the_labs_tick_rate():
    assert hardware_period_s(LabConfig.model_validate({"tick_rate_hz": 15.0})) == pytest.approx(1 / 15)
    assert hardware_period_s(LabConfig()) == pytest.approx(0.1)


def test_a_recording_that_ends_finishes_the_trial():
    assert SOURCE_ENDED == "source_ended" and SOURCE_ENDED in FINISHED


# a twin world with every plant-relevant setting away from its default
TWIN_WORLD = {
    "arena": {"width_m": 3.0, "height_m": 2.5},
    "object": {"shape": "rectangle", "size": [0.2, 0.4], "mass_kg": 0.9, "friction": 0.8,
               "pose": [0.1, 0.05, 0.2], "tracking": "box"},
    "robots": [{"name": "e1", "pose": [-0.8, 0.3, 0.0]}, {"name": "e2", "pose": [-0.8, 0.0, 0.1]},
               {"name": "e3", "pose": [-0.8, -0.3, -0.1]}],
    "miscalibration": {"seed": 3},
    "plant": {"traction_force_n": 1.2, "robot_object_friction": 0.4, "wall_friction": 0.3},
}


def _plant_facts(plant) -> dict:
    return {"n": plant.n, "arena": (plant.arena.width_m, plant.arena.height_m),
            "mass": plant.obj.mass_kg, "mu": plant.obj.friction, "outline": plant.obj.outline.round(9).tolist(),
            "object_friction_n": plant.object_friction_n, "object": [round(v, 9) for v in plant.object_state()],
            "robots": plant.robot_states().round(9).tolist(), "wheel_factors": plant.wheel_factors.tolist(),
            "traction": (plant.settings.traction_force_n, plant.settings.traction_torque_nm),
            "friction": (plant.settings.robot_object_friction, plant.settings.robot_robot_friction,
                         plant.settings.wall_friction)}


def test_a_world_setting_given_once_reaches_the_twin_and_a_fallback_trial():
    """One typed description of the simulated lab (sim_fallback.world_settings):
    the twin and the builder build their plants from it.  Before, the builder
    could not take a world at all, and an in-process twin ignored its world's
    ``plant:`` constants (only the twin's command line applied them)."""
    from sim_fallback.lab_sim import LabSim
    from sim_fallback.world_settings import parse_world
    ws = parse_world(TWIN_WORLD)
    twin = LabSim(ws)                       # built, not started: its plant is what it would run
    try:
        with build_fallback(get_scenario("real-robot"), TrialOptions(seed=1, max_time_s=0.5), world=ws) as parts:
            facts = _plant_facts(parts.plant)
            assert facts == _plant_facts(twin.plant)
            assert parts.robot_names == ["e1", "e2", "e3"]        # the twin's robots, by its names
            result = parts.runner().run()
            assert set(parts.frames.last.bodies) == {"e1", "e2", "e3", "object"}
    finally:
        twin.close()
    assert facts["n"] == 3 and facts["mass"] == 0.9 and facts["mu"] == 0.8
    assert facts["traction"][0] == 1.2 and facts["friction"] == (0.4, 0.2, 0.3)
    assert facts["arena"] == (3.0, 2.5) and facts["robots"][1] == [-0.8, 0.0, 0.1]
    assert facts["wheel_factors"] != [[1.0, 1.0]] * 3                # the hidden miscalibration, seeded
    assert result.robots == 3 and result.ended_by == "timeout"


def test_the_world_is_the_only_source_a_fallback_trial_changes_with():
    # a fallback trial without a world is the scenario's seeded lab, as before
    scn = get_scenario("real-robot", n_robots=2)
    with build_fallback(scn, TrialOptions(seed=1)) as a, build_fallback(scn, TrialOptions(seed=1)) as b:
        assert _plant_facts(a.plant) == _plant_facts(b.plant) and a.robot_names == ["r0", "r1"]
        assert a.plant.obj.mass_kg == scn.obj.mass_kg
    from sim_fallback.world_settings import WorldError
    with pytest.raises(WorldError, match="mass_kg"):
        build_fallback(scn, world={**TWIN_WORLD, "object": {"mass_kg": -1.0}})
