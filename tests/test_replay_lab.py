"""``hil replay FILE --config lab.yaml --map MAP.yaml`` with real and synthetic
Motive exports, and the REST replay's body map: every map or file problem is
one line with exit status 2, the lab's arena / goal / floor transform are used,
poses outside the arena are refused with the frame and body named."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from hil.model import BodyPose, Frame
from shared_data import MOTIVE_TESTDATA
from hil.sources.motive_csv import MotiveCsvWriter, read_motive_metadata

ROOT = Path(__file__).resolve().parents[1]
TESTDATA = MOTIVE_TESTDATA      # ../shared/testdata/motive (tests/shared_data.py)
MOVEMENT = TESTDATA / "motive_1_23_movement_data.csv"   # 1.23, rigid bodies device02/03/05
DECAR = TESTDATA / "motive_1_23_decar.csv"              # 1.23, one rigid body, its markers, markers
needs_real = pytest.mark.skipif(not MOVEMENT.is_file() or not DECAR.is_file(),
                                reason=f"real Motive exports not present in {TESTDATA}")


def hil(*args, cwd: Path, timeout: float = 180) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "hil.cli", *map(str, args)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


def one_line_error(p: subprocess.CompletedProcess, *parts: str) -> str:
    assert p.returncode == 2, (p.returncode, p.stdout, p.stderr)
    assert "Traceback" not in p.stderr
    lines = p.stderr.splitlines()
    assert len(lines) == 1, p.stderr
    for s in parts:
        assert s in lines[0], (s, lines[0])
    return lines[0]


def write_yaml(path: Path, data) -> Path:
    path.write_text(yaml.safe_dump(data))
    return path


def synthetic_take(path: Path, names=("a", "b", "box"), n=30, bone=False) -> Path:
    """Two robots approaching a box, written as a Motive 1.23 export; with
    ``bone`` the assets are skeleton bones (Type "Bone") instead of rigid bodies."""
    w = MotiveCsvWriter(path, list(names), frame_rate_hz=10)
    for k in range(n):
        w.write_frame(Frame(k * 0.1, {names[0]: BodyPose(-0.8 + 0.01 * k, 0.2, 0.0),
                                      names[1]: BodyPose(-0.8 + 0.01 * k, -0.2, 0.0),
                                      names[2]: BodyPose(-0.45, 0.0, 0.0)}, k))
    w.close()
    if bone:
        lines = path.read_bytes().split(b"\r\n")
        assert lines[2].startswith(b",Type,")
        lines[2] = lines[2].replace(b"Rigid Body", b"Bone")
        path.write_bytes(b"\r\n".join(lines))
    return path


def marker_only_take(path: Path) -> Path:
    hdr = ["Format Version,1.23,Take Name,m,Rotation Type,Quaternion,Length Units,Meters", "",
           ",Type,Marker,Marker,Marker,Marker,Marker,Marker",
           ",Name,M1,M1,M1,M2,M2,M2", ",ID,1,1,1,2,2,2",
           ",,Position,Position,Position,Position,Position,Position",
           "Frame,Time (Seconds),X,Y,Z,X,Y,Z"]
    rows = [f"{k},{k * 0.01:.6f},0.1,0.0,0.2,0.3,0.0,0.1" for k in range(5)]
    path.write_text("\r\n".join(hdr + rows) + "\r\n")
    return path


def lab(tmp_path: Path, **over) -> Path:
    cfg = {"arena": {"width_m": 2.0, "height_m": 3.0, "goal": [0.5, 0.5]},
           "objects": [{"name": "box", "rigid_body": "device05", "shape": "rectangle", "size": [0.1, 0.2]}],
           "robots": [{"name": "e1", "rigid_body": "device02", "port": "/dev/rfcomm0"},
                      {"name": "e2", "rigid_body": "device03", "port": "/dev/rfcomm1"}],
           "pose_source": {"kind": "natnet", "floor_transform": {"offset_y_m": 1.35}}}
    cfg.update(over)
    return write_yaml(tmp_path / "lab.yaml", cfg)


# ----------------------------------------------------------------- real data
@needs_real
def test_real_export_with_three_rigid_bodies_replays_against_a_lab_arena(tmp_path):
    md = read_motive_metadata(MOVEMENT)
    assert md.format_version == "1.23" and len(md.rigid_bodies) == 3
    cfg = lab(tmp_path)
    p = hil("replay", MOVEMENT, "--config", cfg, "--out", tmp_path / "o", "--no-record", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["ended_by"] == "source_ended" and s["robots"] == 2
    v = np.load(tmp_path / "o" / "chosen_velocities.npy")
    assert v.shape[1:] == (2, 2) and len(v) >= 90       # 9.3 s of recording at the 10 Hz tick
    assert np.isfinite(v).all() and np.abs(v).max() > 0


@needs_real
def test_real_export_with_an_explicit_map_and_lab_robot_names(tmp_path):
    cfg = lab(tmp_path)
    m = write_yaml(tmp_path / "map.yaml", {"device02": "e2", "device03": "e1", "device05": "object"})
    p = hil("replay", MOVEMENT, "--config", cfg, "--map", m, "--out", tmp_path / "o", "--no-record",
            cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["robots"] == 2


@needs_real
def test_poses_outside_the_arena_are_refused_with_frame_and_body(tmp_path):
    m = write_yaml(tmp_path / "map.yaml", {"device02": "r0", "device03": "r1", "device05": "object"})
    # the default scenario's 2 x 2 m arena, no floor transform: y reaches -2.7 m
    p = hil("replay", MOVEMENT, "--map", m, "--out", tmp_path / "o", cwd=tmp_path)
    line = one_line_error(p, "hil replay", "frame ", "outside the 2 x 2 m arena")
    assert any(f"'{b}'" in line for b in ("device02", "device03", "device05")), line
    assert not (tmp_path / "o").exists()
    # the lab's arena without its floor transform: refused as well
    cfg = lab(tmp_path, pose_source={"kind": "natnet"})
    p = hil("replay", MOVEMENT, "--config", cfg, "--out", tmp_path / "o", cwd=tmp_path)
    one_line_error(p, "frame ", "outside the 2 x 3 m arena")


@needs_real
def test_map_naming_markers_is_one_line_not_a_key_error(tmp_path):
    m = write_yaml(tmp_path / "map.yaml", {"RigidBody:Marker1": "r0", "RigidBody": "object"})
    p = hil("replay", DECAR, "--map", m, "--out", tmp_path / "o", cwd=tmp_path)
    one_line_error(p, "'RigidBody:Marker1' is a marker", "1 rigid body (RigidBody)")
    assert "KeyError" not in p.stderr


@needs_real
def test_map_with_only_an_object_is_refused(tmp_path):
    m = write_yaml(tmp_path / "map.yaml", {"RigidBody": "object"})
    p = hil("replay", DECAR, "--map", m, "--out", tmp_path / "o", cwd=tmp_path)
    one_line_error(p, "at least one robot")
    assert "IndexError" not in p.stderr and not (tmp_path / "o").exists()


# ------------------------------------------------------------ synthetic data
@pytest.mark.parametrize("content, expect", [
    ("{a: r0, b: r1\n  box: [\n", "invalid YAML"),
    ("- a\n- b\n", "must be a mapping"),
    ("a: r0\nb: r0\nbox: object\n", "role 'r0' is given to both"),
    ("a: r0\nb: r1\n", "no body is mapped to 'object'"),
    ("a: r0\nnope: r1\nbox: object\n", "no rigid body or bone named 'nope'"),
    ("", "empty"),
    ("a: [1, 2]\nbox: object\n", "non-empty string"),
])
def test_every_map_problem_is_one_line(tmp_path, content, expect):
    take = synthetic_take(tmp_path / "take.csv")
    (tmp_path / "map.yaml").write_text(content)
    p = hil("replay", take, "--map", "map.yaml", "--out", tmp_path / "o", cwd=tmp_path)
    one_line_error(p, "hil replay", expect)
    assert not (tmp_path / "o").exists()


def test_bone_assets_replay_when_tracked(tmp_path):
    take = synthetic_take(tmp_path / "skel.csv", names=("Skel:LHand", "Skel:RHand", "Skel:Hip"), bone=True)
    md = read_motive_metadata(take)
    assert md.rigid_bodies == () and md.bones == ("Skel:LHand", "Skel:RHand", "Skel:Hip")
    m = write_yaml(tmp_path / "map.yaml", {"Skel:LHand": "r0", "Skel:RHand": "r1", "Skel:Hip": "object"})
    p = hil("replay", take, "--map", m, "--out", tmp_path / "o", "--no-record", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["ended_by"] == "source_ended" and s["robots"] == 2
    assert len(np.load(tmp_path / "o" / "chosen_velocities.npy")) == 30


def test_skeleton_only_export_without_map_says_what_it_holds(tmp_path):
    take = synthetic_take(tmp_path / "skel.csv", names=("Skel:LHand", "Skel:RHand", "Skel:Hip"), bone=True)
    p = hil("replay", take, "--out", tmp_path / "o", cwd=tmp_path)
    one_line_error(p, "only skeleton data", "3 bones (Skel:LHand, Skel:RHand, Skel:Hip)", "--map")


def test_marker_only_export_says_what_it_holds(tmp_path):
    take = marker_only_take(tmp_path / "markers.csv")
    p = hil("replay", take, "--out", tmp_path / "o", cwd=tmp_path)
    one_line_error(p, "no rigid bodies or bones", "2 markers (M1, M2)")


def test_bad_lab_configuration_is_one_line(tmp_path):
    take = synthetic_take(tmp_path / "take.csv")
    (tmp_path / "lab.yaml").write_text("arena: {width_m: -2}\n")
    p = hil("replay", take, "--config", "lab.yaml", "--out", tmp_path / "o", cwd=tmp_path)
    one_line_error(p, "lab.yaml", "arena.width_m")
    write_yaml(tmp_path / "lab.yaml", {"pose_source": {"floor_transform": {"scale": float("nan")}}})
    p = hil("replay", take, "--config", "lab.yaml", "--out", tmp_path / "o", cwd=tmp_path)
    one_line_error(p, "lab.yaml", "floor_transform.scale")


# ---------------------------------------------------------------------- REST
@pytest.fixture
def client(tmp_path):
    from fastapi.testclient import TestClient
    from hil.grf_server import ServerSettings, create_app
    with TestClient(create_app(ServerSettings(data_dir=tmp_path / "data"))) as c:
        yield c


def _wait_final(client, tid, timeout_s=60.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        st = client.get(f"/trials/{tid}").json()
        if st["state"] not in ("created", "starting", "running"):
            return st
        time.sleep(0.1)
    raise AssertionError(f"trial {tid} did not end")


def test_rest_replay_takes_the_same_body_map(client, tmp_path):
    take = synthetic_take(tmp_path / "take.csv", names=("Robot1", "Robot2", "Box"))
    assert client.post("/recordings", params={"name": "take.csv"}, content=take.read_bytes()).status_code == 201
    # without a map the recording has no 'object': refused, one line
    r = client.post("/trials", json={"mode": "replay", "recording": "take.csv"})
    assert r.status_code in (400, 422) and "object" in r.text
    bad_maps = [({"Robot1": "object"}, "at least one robot"),
                ({"Robot1": "r0", "Nope": "r1", "Box": "object"}, "no rigid body or bone named 'Nope'"),
                ({"Robot1": "r0", "Box": "bad role!"}, "body_map"),
                ({f"b{i}": f"r{i}" for i in range(70)}, "body_map")]
    for m, expect in bad_maps:
        r = client.post("/trials", json={"mode": "replay", "recording": "take.csv", "body_map": m})
        assert r.status_code in (400, 422), (m, r.text)
        assert expect in r.text, (expect, r.text)
    r = client.post("/trials", json={"mode": "replay", "recording": "take.csv", "start": True,
                                     "body_map": {"Robot1": "r0", "Robot2": "r1", "Box": "object"}})
    assert r.status_code == 201, r.text
    st = _wait_final(client, r.json()["id"])
    assert st["state"] == "finished" and st["summary"]["ended_by"] == "source_ended", st
    assert st["ticks"] >= 29


@needs_real
def test_rest_replay_refuses_poses_outside_the_arena(client, tmp_path):
    assert client.post("/recordings", params={"name": "movement.csv"},
                       content=MOVEMENT.read_bytes()).status_code == 201
    r = client.post("/trials", json={"mode": "replay", "recording": "movement.csv",
                                     "body_map": {"device02": "r0", "device03": "r1", "device05": "object"}})
    assert r.status_code in (400, 422) and "outside the 2 x 2 m arena" in r.text and "frame " in r.text
