"""Recordings the stack writes replay with no map (issue 22 item 10): a
hardware trial's poses.csv names its bodies as the lab's robots (e1, e2, ...),
which the lab file tracks as epuck1, epuck2, ...  The file says it is the
stack's own (arena frame, trial robot names), so ``hil replay`` takes it as it
is, with or without ``--config``.  Through the real commands, on the lab twin."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import yaml

from test_server_util import Server, lab_twin, trial_state, wait_ended, wait_for

ROOT = Path(__file__).resolve().parents[1]


def hil(*args, cwd):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "hil.cli", *map(str, args)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


def test_a_hardware_trials_poses_replay_with_no_map_and_with_the_lab_file(tmp_path):
    with lab_twin(3) as (sim, cfg):
        with Server(tmp_path / "data", cfg) as srv:
            c = srv.client()
            r = c.post("/trials", json={"mode": "hardware", "goal": [0.65, 0.0], "start": True,
                                        "record_rrd": False})
            assert r.status_code == 201, r.text
            tid = r.json()["id"]
            wait_for(lambda: trial_state(c, tid)["ticks"] > 20, 30, what="ticks")
            assert c.post(f"/trials/{tid}/stop").status_code == 200
            assert wait_ended(c, tid, 15)["state"] == "stopped"
    lab = tmp_path / "lab.yaml"
    lab.write_text(yaml.safe_dump(cfg))
    poses = tmp_path / "data" / "trials" / str(tid) / "poses.csv"
    assert "e1" in poses.read_text().splitlines()[3] and "epuck1" not in poses.read_text()
    assert {r["name"]: r.get("rigid_body") for r in cfg["robots"]}["e1"] == "epuck1"
    for extra, out in (((), "plain"), (("--config", lab), "lab")):
        p = hil("replay", poses, *extra, "--no-record", "--out", tmp_path / out, cwd=tmp_path)
        assert p.returncode == 0, p.stderr
        s = json.loads((tmp_path / out / "summary.json").read_text())
        assert s["ended_by"] == "source_ended" and s["robots"] == 3, s
        print(f"hil replay {' '.join(map(str, extra)) or '(no map)'}: {p.stdout.strip()}")
