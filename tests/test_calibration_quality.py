"""A robot calibration never saves a bad result (issue 21 item 10): robots
bunched at the object (as a trial leaves them) are refused before anything
drives, through ``POST /calibrations/robots`` and ``hil calibrate robots``
on the lab twin; a result failing its checks (axle, wheel-factor band from
the lab file, fit residual, touching another body) is not written and the
run ends failed naming the robot and the check; every write of the lab file
keeps the previous one as ``lab.yaml.bak``."""
from __future__ import annotations

import copy
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from calibration.errors import CalibrationError
from calibration.rig import FallbackRig, HiddenMiscalibration
from calibration.robot_fit import RobotFit
from calibration.robots import RoutinePlan, calibrate_robots, quality_problems, touched
from hil.lab_config import CalibrationChecksModel, load_lab_config, parse_lab_config, save_lab_config
from hil.model import EPUCK1
from hil.sources.camera_model import MarkerMount
from hil.wheel_mapping import WheelCalibration
from sim_fallback.lab_sim import LabSim, default_world
from test_server_util import ROOT, Server, free_port, wait_for

PREVIOUS = {"left_factor": 0.97, "right_factor": 1.03, "axle_m": 0.0531, "fit_rms_position_mm": 0.8}


def _fit(left=1.0, right=1.0, axle=0.053, rms=0.5):
    return RobotFit(MarkerMount(0, 0, 0, 0.05), WheelCalibration(left, right, axle), (0, 0, 0), rms, 0.3, 100)


def test_quality_checks_name_each_failure_and_take_the_band_from_the_lab_file():
    assert quality_problems(_fit(), EPUCK1) == []
    bad = quality_problems(_fit(0.55, 0.57, 0.0272, 9.0), EPUCK1)
    assert len(bad) == 4, bad
    assert bad[0].startswith("axle 27.2 mm is 49 % off the spec's 53.0 mm")
    assert "left wheel factor 0.550 outside [0.8, 1.25]" in bad[1]
    assert "fit residual 9.0 mm RMS over 6 mm" in bad[3]
    wide = parse_lab_config({"calibration_checks": {"wheel_factor_min": 0.5}}).calibration_checks
    assert quality_problems(_fit(0.55, 0.57), EPUCK1, wide) == []
    with pytest.raises(Exception, match="wheel_factor_min"):
        parse_lab_config({"calibration_checks": {"wheel_factor_min": 0.1}})
    assert CalibrationChecksModel().axle_tolerance == 0.10


def test_touched_sees_a_body_that_moved_and_not_jitter():
    plan = RoutinePlan()
    rng = np.random.default_rng(0)
    still = [{1: (0.0, 0.0, 0.0), 2: (0.3 + rng.normal(0, 0.001), 0.0, rng.normal(0, 0.01))} for _ in range(60)]
    assert touched(still, [None] * 60, 1, plan) == []
    pushed = [dict(p) for p in still]
    for p in pushed[30:]:
        p[2] = (0.315, 0.0, 0.0)
    assert touched(pushed, [None] * 60, 1, plan) == ["body 2 moved 15 mm"]
    objects = [(0.0, 0.5, 0.0)] * 30 + [(0.0, 0.52, 0.0)] * 30
    assert touched(still, objects, 1, plan) == ["the object moved 20 mm"]


def test_a_robot_with_out_of_band_wheels_is_not_written_the_others_are():
    names = ["r0", "r1", "r2"]
    hidden = HiddenMiscalibration.random(names, 3)
    hidden.wheel_factors[1] = (0.55, 0.57)                 # r1: half its speed, as in the issue
    rig = FallbackRig(n_robots=3, seed=3, hidden=hidden)
    try:
        res = calibrate_robots(rig)
    finally:
        rig.close()
    print("\n" + res.report())
    assert list(res.rejected) == ["r1"] and "wheel factor" in " ".join(res.rejected["r1"])
    assert sorted(res.config_section()) == ["r0", "r2"]
    msg = res.failure()
    assert "not written for r1" in msg and "written for r0, r2" in msg


class Pushing:
    """A rig in which robot ``victim``'s marker is seen 2 cm off from tick
    ``at`` on (as if the robot driven then had shoved it)."""

    def __init__(self, rig, victim, at):
        self.rig, self.victim, self.at, self.n = rig, victim, at, 0

    def __getattr__(self, k):
        return getattr(self.rig, k)

    def step(self, cmd):
        t, poses = self.rig.step(cmd)
        self.n += 1
        if self.n >= self.at and self.victim in poses:
            x, y, a = poses[self.victim]
            poses[self.victim] = (x + 0.02, y, a)
        return t, poses


def test_a_robot_that_moves_another_body_is_rejected_as_touching():
    rig = FallbackRig(n_robots=2, seed=1)
    try:
        res = calibrate_robots(Pushing(rig, rig.hidden.marker_ids["r1"], 20))   # while r0 drives
    finally:
        rig.close()
    print("\n" + res.report())
    assert list(res.rejected) == ["r0"], res.rejected
    assert any("touched another body" in w and "moved 20 mm" in w for w in res.rejected["r0"]), res.rejected
    assert list(res.config_section()) == ["r1"]


# ------------------------------------------------ bunched robots on the twin
def bunched_twin(n=3):
    """The twin with its robots bunched behind the object, touching it and
    nearly each other, as a transport trial leaves them."""
    port = free_port(socket.SOCK_DGRAM)
    w = default_world(n, port)
    w["miscalibration"] = {"seed": 3}
    ox = w["object"]["pose"][0] - w["object"]["size"][0] / 2          # the object's back face
    for i, r in enumerate(w["robots"]):
        r["pose"] = [ox - 0.038, 0.085 * (i - (n - 1) / 2), 0.0]
    sim = LabSim(w).start()
    cfg = sim.lab_config(pose_port=port)
    for r in cfg["robots"]:
        r["calibration"] = dict(PREVIOUS)                              # a good earlier calibration
    return sim, cfg


def no_wheel_turned(sim, since):
    return all(l == 0 and r == 0 for log in sim.speed_log.values() for t, l, r in log if t >= since)


@pytest.fixture
def bunched(tmp_path):
    sim, cfg = bunched_twin()
    lab = tmp_path / "lab.yaml"
    save_lab_config(parse_lab_config(cfg), lab)
    try:
        yield sim, lab
    finally:
        sim.close()


def test_post_calibrations_robots_with_bunched_robots_is_refused_and_keeps_the_calibration(bunched, tmp_path):
    sim, lab = bunched
    before = lab.read_bytes()
    with Server(tmp_path / "data", extra=("--config", str(lab))) as srv:
        c = srv.client()
        t0 = time.monotonic()
        jid = c.post("/calibrations/robots", json={}).json()["id"]
        job = wait_for(lambda: (lambda j: j if j["state"] != "running" else None)(
            c.get(f"/calibrations/{jid}").json()), 60, 0.1, "the job to end")
        print("job:", job["state"], job["message"])
        assert job["state"] == "failed", job
        assert "too close" in job["message"] and "e1" in job["message"] and "e2" in job["message"], job
        assert no_wheel_turned(sim, t0)
        assert lab.read_bytes() == before                             # the previous calibration stays
        assert all(r["calibration"]["left_factor"] == PREVIOUS["left_factor"]
                   for r in c.get("/config").json()["robots"])


def test_hil_calibrate_robots_with_bunched_robots_is_one_line_and_writes_nothing(bunched):
    sim, lab = bunched
    before = lab.read_bytes()
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "hil.cli", "calibrate", "robots", "--config", str(lab), "--quiet"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    print("calibrate robots:", p.stderr.strip())
    # one error line (a warning about the unsigned pose stream may come before it)
    lines = [ln for ln in p.stderr.strip().splitlines() if "is unsigned" not in ln]
    assert p.returncode == 2 and len(lines) == 1 and "too close" in lines[0], p.stderr + p.stdout
    assert no_wheel_turned(sim, t0)
    assert lab.read_bytes() == before
    assert not lab.with_name("lab.yaml.bak").exists()


def test_every_write_keeps_the_previous_file_as_bak(tmp_path):
    lab = tmp_path / "lab.yaml"
    cfg = parse_lab_config({"name": "first"})
    save_lab_config(cfg, lab)
    assert not (tmp_path / "lab.yaml.bak").exists()
    first = lab.read_bytes()
    lab.chmod(0o640)
    save_lab_config(parse_lab_config({"name": "second"}), lab)
    assert (tmp_path / "lab.yaml.bak").read_bytes() == first
    assert load_lab_config(lab).name == "second"
    assert (tmp_path / "lab.yaml.bak").stat().st_mode & 0o777 == 0o640
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lab.yaml", "lab.yaml.bak"]
