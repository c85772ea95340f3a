"""One lab model in use (issue 22 item 5): the conversions are LabConfig's and
every consumer reads them; nothing else quotes the dictionary or takes objects[0]."""
from __future__ import annotations

import ast
import math
from pathlib import Path

import pytest

from hil.lab_config import LabConfig, LabConfigError, parse_lab_config, with_robot_results
from hil.limits import BOARD_DICTIONARY, MARKER_DICTIONARY
from hil.wheel_mapping import WheelCalibration, holonomic_to_steps

ROOT = Path(__file__).resolve().parents[1]
LAB = {"arena": {"width_m": 2.0, "height_m": 2.0,
                 "floor_markers": [{"id": 3, "x": 1.0, "y": -1.0, "yaw": 0.5, "side_m": 0.07, "height_m": 0.01}]},
       "objects": [{"name": "object", "marker_id": 60, "pose": [-0.45, 0.0, 0.0]}],
       "robots": [{"name": f"e{i}", "marker_id": 10 + i, "port": f"/dev/pts/{90 + i}"} for i in (1, 2, 3)]}


def _calibrated() -> LabConfig:
    return with_robot_results(parse_lab_config(LAB), {"e2": {
        "calibration": {"left_factor": 0.9, "right_factor": 1.1, "axle_m": 0.05},
        "marker_mount": {"offset_x_m": 0.01, "offset_y_m": -0.002, "heading_offset_rad": 0.1, "height_m": 0.04}}})


def test_wheel_calibrations_one_behaviour_neutral_for_uncalibrated_refused_for_unknown():
    """Before: hil.lab_config.wheel_calibrations gave None for a lab with no calibrated
    robot and KeyError for an unknown name; calibration.lab_config's gave neutral values
    for both (a misspelled robot silently uncalibrated)."""
    plain = parse_lab_config(LAB)
    assert plain.wheel_calibrations(["e1", "e2"]) == [WheelCalibration(), WheelCalibration()]
    w = _calibrated().wheel_calibrations(["e2", "e1"])
    assert w == [WheelCalibration(0.9, 1.1, 0.05), WheelCalibration()]
    with pytest.raises(LabConfigError, match="no robot 'e9'.*e1, e2, e3"):
        plain.wheel_calibrations(["e1", "e9"])
    import calibration.lab_config as cal_lab
    import hil.lab_config as hil_lab
    assert not hasattr(cal_lab, "wheel_calibrations") and not hasattr(hil_lab, "wheel_calibrations")


def test_neutral_calibrations_drive_exactly_as_no_calibration():
    """The neutral list (now given for an uncalibrated lab) is the old None, bit for bit."""
    from hil.model import EPUCK1
    import numpy as np
    rng = np.random.default_rng(7)
    v, yaw = rng.uniform(-0.1, 0.1, (3, 2)), rng.uniform(-math.pi, math.pi, 3)
    for mode in ("sim", "epuck"):
        a = holonomic_to_steps(v, yaw, EPUCK1, mode, 0.1, None)
        b = holonomic_to_steps(v, yaw, EPUCK1, mode, 0.1, parse_lab_config(LAB).wheel_calibrations(["e1", "e2", "e3"]))
        assert (a == b).all()


def test_marker_mounts_and_floor_markers_are_the_models_conversions():
    from hil.sources.camera_model import FloorMarker, MarkerMount
    from hil.sources.factory import lab_mounts
    cfg = _calibrated()
    assert cfg.marker_mounts() == {"e2": MarkerMount(0.01, -0.002, 0.1, 0.04)}
    assert cfg.floor_markers() == [FloorMarker(3, 1.0, -1.0, 0.5, 0.07, 0.01)]
    udp = cfg.model_copy(update={"pose_source": cfg.pose_source.model_copy(update={"kind": "udp-json"})})
    assert lab_mounts(udp) == cfg.marker_mounts()


def test_the_tracker_takes_dictionary_sizes_mounts_floor_and_object_from_the_model():
    pytest.importorskip("cv2")
    from hil.sources.aruco_tracker import tracker_from_lab_config
    cfg = _calibrated()
    assert cfg.markers is None and cfg.marker_settings.dictionary == MARKER_DICTIONARY
    t = tracker_from_lab_config(cfg)
    reg = t.registry
    assert set(reg.floor_markers) == {3} and reg.floor_markers[3] == cfg.floor_markers()[0]
    assert t.calibration["12"] == cfg.robot("e2").marker_mount.mount()
    cfg2 = cfg.model_copy(update={"markers": cfg.marker_settings.model_copy(update={"dictionary": "DICT_6X6_250"})})
    import cv2
    d = tracker_from_lab_config(cfg2).dictionary
    assert d.bytesList.shape == cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250).bytesList.shape


def test_a_second_object_is_refused_with_a_clear_message():
    """Before: up to 8 objects were accepted and every consumer silently used the first."""
    two = {**LAB, "objects": [LAB["objects"][0], {"name": "box2", "marker_id": 61, "pose": [0.3, 0.0, 0.0]}]}
    with pytest.raises(LabConfigError, match="objects.*exactly one object.*got 2"):
        parse_lab_config(two)
    with pytest.raises(LabConfigError, match="objects.*exactly one object.*got 0"):
        parse_lab_config({**LAB, "objects": []})
    cfg = parse_lab_config(LAB)
    assert cfg.object is cfg.objects[0] and cfg.object.marker_id == 60


def _sources():
    for d in ("hil", "calibration", "sim_fallback"):
        yield from sorted((ROOT / d).rglob("*.py"))


def test_the_dictionary_names_are_quoted_only_in_the_module_of_constants():
    """Before: "DICT_4X4_100" / "DICT_5X5_100" were literals in 7 modules."""
    quoted = []
    for p in _sources():
        if p.relative_to(ROOT).as_posix() == "hil/limits.py":
            continue
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Constant) and node.value in (MARKER_DICTIONARY, BOARD_DICTIONARY):
                quoted.append(f"{p.relative_to(ROOT)}:{node.lineno}")
            if isinstance(node, ast.Attribute) and node.attr in (MARKER_DICTIONARY, BOARD_DICTIONARY):
                quoted.append(f"{p.relative_to(ROOT)}:{node.lineno}")
    assert quoted == []
    assert MARKER_DICTIONARY != BOARD_DICTIONARY


def test_no_consumer_indexes_the_objects_list():
    """Before: objects[0] in five modules; now the model's one accessor."""
    found = []
    for p in _sources():
        if p.relative_to(ROOT).as_posix() == "hil/lab_config.py":
            continue
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Subscript) and isinstance(node.value, ast.Attribute) \
                    and node.value.attr == "objects":
                found.append(f"{p.relative_to(ROOT)}:{node.lineno}")
    assert found == []


def test_the_servers_lab_copy_is_written_atomically_and_keeps_a_backup(tmp_path, monkeypatch):
    """Before: ServerSettings.save_config wrote DATA/lab_config.json with write_text (no
    fsync, no rename, no backup: a crash mid-write left half a file, and the server
    would not start from it)."""
    import json
    import os
    from hil.grf_server import ServerSettings
    s = ServerSettings(data_dir=tmp_path)
    first, second = parse_lab_config(LAB), parse_lab_config({**LAB, "name": "lab2"})
    p = s.save_config(first)
    assert p == tmp_path / "lab_config.json" and json.loads(p.read_text())["name"] == "lab"
    synced, real_fsync = [], os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(fd), real_fsync(fd))[1])
    s.save_config(second)
    assert synced, "the new copy was not fsynced before it replaced the old"
    assert json.loads(p.read_text())["name"] == "lab2"
    assert json.loads((tmp_path / "lab_config.json.bak").read_text())["name"] == "lab"
    # a write that fails before its rename leaves the previous copy whole, and no temporary file
    def refuse(*a):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(os, "replace", refuse)
    with pytest.raises(OSError):
        s.save_config(parse_lab_config({**LAB, "name": "lab3"}))
    assert json.loads(p.read_text())["name"] == "lab2"
    assert sorted(f.name for f in tmp_path.iterdir()) == ["lab_config.json", "lab_config.json.bak"]
    monkeypatch.undo()
    assert ServerSettings(data_dir=tmp_path).config.name == "lab2"     # the server starts from it


def _world():
    from sim_fallback.lab_sim import default_world
    return default_world(2, pose_port=5999)


@pytest.mark.parametrize("key, value, field", [
    ("pose_rate_hz", 0, "pose_rate_hz"),                        # before: ZeroDivisionError in the twin
    ("wifi_port", 70000, "wifi_port"),                          # before: an OSError at start
    ("pose_rat_hz", 10, "pose_rat_hz"),                         # before: a typo, silently ignored
    ("radio", "perfect", "radio"),                              # before: only checked per robot at start
    ("camera", {"fps": -1.0}, "camera.fps"),
    ("plant", {"traction_force_n": True}, "plant"),
])
def test_a_world_with_a_bad_value_is_refused_naming_the_field(key, value, field):
    from sim_fallback.lab_sim import LabSim
    from sim_fallback.world_settings import WorldError
    w = {**_world(), key: value}
    with pytest.raises(WorldError, match=rf"^world: {field}"):
        LabSim(w)


def test_a_bad_robot_or_object_value_in_the_world_is_refused():
    from sim_fallback.lab_sim import LabSim
    from sim_fallback.world_settings import WorldError
    w = _world()
    w["object"]["mass_kg"] = "1"                                 # before: float("1"), accepted
    with pytest.raises(WorldError, match=r"object\.mass_kg"):
        LabSim(w)
    w = _world()
    w["robots"][1]["name"] = w["robots"][0]["name"]
    with pytest.raises(WorldError, match="used twice"):
        LabSim(w)
    w = _world()
    w["robots"][0]["pose"] = [float("nan"), 0.0, 0.0]
    with pytest.raises(WorldError, match=r"robots\.0\.pose"):
        LabSim(w)


def test_the_twin_reads_the_validated_world_and_keeps_its_defaults():
    from sim_fallback.lab_sim import LabSim
    from sim_fallback.world_settings import WorldSettings
    w = _world()
    sim = LabSim(w)
    assert isinstance(sim.world_settings, WorldSettings)
    assert sim.world_settings.robots[0].name == "e1" and sim.world_settings.pose_rate_hz == 50.0
    assert sim.pose_period_s == pytest.approx(1 / 50) and sim.poses_to == ("127.0.0.1", 5999)
    assert "miscalibration" not in sim.world and sim.radio == "realistic" and sim.wifi_port == 1000
    assert LabSim(sim.world_settings).world == sim.world          # typed settings are accepted as they are
