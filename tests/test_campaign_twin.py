"""Campaigns on the lab twin (sim_fallback/lab_sim.py: virtual e-pucks on ptys
with the realistic radio, poses over UDP, a scripted operator), through the
lab's links and pose source as hardware trials open them: low-battery and
lost-link pauses; ``hil experiment --hardware`` killed (SIGKILL) midway
resumes and ends with every run once."""
from __future__ import annotations

import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time

import pytest

from hil.campaign import Campaign, CampaignSpec
from hil.campaign_rigs import LabRig
from hil.campaign_store import CampaignStore
from hil.lab_config import parse_lab_config
from sim_fallback.lab_sim import LabSim, default_world
from sim_fallback.virtual_epuck import BATTERY_FULL_RAW
from test_lab_end_to_end import start_twin, stop_twin
from test_server_util import ROOT, free_port


def _wait(pred, timeout_s, what):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def test_low_battery_and_lost_link_pause_the_campaign_and_a_fresh_battery_resumes_it(tmp_path):
    port = free_port(socket.SOCK_DGRAM)
    sim = LabSim({**default_world(5, port), "operator": {"delay_s": 1.0}}).start()
    store = None
    th = None
    try:
        cfg = parse_lab_config(sim.lab_config(pose_port=port))
        spec = CampaignSpec("real-robot", 3, {"trial": {"max_time_s": 4.0}}, reset_by="operator",
                            out_dir=str(tmp_path / "out"), reset_speed_mps=0.12)
        store = CampaignStore(tmp_path / "out" / "campaign.sqlite")
        cid = store.create(spec.to_dict())
        c = Campaign(store, cid, lambda: LabRig(cfg), clear_for_s=1.0)
        th = threading.Thread(target=c.run, daemon=True)
        th.start()
        _wait(lambda: store.get(cid)["phase"] in ("reset", "trial"), 60, "the campaign to start")
        sim.robots["e1"].set_low_battery()
        rec = _wait(lambda: (lambda r: r if r["state"] == "paused" else None)(store.get(cid)), 60, "a pause")
        assert rec["reason"].startswith("low battery: e1"), rec
        time.sleep(0.5)
        assert all(v == (0.0, 0.0) for v in sim.commanded().values()), sim.commanded()
        sim.robots["e1"].battery_raw = BATTERY_FULL_RAW      # a charged battery
        _wait(lambda: store.get(cid)["state"] == "running", 60, "the campaign to resume")
        sim.servers["e2"].close()                             # e2's radio link goes for good
        rec = _wait(lambda: (lambda r: r if r["state"] == "paused" else None)(store.get(cid)), 60,
                    "a lost-link pause")
        assert "lost link: e2" in rec["reason"], rec
        c.stop()
        th.join(30)
        assert not th.is_alive()
        texts = [e["text"] for e in store.events(cid)]
        assert any(t.startswith("paused: low battery: e1") for t in texts), texts
        assert "resumed" in texts
        assert any(t.startswith("paused: lost link: e2") for t in texts), texts
        assert store.get(cid)["state"] == "stopped"
        assert sim.resets == 0                  # never the twin's teleport reset
    finally:
        if th is not None and th.is_alive():
            c.stop()
            th.join(10)
        sim.close()
        if store is not None:
            store.close()


def _hardware_campaign(lab, out, runs):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-m", "hil.cli", "experiment", "real-robot", "--hardware",
                             "--config", str(lab), "--runs", str(runs), "--set", "max_time_s=3",
                             "--reset-by", "operator", "--reset-speed", "0.12", "--out", str(out), "--quiet"],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _done(db) -> int:
    if not db.exists():
        return 0
    with sqlite3.connect(db) as con:
        try:
            return con.execute("SELECT COUNT(*) FROM campaign_runs").fetchone()[0]
        except sqlite3.OperationalError:
            return 0


def _phase(db) -> str | None:
    with sqlite3.connect(db) as con:
        try:
            r = con.execute("SELECT phase FROM campaigns ORDER BY id DESC LIMIT 1").fetchone()
        except sqlite3.OperationalError:
            return None
    return r[0] if r else None


def test_a_campaign_killed_midway_resumes_and_ends_with_every_run_once(tmp_path):
    """The issue's 10-run campaign (3 s trials): the CLI SIGKILLed midway, in a
    run's trial, and run again, ends with each of the 10 runs once."""
    runs = 10
    twin, lab, _ = start_twin(tmp_path, seed=None, world={"operator": {"delay_s": 1.0}})
    out = tmp_path / "out"
    try:
        p = _hardware_campaign(lab, out, runs)
        try:
            db = out / "campaign.sqlite"
            _wait(lambda: (_done(db) >= runs // 2 - 1 and _phase(db) == "trial") or p.poll() is not None, 400,
                  "a trial midway")
            assert p.poll() is None, p.stderr.read()
            p.send_signal(signal.SIGKILL)             # mid-campaign: no clean-up at all
            p.wait(10)
        finally:
            if p.poll() is None:
                p.kill()
        killed_at = _done(out / "campaign.sqlite")
        assert runs // 2 - 1 <= killed_at < runs
        p2 = _hardware_campaign(lab, out, runs)
        stdout, stderr = p2.communicate(timeout=900)
        assert p2.returncode == 0, stderr[-3000:]
        assert "resuming campaign 1" in stderr
        assert f"resuming campaign 1 ({killed_at} of {runs} runs done)" in stderr
    finally:
        stop_twin(twin)
    with sqlite3.connect(out / "campaign.sqlite") as con:
        stored = {r[0]: json.loads(r[1]) for r in con.execute("SELECT run, row FROM campaign_runs")}
    assert sorted(stored) == list(range(runs))
    rows = [json.loads(ln) for ln in (out / "runs.jsonl").read_text().splitlines() if ln.strip()]
    hw = [r for r in rows if r.get("mode") == "hardware"]
    assert sorted(r["campaign_run"] for r in hw) == list(range(runs))     # once each
    assert all(r == stored[r["campaign_run"]] for r in hw)                # the same record in both
    assert len({r["seed"] for r in hw}) == runs
    fb = [r for r in rows if r.get("mode") != "hardware"]                 # the fallback pairs, once each
    assert sorted(r["seed"] for r in fb) == sorted(r["seed"] for r in hw)
    assert all(r["reset"]["robots_max_error_m"] <= 0.03 for r in hw)
    assert "run by run beside the fallback" in (out / "report.md").read_text()
