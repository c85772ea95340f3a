"""The lab twin (sim_fallback.lab_sim): hidden per-robot miscalibration that
only calibration recovers, the reset between trials, and `hil calibrate
robots` through the robots' links and the udp-json pose source."""
from __future__ import annotations

import json
import math
import socket
import time
import urllib.request

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from hil.lab_config import parse_lab_config
from hil.model import BodyPose, Frame, wrap_angle
from hil.sources.camera_model import MarkerMount
from hil.sources.latest import MountCorrection
from sim_fallback.lab_sim import LabSim, default_world
from test_server_util import Server, csv_rows, free_port, trial_state, wait_ended, wait_for

SEED = 3


def _post(url):
    req = urllib.request.Request(url, data=b"{}", method="POST")
    with urllib.request.build_opener(urllib.request.ProxyHandler({})).open(req, timeout=5) as r:
        return json.loads(r.read())


def _world(n, seed=SEED):
    port = free_port(socket.SOCK_DGRAM)
    w = default_world(n, port)
    if seed is not None:
        w["miscalibration"] = {"seed": seed}
    return w, port


def test_hidden_miscalibration_is_seeded_bounded_and_absent_from_the_lab_file():
    w, port = _world(3)
    a, b = LabSim(w), LabSim(w)
    assert a.hidden == b.hidden                                      # seeded
    assert a.hidden != LabSim(_world(3, seed=4)[0]).hidden
    for h in a.hidden.values():
        assert 0.003 <= math.hypot(*h["marker_offset_m"]) <= 0.010
        assert math.radians(4.5) <= abs(h["heading_offset_rad"]) <= math.radians(15)
        assert all(0.9 <= f <= 1.1 for f in h["wheel_factors"])
    assert LabSim(_world(3, seed=None)[0]).hidden["e1"]["heading_offset_rad"] == 0.0
    # what the tracker reports is the marker, not the wheel axis
    x, y, yaw = a.marker_pose(0, -0.8, 0.1, 0.3)
    h = a.hidden["e1"]
    assert math.hypot(x + 0.8, y - 0.1) == pytest.approx(math.hypot(*h["marker_offset_m"]))
    assert float(wrap_angle(yaw - 0.3)) == pytest.approx(h["heading_offset_rad"])
    # a world file sets a robot's own values, within bounds
    w["robots"][0]["hidden"] = {"heading_offset_rad": 2.0}
    with pytest.raises(ValueError, match="robots.e1.hidden"):
        LabSim(w)
    with LabSim(_world(2)[0]) as sim:
        cfg = parse_lab_config(sim.lab_config())
        assert all(r.calibration is None and r.marker_mount is None for r in cfg.robots)
        assert cfg.twin.reset_url == sim.reset_url


@settings(max_examples=200, deadline=None)
@given(st.floats(-1, 1), st.floats(-1, 1), st.floats(-3.1, 3.1), st.floats(-0.01, 0.01), st.floats(-0.01, 0.01),
       st.floats(-0.5, 0.5))
def test_mount_correction_inverts_the_marker_pose(x, y, yaw, ox, oy, phi):
    sim = LabSim.__new__(LabSim)
    sim.robots_cfg = [{"name": "e1"}]
    sim.hidden = {"e1": {"marker_offset_m": [ox, oy], "heading_offset_rad": phi}}
    mx, my, myaw = sim.marker_pose(0, x, y, yaw)
    c = MountCorrection({"e1": MarkerMount(ox, oy, phi, 0.05)})
    f = c.apply(Frame(0.0, {"e1": BodyPose(mx, my, myaw), "object": BodyPose(mx, my, myaw)}))
    assert f.bodies["e1"].x == pytest.approx(x, abs=1e-9) and f.bodies["e1"].y == pytest.approx(y, abs=1e-9)
    assert abs(float(wrap_angle(f.bodies["e1"].yaw - yaw))) < 1e-9
    assert f.bodies["object"] == BodyPose(mx, my, myaw)             # only robots with a mount


def test_reset_puts_robots_and_object_back_and_stops_them():
    w, port = _world(2, seed=None)
    with LabSim(w) as sim:
        # drive e1 into the object for a while, through the plant's wheel port
        sim.robots["e1"].wheels.set_wheel_speeds(800, 800)
        wait_for(lambda: sim.state()["robots"]["e1"][0] > -0.7, 10, what="e1 moving")
        r = _post(sim.reset_url)
        assert r["reset"] is True and r["resets"] == 1
        s = sim.state()
        assert np.allclose(s["robots"]["e1"], w["robots"][0]["pose"], atol=1e-9)
        assert np.allclose(s["object"], w["object"]["pose"], atol=1e-9)
        time.sleep(0.3)
        assert np.allclose(sim.state()["robots"]["e1"], w["robots"][0]["pose"], atol=1e-6)   # stopped
        assert sim.commanded()["e1"] == (0.0, 0.0)
        req = urllib.request.Request(sim.reset_url, data=b"{}", method="POST", headers={"Origin": "http://x.example"})
        with pytest.raises(urllib.error.HTTPError):
            urllib.request.build_opener(urllib.request.ProxyHandler({})).open(req, timeout=5)


def test_twin_reset_url_must_be_loopback():
    with pytest.raises(ValueError, match="twin.reset_url"):
        parse_lab_config({"twin": {"reset_url": "http://10.0.0.1:80/reset"}})
    with pytest.raises(ValueError, match="twin.reset_url"):
        parse_lab_config({"twin": {"reset_url": "file:///etc/passwd"}})


def test_server_resets_the_twin_before_each_hardware_trial(tmp_path):
    """Two trials in a row both start from the world's start poses (before:
    the second started where the first left the object)."""
    w, port = _world(3, seed=None)
    with LabSim(w) as sim, Server(tmp_path / "data", sim.lab_config(pose_port=port)) as srv:
        c = srv.client()
        starts = []
        for k in range(2):
            tid = c.post("/trials", json={"mode": "hardware", "goal": [0.65, 0.0], "start": True}).json()["id"]
            wait_for(lambda: trial_state(c, tid)["ticks"] > 60, 30, what="trial ticking")
            c.post(f"/trials/{tid}/stop")
            wait_ended(c, tid, 10)
            assert any("lab twin reset" in e["text"] for e in c.get(f"/trials/{tid}/events").json())
            lines = c.get(f"/trials/{tid}/poses.csv").text.splitlines()
            starts.append(lines[7])
        moved = sim.state()
        assert math.hypot(moved["robots"]["e2"][0] + 0.8, moved["robots"]["e2"][1]) > 0.02   # trials moved robots
        for row in starts:
            vals = [float(v) for v in row.split(",")[2:] if v]
            assert vals, row
        assert starts[0].split(",")[2:] == pytest.approx(starts[1].split(",")[2:]) or \
            np.allclose([float(v) for v in starts[0].split(",")[2:]], [float(v) for v in starts[1].split(",")[2:]],
                        atol=0.005)


def test_calibrate_robots_through_links_and_the_udp_source_recovers_the_hidden_values(tmp_path):
    from calibration.lab_rig import SourceRig
    from calibration.robots import calibrate_robots
    w, port = _world(2)
    with LabSim(w) as sim:
        cfg = parse_lab_config(sim.lab_config(pose_port=port))
        rig = SourceRig(cfg)
        try:
            res = calibrate_robots(rig)
        finally:
            rig.close()
        time.sleep(0.2)
        assert sim.commanded() == {"e1": (0.0, 0.0), "e2": (0.0, 0.0)}       # every path ends in stop
    print("\n" + res.report())
    for r in res.robots:
        h = sim.hidden[r.name]
        assert r.marker_id == f"epuck{r.name[1:]}"
        m = r.fit.mount
        assert abs(math.degrees(float(wrap_angle(m.heading_offset_rad - h["heading_offset_rad"])))) < 1.5
        assert 1000 * math.hypot(m.offset_x_m - h["marker_offset_m"][0], m.offset_y_m - h["marker_offset_m"][1]) < 3
        assert abs(r.fit.wheels.left_factor / h["wheel_factors"][0] - 1) < 0.03
        assert abs(r.fit.wheels.right_factor / h["wheel_factors"][1] - 1) < 0.03


def test_rest_robots_calibration_drives_the_lab_and_writes_the_lab_file(tmp_path):
    from hil.lab_config import load_lab_config, parse_lab_config as parse, save_lab_config
    w, port = _world(2)
    with LabSim(w) as sim:
        lab = tmp_path / "lab.yaml"
        save_lab_config(parse(sim.lab_config(pose_port=port)), lab)
        with Server(tmp_path / "data", extra=("--config", str(lab))) as srv:
            c = srv.client()
            # cancelled mid-way: the robots are stopped, nothing is written
            jid = c.post("/calibrations/robots", json={}).json()["id"]
            wait_for(lambda: c.get(f"/calibrations/{jid}").json()["progress"] > 0.1, 30, what="progress")
            assert c.post("/trials", json={"mode": "hardware", "start": True}).status_code == 409   # robots busy
            assert c.post(f"/calibrations/{jid}/cancel").json()["ok"]
            j = wait_for(lambda: (lambda j: j if j["state"] != "running" else None)(
                c.get(f"/calibrations/{jid}").json()), 10, what="cancelled")
            assert j["state"] == "cancelled"
            time.sleep(0.3)
            assert sim.commanded() == {"e1": (0.0, 0.0), "e2": (0.0, 0.0)}
            assert load_lab_config(lab).robot("e1").calibration is None
            jid = c.post("/calibrations", json={"kind": "robots", "params": {"robots": ["e2"]}}).json()["id"]
            j = wait_for(lambda: (lambda j: j if j["state"] != "running" else None)(
                c.get(f"/calibrations/{jid}").json()), 60, what="robots job")
            assert j["state"] == "finished", j["message"]
            assert set(j["result"]["robots"]) == {"e2"}
            cfg = load_lab_config(lab)
            h = sim.hidden["e2"]
            assert cfg.robot("e1").calibration is None
            assert abs(cfg.robot("e2").calibration.right_factor / h["wheel_factors"][1] - 1) < 0.04
            assert c.get("/config").json()["robots"][1]["marker_mount"] is not None
            time.sleep(0.3)
            assert sim.commanded() == {"e1": (0.0, 0.0), "e2": (0.0, 0.0)}


def test_a_link_that_drops_mid_routine_drives_that_robot_again_then_gives_up():
    from calibration.errors import CalibrationError, LinkInterrupted
    from calibration.rig import FallbackRig
    from calibration.robots import calibrate_robots

    class Flaky:
        def __init__(self, rig, drops):
            self.rig, self.drops, self.calls, self.stops, self.link_retries = rig, set(drops), 0, 0, 1

        def __getattr__(self, k):
            return getattr(self.rig, k)

        def step(self, cmd):
            self.calls += 1
            if self.calls in self.drops:
                raise LinkInterrupted("link lost to r0")
            return self.rig.step(cmd)

        def recover(self):
            self.rig.stop()
            return self.rig.observe()

        def stop(self):
            self.stops += 1
            self.rig.stop()

    rig = FallbackRig(n_robots=2, seed=1)
    try:
        res = calibrate_robots(Flaky(rig, {10}))
        assert [r.name for r in res.robots] == ["r0", "r1"]
        assert any("driven again" in w for w in res.warnings)
        assert res.by_name()["r0"].marker_id == rig.hidden.marker_ids["r0"]
        flaky = Flaky(rig, {3, 40})
        with pytest.raises(CalibrationError, match="tried 2 times"):
            calibrate_robots(flaky)
        assert flaky.stops >= 1
    finally:
        rig.close()
