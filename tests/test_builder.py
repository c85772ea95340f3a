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
