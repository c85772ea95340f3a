"""One recording replayed through ``hil replay`` and through the server
gives the same rate, ticks, commands and end reason: both build the replay
with hil.builder (issue 22: the server replayed a 15 Hz recording at 10 Hz,
ending "end of recording", with its commands sent nowhere)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = "real-robot-paper-real"          # the paper-real profile: 15 Hz


def hil(*args, cwd):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "hil.cli", *map(str, args)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A 15 Hz recording the stack wrote: `hil demo` of the paper-real scenario."""
    d = tmp_path_factory.mktemp("demo")
    p = hil("demo", "--scenario", SCENARIO, "--robots", "3", "--seed", "4", "--max-time", "4", "--quiet",
            "--out", d / "out", cwd=d)
    assert p.returncode == 0, p.stderr
    return d / "out" / "poses.csv"


def test_cli_and_server_replay_the_same(recording, tmp_path):
    from fastapi.testclient import TestClient
    from hil.grf_server import ServerSettings, create_app
    p = hil("replay", recording, "--scenario", SCENARIO, "--no-record", "--out", tmp_path / "cli", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    cli = json.loads((tmp_path / "cli" / "summary.json").read_text())
    cli_v = np.load(tmp_path / "cli" / "chosen_velocities.npy")

    data = tmp_path / "data"
    with TestClient(create_app(ServerSettings(data_dir=data))) as c:
        r = c.post("/recordings", params={"name": "demo.csv"}, content=recording.read_bytes())
        assert r.status_code == 201, r.text
        r = c.post("/trials", json={"mode": "replay", "recording": "demo.csv", "scenario": SCENARIO,
                                    "record_rrd": False, "start": True})
        assert r.status_code == 201, r.text
        tid = r.json()["id"]
        deadline = time.monotonic() + 120
        while (st := c.get(f"/trials/{tid}").json())["state"] in ("created", "starting", "running"):
            assert time.monotonic() < deadline, st
            time.sleep(0.1)
    assert st["state"] == "finished", st
    srv = st["summary"]
    print(f"cli: {cli['control_rate_hz']} Hz, {len(cli_v)} ticks, {cli['ended_by']}; "
          f"server: {srv['control_rate_hz']} Hz, {srv['ticks_recorded']} ticks, {srv['ended_by']}")
    assert cli["control_rate_hz"] == srv["control_rate_hz"] == 15.0
    assert cli["ended_by"] == srv["ended_by"] == "source_ended"
    srv_v = np.load(data / "trials" / str(tid) / "chosen_velocities.npy")
    assert len(cli_v) == srv["ticks_recorded"] == len(srv_v) > 50
    print(f"max |velocity difference| {float(np.abs(cli_v - srv_v).max())} m/s over {cli_v.size} values")
    np.testing.assert_array_equal(cli_v, srv_v)


def test_cli_and_server_replay_a_lab_export_through_the_lab_floor_transform(tmp_path):
    """A Motive export in the mocap frame (the lab's floor transform shifts it
    1.35 m): ``hil replay --config`` and the server with that lab both map it by
    the lab's rigid-body names, transform it into the arena and replay it alike
    (the server's replay ignored the transform and the lab's names)."""
    import yaml
    from fastapi.testclient import TestClient
    from hil.grf_server import ServerSettings, create_app
    from hil.lab_config import parse_lab_config
    from hil.model import BodyPose, Frame
    from hil.sources.motive_csv import MotiveCsvWriter
    take = tmp_path / "take.csv"
    w = MotiveCsvWriter(take, ["device02", "device03", "device05"], frame_rate_hz=30)
    for k in range(90):                 # y -1.6 m: outside the 3 m arena unless shifted
        w.write_frame(Frame(k / 30, {"device02": BodyPose(-0.8 + 0.004 * k, -1.4, 0.0),
                                     "device03": BodyPose(-0.8 + 0.004 * k, -1.8, 0.0),
                                     "device05": BodyPose(-0.45, -1.6, 0.0)}, k))
    w.close()
    cfg = {"arena": {"width_m": 2.0, "height_m": 3.0, "goal": [0.5, 0.5]},
           "objects": [{"name": "box", "rigid_body": "device05", "shape": "rectangle", "size": [0.1, 0.2]}],
           "robots": [{"name": "e1", "rigid_body": "device02", "port": "/dev/rfcomm0"},
                      {"name": "e2", "rigid_body": "device03", "port": "/dev/rfcomm1"}],
           "pose_source": {"kind": "natnet", "floor_transform": {"offset_y_m": 1.35}}}
    (tmp_path / "lab.yaml").write_text(yaml.safe_dump(cfg))
    p = hil("replay", take, "--config", tmp_path / "lab.yaml", "--no-record", "--out", tmp_path / "cli", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    cli = json.loads((tmp_path / "cli" / "summary.json").read_text())
    cli_v = np.load(tmp_path / "cli" / "chosen_velocities.npy")
    data = tmp_path / "data"
    with TestClient(create_app(ServerSettings(parse_lab_config(cfg), data_dir=data))) as c:
        assert c.post("/recordings", params={"name": "take.csv"}, content=take.read_bytes()).status_code == 201
        r = c.post("/trials", json={"mode": "replay", "recording": "take.csv", "record_rrd": False, "start": True})
        assert r.status_code == 201, r.text
        tid = r.json()["id"]
        deadline = time.monotonic() + 120
        while (st := c.get(f"/trials/{tid}").json())["state"] in ("created", "starting", "running"):
            assert time.monotonic() < deadline, st
            time.sleep(0.1)
    assert st["state"] == "finished", st
    srv = st["summary"]
    srv_v = np.load(data / "trials" / str(tid) / "chosen_velocities.npy")
    print(f"lab export: cli {cli['control_rate_hz']} Hz {len(cli_v)} ticks {cli['ended_by']}; "
          f"server {srv['control_rate_hz']} Hz {srv['ticks_recorded']} ticks {srv['ended_by']}")
    assert cli["ended_by"] == srv["ended_by"] == "source_ended"
    assert cli["control_rate_hz"] == srv["control_rate_hz"] and cli["robots"] == srv["robots"] == 2
    assert len(cli_v) == srv["ticks_recorded"] == len(srv_v) > 20
    np.testing.assert_array_equal(cli_v, srv_v)
    assert st["robot_names"] == ["e1", "e2"]
