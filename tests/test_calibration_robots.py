"""The robot routine against the fallback plant with hidden per-robot
miscalibration and a shuffled robot <-> marker mapping; the results in the
lab configuration, used by the tracker and the trial runner."""
import math

import numpy as np
import pytest

from calibration.lab_config import load_config, robot_marker_ids, store_robot_results, write_config
from calibration.rig import FallbackRig, HiddenMiscalibration
from calibration.robots import calibrate_robots
from calibration.trial_check import format_comparison, run_check_trial
from hil.model import wrap_angle
from hil.sources.aruco_tracker import ArucoTracker, MarkerRegistry

SEED = 3


@pytest.fixture(scope="module")
def calibrated():
    rig = FallbackRig(seed=SEED)
    try:
        res = calibrate_robots(rig)
    finally:
        rig.close()
    return rig, res


def test_hidden_truth_is_what_the_brief_asks():
    h = HiddenMiscalibration.random([f"r{i}" for i in range(5)], SEED)
    assert sorted(h.marker_ids.values()) == list(range(10, 15))
    assert list(h.marker_ids.values()) != list(range(10, 15))       # shuffled
    assert all(abs(m.heading_offset_rad) <= math.radians(15) for m in h.mounts.values())
    assert all(math.hypot(m.offset_x_m, m.offset_y_m) <= 0.010 for m in h.mounts.values())
    assert np.all((h.wheel_factors >= 0.9) & (h.wheel_factors <= 1.1))


def test_routine_recovers_hidden_calibration(calibrated):
    rig, res = calibrated
    h = rig.hidden
    print("\n" + res.report())
    rows = []
    for r in res.robots:
        i = rig.robot_names.index(r.name)
        m, f = h.mounts[r.name], h.wheel_factors[i]
        fm, w = r.fit.mount, r.fit.wheels
        d_head = math.degrees(float(wrap_angle(fm.heading_offset_rad - m.heading_offset_rad)))
        d_off = 1000 * math.hypot(fm.offset_x_m - m.offset_x_m, fm.offset_y_m - m.offset_y_m)
        d_l, d_r = 100 * (w.left_factor / f[0] - 1), 100 * (w.right_factor / f[1] - 1)
        rows.append((r.name, r.marker_id, h.marker_ids[r.name], d_head, d_off, d_l, d_r, 1000 * w.axle_m))
        print(f"{r.name}: marker {r.marker_id} (true {h.marker_ids[r.name]}), heading err {d_head:+.3f} deg "
              f"(true {math.degrees(m.heading_offset_rad):+.1f}), offset err {d_off:.2f} mm "
              f"(true {1000 * math.hypot(m.offset_x_m, m.offset_y_m):.1f}), wheel err L {d_l:+.2f} % R {d_r:+.2f} % "
              f"(true {f[0]:.3f} {f[1]:.3f}), axle {1000 * w.axle_m:.2f} mm, lag {1000 * r.fit.latency_s:.0f} ms")
    print(f"driving time {res.sim_time_s:.1f} s simulated, {rig.frames_rendered} camera frames")
    assert len(rows) == 5
    for name, mid, true_id, d_head, d_off, d_l, d_r, axle in rows:
        assert mid == true_id, f"{name} identified as marker {mid}, is {true_id}"
        assert abs(d_head) < 1.0
        assert d_off < 2.0
        assert abs(d_l) < 2.0 and abs(d_r) < 2.0
        assert abs(axle - 53.0) < 1.0
    assert res.sim_time_s < 40


def test_results_go_to_the_config_and_the_tracker_uses_them(tmp_path, calibrated):
    rig, res = calibrated
    lab = tmp_path / "lab.yaml"
    write_config(lab, {"robots": [{"name": n, "port": f"/dev/rfcomm{i}", "rigid_body": f"b{i}"}
                                  for i, n in enumerate(rig.robot_names)]})
    store_robot_results(lab, res.config_section())
    cfg = load_config(lab)
    assert robot_marker_ids(cfg) == rig.hidden.marker_ids
    wc = cfg.wheel_calibrations(rig.robot_names)
    assert [w.left_factor for w in wc] == [res.by_name()[n].fit.wheels.left_factor for n in rig.robot_names]
    # the tracker with the calibrated mounts sees the wheel-axis poses; without, the marker's
    rig2 = FallbackRig(seed=SEED)
    try:
        reg = MarkerRegistry()
        for nm, mid in robot_marker_ids(cfg).items():
            reg.add_robot(nm, mid, side_m=rig2.marker_side_m, height_m=rig2.marker_height_m)
        errs = {}
        for label, cal in (("on", cfg.marker_mounts()), ("off", None)):
            tr = ArucoTracker(reg, intrinsics=rig2.camera.intrinsics, homography=rig2.tracker.homography,
                              arena=rig2.arena, calibration=cal)
            truth = rig2.plant.frame(rig2.robot_names)
            frame = tr.process(rig2.camera.render(truth), t=0.0)
            errs[label] = [(1000 * math.hypot(frame.bodies[n].x - truth.bodies[n].x, frame.bodies[n].y - truth.bodies[n].y),
                            abs(math.degrees(float(wrap_angle(frame.bodies[n].yaw - truth.bodies[n].yaw)))))
                           for n in rig2.robot_names]
        print("\ntracked pose error per robot (mm, deg): calibration on", np.round(errs["on"], 2).tolist(),
              "off", np.round(errs["off"], 2).tolist())
        assert max(e[0] for e in errs["on"]) < 2.5 and max(e[1] for e in errs["on"]) < 1.5
        assert max(e[1] for e in errs["off"]) > 5
    finally:
        rig2.close()


def test_trial_with_and_without_calibration(calibrated):
    _, res = calibrated
    factory = lambda: FallbackRig(seed=SEED)
    on = run_check_trial(factory, res, True, SEED, "projected", max_time_s=400)
    off = run_check_trial(factory, res, False, SEED, "projected", max_time_s=400)
    print("\n" + format_comparison(on, off))
    assert on.delivered


def test_robot_that_does_not_move_is_an_error_and_writes_nothing(tmp_path, capsys):
    from hil.cli import main
    lab = tmp_path / "lab.yaml"
    rc = main(["calibrate", "robots", "--fallback", "--robots", "2", "--stuck", "r1", "--seed", "4",
               "--config", str(lab), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "robot 'r1' did not move when driven" in err
    assert not lab.exists()


def test_results_merge_into_the_configured_robots_in_place(tmp_path):
    """The routine's results go into the robots the lab file already has (by
    name): every other field and section is kept, no robot is added; a result
    for a robot the file does not have is an error and writes nothing."""
    from calibration.errors import CalibrationError
    from hil.lab_config import load_lab_config
    lab = tmp_path / "lab.yaml"
    write_config(lab, {"arena": {"width_m": 2.0, "height_m": 2.0},
                       "robots": [{"name": "r0", "marker_id": 99, "port": "/dev/rfcomm0"},
                                  {"name": "r1", "rigid_body": "epuck1", "port": "/dev/rfcomm1",
                                   "protocol": "epuck2"}],
                       "pose_source": {"kind": "udp-json", "port": 5006}})
    section = {"r0": {"marker_id": 12, "marker_mount": {"offset_x_m": 0.004, "offset_y_m": 0.0,
                                                         "heading_offset_rad": 0.1, "height_m": 0.05},
                      "calibration": {"left_factor": 0.95, "right_factor": 1.05, "axle_m": 0.0531}},
               "r1": {"marker_mount": {"offset_x_m": 0.0, "offset_y_m": 0.002,
                                       "heading_offset_rad": -0.1, "height_m": 0.05},
                      "calibration": {"left_factor": 1.0, "right_factor": 0.98, "axle_m": 0.0529}}}
    store_robot_results(lab, section)
    cfg = load_lab_config(lab)
    assert [r.name for r in cfg.robots] == ["r0", "r1"]
    assert cfg.robot("r1").protocol == "epuck2" and cfg.robot("r1").rigid_body == "epuck1"
    assert cfg.pose_source.port == 5006
    assert robot_marker_ids(cfg) == {"r0": 12}
    assert cfg.marker_mounts()["r0"].heading_offset_rad == 0.1
    assert cfg.wheel_calibrations(["r1", "r0"])[1].left_factor == 0.95
    before = lab.read_bytes()
    with pytest.raises(CalibrationError, match="no robot 'r7'"):
        store_robot_results(lab, {"r7": section["r1"]})
    assert lab.read_bytes() == before
