"""hil sim2real: the command-latency term of the one-step model, and the controller
profile and control rate a trial record carries (and sim2real replays it with)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hil.clock import SimClock
from hil.fallback import DirectPlantIO, build_plant, control_period_s, run_fallback_trial
from hil.scenarios import get_scenario
from hil.sim2real import (Sim2RealError, advance_with_latency, commanded_steps, fit_latency,
                          load_recording, one_step_residuals, prepare_fit, scenario_for,
                          with_constants)
from hil.trial import TrialOptions, TrialRunner
from sim_fallback.plant import Plant, PlantSettings

HIDDEN = {"traction_force_n": 1.1, "object_friction": 0.35, "robot_object_friction": 0.5}
LATENCY_S = 0.04          # two of the plant's 20 ms steps, as on the lab twin


class LateIO(DirectPlantIO):
    """Wheel commands that reach the plant LATENCY_S into the tick (a radio's latency)."""

    def __init__(self, plant):
        super().__init__(plant)
        self.pending = None
        self.sent = []

    def command(self, steps):
        self.sent.append(np.array(steps, float))
        self.pending = np.array(steps, float)

    def advance(self, period_s):
        self.plant.step(LATENCY_S)               # the previous command still runs
        if self.pending is not None:
            super().command(self.pending)
            self.pending = None
        self.plant.step(period_s - LATENCY_S)


def record_late(out: Path, seed: int = 0, max_time_s=40.0):
    scn, st = with_constants(get_scenario("real-robot"), PlantSettings(), HIDDEN)
    plant = build_plant(scn, seed, st)
    io = LateIO(plant)
    res = TrialRunner(scn, plant.frame, io, SimClock(0.1, io.advance),
                      TrialOptions(seed=seed, max_time_s=max_time_s, poses_csv=out / "poses.csv")).run()
    res.write(out)
    return io.sent, res


@pytest.fixture(scope="module")
def late_recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("late")
    sent, res = record_late(out)
    return out, sent, res


def test_advance_with_latency_runs_the_previous_command_first():
    """Robot 0 drives straight at 500 steps/s, then the new command (stop) arrives 40 ms
    into the 100 ms tick: it moves 40 ms worth, not 0 (no latency) or 100 ms worth."""
    scn = get_scenario("real-robot")
    poses = np.array([[-0.8, 0.5, 0.0], [0.8, -0.8, 0.0]])
    v = 500 * scn.robot_spec.metres_per_step
    for latency, expect in ((0.0, 0.0), (LATENCY_S, v * LATENCY_S), (0.1, v * 0.1)):
        p = Plant(scn.arena, scn.obj, scn.object_pose, poses, scn.robot_spec, PlantSettings())
        p.robot_bodies[0].velocity = (v, 0.0)        # already driving (the primed velocity)
        prev = np.array([[500, 500], [0, 0]], float)
        advance_with_latency(p, prev, np.zeros((2, 2)), 0.1, latency, 0.02)
        # the robot coasts a little after the stop (traction-limited deceleration)
        assert p.robot_states()[0, 0] - (-0.8) == pytest.approx(expect, abs=0.0015), latency
        assert p.time_s == pytest.approx(0.1)


def test_one_step_model_with_the_latency_explains_a_late_lab(late_recording):
    """On a recording whose commands arrive 40 ms late, the one-step error at the true
    constants is smaller with the 40 ms term than without it, and the latency search
    finds it."""
    out, _, _ = late_recording
    rec = load_recording(out)
    prep = prepare_fit([rec], get_scenario("real-robot"), fixed=HIDDEN, max_ticks=120)
    e0 = prep.loss(HIDDEN, 0.0)
    e40 = prep.loss(HIDDEN, LATENCY_S)
    assert e40 < 0.5 * e0, (e0, e40)
    lat = fit_latency(prep, HIDDEN)
    assert lat == pytest.approx(LATENCY_S, abs=0.004)


def test_traction_and_ground_friction_are_decided_separately(late_recording):
    """Scaling traction and ground friction together (their ratio decides whether the
    object moves) still raises the loss: the transients decide each."""
    rec = load_recording(late_recording[0])
    prep = prepare_fit([rec], get_scenario("real-robot"), max_ticks=120)
    at = {s: prep.loss({**HIDDEN, "traction_force_n": 1.1 * s, "object_friction": 0.35 * s}, LATENCY_S)
          for s in (0.9, 1.0, 1.1)}
    assert at[0.9] > 1.3 * at[1.0] and at[1.1] > 1.3 * at[1.0], at


def test_latency_term_removes_the_friction_bias(late_recording):
    """The old model (commands at once, velocities from the previous frame) reads the
    robot-object friction of a late lab low (0.4 for 0.5); with the latency term and the
    warm-up tick the one-step loss is lowest at the true value, and so is the traction's."""
    out, _, _ = late_recording
    rec = load_recording(out)
    prep = prepare_fit([rec], get_scenario("real-robot"), fixed=HIDDEN, max_ticks=120)
    grid = [0.3, 0.4, 0.5, 0.6, 0.7]

    def best(lat, name="robot_object_friction", values=grid):
        losses = [prep.loss({**HIDDEN, name: v}, lat) for v in values]
        return values[int(np.argmin(losses))]
    assert best(LATENCY_S) == 0.5
    assert best(LATENCY_S, "traction_force_n", [0.9, 1.0, 1.1, 1.2, 1.3]) == 1.1
    prep.warmup = False
    assert best(0.0) == 0.4                     # the old model's bias


def test_bad_latency_is_refused(late_recording):
    from hil.sim2real import fit_plant
    rec = load_recording(late_recording[0])
    with pytest.raises(Sim2RealError, match="latency"):
        fit_plant([rec], get_scenario("real-robot"), latency_s=0.5)


# ------------------------------------------------------ profile and rate
def test_trial_record_names_its_controller_profile_and_rate(tmp_path):
    from dataclasses import replace
    scn = get_scenario("real-robot")
    real = replace(scn, params=scn.params.with_(profile="paper-real"))
    res = run_fallback_trial(real, TrialOptions(seed=2, max_time_s=3))
    s = res.summary()
    assert s["controller_profile"] == "paper-real" and s["control_rate_hz"] == pytest.approx(15.0)
    s = run_fallback_trial(scn, TrialOptions(seed=2, max_time_s=3)).summary()
    assert s["controller_profile"] == "paper-sim" and s["control_rate_hz"] == pytest.approx(10.0)
    res.write(tmp_path)
    assert json.loads((tmp_path / "summary.json").read_text())["controller_profile"] == "paper-real"


def test_sim2real_replays_a_paper_real_trial_with_its_profile_and_rate(tmp_path):
    """A paper-real trial at 15 Hz: the recording is read at its 15 Hz ticks (not
    resampled to 10 Hz), the scenario gets the recorded profile even when the one given
    is paper-sim, and the open-loop replay reproduces the trial's commands exactly."""
    from dataclasses import replace
    base = get_scenario("real-robot")
    scn = replace(base, params=base.params.with_(profile="paper-real"))
    plant = build_plant(scn, 5, PlantSettings())
    sent = []

    class IO(DirectPlantIO):
        def command(self, steps):
            sent.append(np.array(steps, float))
            super().command(steps)
    res = TrialRunner(scn, plant.frame, IO(plant), SimClock(control_period_s(scn), plant.step),
                      TrialOptions(seed=5, max_time_s=20, poses_csv=tmp_path / "poses.csv")).run()
    res.write(tmp_path)
    rec = load_recording(tmp_path)
    assert rec.profile == "paper-real" and rec.period_s == pytest.approx(1 / 15)
    assert len(rec.t) == len(sent)
    s = scenario_for(rec, base)                      # given paper-sim: the recording's wins
    assert s.params.profile == "paper-real" and s.params.control_rate_hz == pytest.approx(15.0)
    assert control_period_s(s) == pytest.approx(1 / 15)
    cmds = commanded_steps(rec, base)
    np.testing.assert_allclose(cmds, np.asarray(sent), atol=1e-6)


def test_recording_without_the_fields_and_bad_fields(tmp_path):
    scn = get_scenario("real-robot")
    res = run_fallback_trial(scn, TrialOptions(seed=1, max_time_s=2, poses_csv=tmp_path / "poses.csv"))
    res.write(tmp_path)
    doc = json.loads((tmp_path / "summary.json").read_text())
    for k in ("controller_profile", "control_rate_hz"):
        doc.pop(k)
    (tmp_path / "summary.json").write_text(json.dumps(doc))
    rec = load_recording(tmp_path)          # an older record: the scenario's profile at 10 Hz
    assert rec.profile is None and rec.period_s == pytest.approx(0.1)
    for bad in ({"controller_profile": "paper-fast"}, {"control_rate_hz": 0}, {"control_rate_hz": "x"}):
        (tmp_path / "summary.json").write_text(json.dumps({**doc, **bad}))
        with pytest.raises(Sim2RealError, match="summary.json"):
            load_recording(tmp_path)


def test_recording_of_a_subset_of_the_labs_robots(tmp_path):
    """A trial that drove two of the lab's three robots: the body map names all three,
    the recording holds two; the fit's robots are those two."""
    from dataclasses import replace
    from hil.sources.base import BodyMap
    scn = replace(get_scenario("real-robot"), n_robots=2)
    plant = build_plant(scn, 3, PlantSettings())
    names = ["e1", "e3"]
    res = TrialRunner(scn, lambda: plant.frame(names), DirectPlantIO(plant), SimClock(0.1, plant.step),
                      TrialOptions(seed=3, max_time_s=3, poses_csv=tmp_path / "poses.csv"), names).run()
    res.write(tmp_path)
    bm = BodyMap.from_dict({"e1": "r0", "e2": "r1", "e3": "r2", "object": "object"})
    rec = load_recording(tmp_path, bm)
    assert rec.names == ["r0", "r2"] and rec.robots.shape[1] == 2
    from hil.wheel_mapping import WheelCalibration
    cal = [WheelCalibration(), WheelCalibration(2.0, 2.0), WheelCalibration()]   # r1 is not in it
    cmds = commanded_steps(rec, scn, calibration=cal)
    np.testing.assert_allclose(cmds, commanded_steps(rec, scn), atol=1e-9)
