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
