"""hil sim2real: recordings, open-loop commands, the plant fit, the report and the CLI."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil.clock import SimClock
from hil.fallback import DirectPlantIO, build_plant
from hil.scenarios import get_scenario
from hil.sim2real import (Sim2RealError, commanded_steps, fit_plant,
                          load_recording, with_constants)
from hil.trial import TrialOptions, TrialRunner
from sim_fallback.plant import PlantSettings

HIDDEN = {"traction_force_n": 1.1, "object_friction": 0.35, "robot_object_friction": 0.5}


def record(out: Path, seed: int, constants=HIDDEN, max_time_s=40.0, wheel_factors=None):
    """A 'lab' trial: the plant with hidden constants; returns the commands it was given."""
    scn, st = with_constants(get_scenario("real-robot"), PlantSettings(), constants)
    plant = build_plant(scn, seed, st, wheel_factors=wheel_factors)
    sent = []

    class IO(DirectPlantIO):
        def command(self, steps):
            sent.append(np.array(steps, float))
            super().command(steps)

    res = TrialRunner(scn, plant.frame, IO(plant), SimClock(0.1, plant.step),
                      TrialOptions(seed=seed, max_time_s=max_time_s, poses_csv=out / "poses.csv")).run()
    res.write(out)
    return np.asarray(sent), res


@pytest.fixture(scope="module")
def lab_recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    sent, res = record(out, seed=0, max_time_s=None)
    return out, sent, res


def test_open_loop_commands_are_the_trials_commands(lab_recording):
    out, sent, _ = lab_recording
    rec = load_recording(out)
    cmds = commanded_steps(rec, get_scenario("real-robot"))
    m = min(len(sent), len(cmds))
    assert m > 300
    np.testing.assert_allclose(cmds[:m], sent[:m], atol=1e-6)


def test_fit_recovers_hidden_constants_with_friction_measured(lab_recording):
    out, _, _ = lab_recording
    rec = load_recording(out)
    fit = fit_plant([rec], get_scenario("real-robot"), fixed={"object_friction": 0.35},
                    max_evals=45, max_ticks=300, latency_s=0.0)      # lockstep: no latency
    assert fit.fitted == ["traction_force_n", "robot_object_friction"]
    assert fit.constants["traction_force_n"] == pytest.approx(1.1, rel=0.10)
    assert fit.constants["robot_object_friction"] == pytest.approx(0.5, rel=0.10)
    assert fit.loss < fit.loss_start


def test_bad_recordings_name_the_file(tmp_path):
    with pytest.raises(Sim2RealError, match="no such file"):
        load_recording(tmp_path / "missing")
    (tmp_path / "poses.csv").write_bytes(b"\x00\x01binary")
    with pytest.raises(Sim2RealError, match="poses.csv"):
        load_recording(tmp_path)
    with pytest.raises(Sim2RealError, match="unknown plant constant"):
        fit_plant([], fixed={"gravity": 1.0})


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "hil.cli", "sim2real", *args], capture_output=True,
                          text=True, timeout=600, cwd=cwd)


@pytest.mark.parametrize("args, needle", [
    (["{missing}"], "no such file"),
    (["{rec}", "--fix", "gravity=3"], "--fix"),
    (["{rec}", "--fix", "object_friction=abc"], "not a number"),
    (["{rec}", "--seeds", "0"], "--seeds"),
    (["{rec}", "--map", "{missing}"], "--map"),
    (["{rec}", "--latency", "abc"], "--latency"),
    (["{rec}", "--latency", "0.5"], "--latency"),
])
def test_cli_bad_input_is_one_line(lab_recording, tmp_path, args, needle):
    out_dir = tmp_path / "out"
    subst = {"{rec}": str(lab_recording[0]), "{missing}": str(tmp_path / "nope")}
    r = _cli(*[subst.get(a, a) for a in args], "--out", str(out_dir))
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not out_dir.exists()


def test_cli_report(lab_recording, tmp_path):
    out = tmp_path / "report"
    r = _cli(str(lab_recording[0]), "--out", str(out), "--seeds", "2")
    assert r.returncode == 0, r.stderr
    assert "report in" in r.stdout
    md = (out / "report.md").read_text()
    assert "| recorded | 0 |" in md and md.count("| fallback |") == 2
    assert (out / "overlay.png").stat().st_size > 20_000
    doc = json.loads((out / "sim2real.json").read_text())
    assert [s["seed"] for s in doc["fallback"]] == [0, 1000]


def test_cli_params_must_be_fit_constants(lab_recording, tmp_path):
    r = _cli(str(lab_recording[0]), "--fit", "--params", "traction_force_n,gravity", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "--params" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "o").exists()


def test_twin_plant_constants_are_checked():
    from sim_fallback.lab_sim import plant_settings
    st = plant_settings({"traction_force_n": 1.1, "robot_object_friction": 0.5})
    assert st.traction_force_n == 1.1 and st.robot_object_friction == 0.5
    assert st.traction_torque_nm == pytest.approx(1.1 * 0.053 / 2)
    assert plant_settings(None) == PlantSettings()
    for bad in ({"gravity_mps2": 1.0}, {"traction_force_n": float("nan")}, {"traction_force_n": -1},
                {"traction_force_n": True}, [1, 2]):
        with pytest.raises(ValueError, match="plant"):
            plant_settings(bad)


def test_lab_plant_section_is_bounded():
    from hil.lab_config import LabConfigError, parse_lab_config
    cfg = parse_lab_config({"plant": {"traction_force_n": 1.1, "object_friction": 0.35}})
    assert cfg.plant.constants() == {"traction_force_n": 1.1, "object_friction": 0.35}
    for bad in ({"traction_force_n": 0}, {"object_friction": float("inf")}, {"robot_object_friction": 3},
                {"gravity": 1.0}):
        with pytest.raises(LabConfigError, match="plant"):
            parse_lab_config({"plant": bad})


def test_fallback_trials_of_a_lab_use_its_plant_constants(tmp_path):
    """A lab whose robots push 0.5 N each: five of them (2.5 N) cannot move the 550 g object
    at mu 0.5 (2.7 N); the same trial without the section pushes it towards the goal."""
    from test_server_util import Server, wait_ended
    req = {"mode": "fallback", "scenario": "real-robot", "goal": [0.0, 0.0], "seed": 1, "max_time_s": 150,
           "start": True, "link": "direct"}
    out = {}
    for name, plant in (("weak", {"traction_force_n": 0.5}), ("default", None)):
        cfg = {"plant": plant} if plant else {}
        (tmp_path / name).mkdir()
        with Server(tmp_path / name / "data", config=cfg) as s:
            c = s.client()
            r = c.post("/trials", json=req)
            assert r.status_code == 201, r.text
            out[name] = wait_ended(c, r.json()["id"], 120)
    # the object starts 0.45 m from the goal: the default lab pushes it, the weak one cannot
    default = out["default"]["summary"]
    assert "plant" not in default and default["final_distance_m"] < 0.3, default
    weak = out["weak"]["summary"]
    assert not weak["delivered"] and weak["plant"] == {"traction_force_n": 0.5}
    assert weak["final_distance_m"] > 0.44, weak
