"""Campaigns (hil/campaign.py) on the plant as a lab (simulated clock): runs
with resets, the same records and report as fallback experiments, pauses
that never lose or double a run, resume."""
from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from hil.campaign import Campaign, CampaignSpec, start_poses
from hil.campaign_rigs import PlantRig
from hil.campaign_store import CampaignStore
from hil.experiments.runner import ResultStore
from hil.fallback import build_plant
from hil.scenarios import get_scenario

SHORT = {"trial": {"max_time_s": 20.0}}


def _campaign(tmp_path, runs=2, rig=None, **kw):
    spec = CampaignSpec("real-robot", runs, kw.pop("settings", SHORT), out_dir=str(tmp_path / "out"),
                        reset_speed_mps=0.12, **kw)
    store = CampaignStore(tmp_path / "out" / "campaign.sqlite")
    cid = store.create(spec.to_dict())
    rig = rig or PlantRig(link="direct")
    return store, cid, rig


def test_runs_are_recorded_like_fallback_runs_beside_their_fallback_pairs(tmp_path):
    store, cid, rig = _campaign(tmp_path)
    assert Campaign(store, cid, lambda: rig).run() == "finished"
    out = ResultStore(tmp_path / "out")
    rows = out.rows()
    hw = [r for r in rows if r.get("mode") == "hardware"]
    fb = [r for r in rows if r.get("mode") != "hardware"]
    assert len(hw) == 2 and len(fb) == 2
    assert sorted(r["seed"] for r in hw) == sorted(r["seed"] for r in fb)
    for r in hw:
        assert {"robots_max_error_m", "robots_max_heading_error_deg", "object_error_m", "object_yaw_error_deg",
                "duration_s", "by"} <= set(r["reset"])
        assert r["reset"]["robots_max_error_m"] <= 0.03 and r["reset"]["robots_max_heading_error_deg"] <= 10
        # the start poses are the fallback run's (the plant it builds for that seed)
        plant = build_plant(get_scenario("real-robot"), r["seed"])
        assert np.allclose(r["start_poses"], plant.robot_states(), atol=1e-6)
        assert out.trace(r) is not None
    md = (tmp_path / "out" / "report.md").read_text()
    assert "mode=hardware" in md and "Paired comparisons" in md and "run by run beside the fallback" in md
    assert (tmp_path / "out" / "campaign.md").is_file()


def test_a_pause_mid_run_records_nothing_and_resume_ends_with_every_run_once(tmp_path):
    store, cid, rig = _campaign(tmp_path, runs=2)
    c = Campaign(store, cid, lambda: rig)
    seen = {"n": 0}

    def on_status(st):
        if st.get("phase") == "trial" and "t" in st and st["t"] > 5 and not seen["n"]:
            seen["n"] = 1
            c.pause("operator wants a look")
    c.on_status = on_status
    result = {}
    th = threading.Thread(target=lambda: result.setdefault("state", c.run()))
    th.start()
    for _ in range(600):
        rec = store.get(cid)
        if rec["state"] == "paused":
            break
        th.join(0.05)
    assert rec["state"] == "paused" and rec["reason"] == "operator wants a look"
    assert store.done(cid) == set()                 # the interrupted run is not recorded
    assert all(rig.plant.commanded(i) == (0, 0) for i in range(rig.plant.n))
    c.resume()
    th.join(300)
    assert result["state"] == "finished"
    assert store.done(cid) == {0, 1}
    kinds = [e["kind"] for e in store.events(cid)]
    assert "paused" in kinds and "resumed" in kinds
    hw = [r for r in ResultStore(tmp_path / "out").rows() if r.get("mode") == "hardware"]
    assert sorted(r["campaign_run"] for r in hw) == [0, 1]


def test_no_run_is_counted_twice(tmp_path):
    store, cid, rig = _campaign(tmp_path, runs=1)
    Campaign(store, cid, lambda: rig).run()
    lines = (tmp_path / "out" / "runs.jsonl").read_text().splitlines()
    row = store.runs(cid)[0]
    assert store.put_run(cid, 0, dict(row, delivered=not row["delivered"])) is False
    assert store.runs(cid)[0] == row
    # running the finished campaign again (a restart) runs and records nothing
    assert Campaign(store, cid, lambda: rig).run() == "finished"
    assert (tmp_path / "out" / "runs.jsonl").read_text().splitlines()[:len(lines)] == lines
    assert sum(1 for ln in (tmp_path / "out" / "runs.jsonl").read_text().splitlines()
               if json.loads(ln).get("mode") == "hardware") == 1


def test_a_row_lost_from_runs_jsonl_by_a_crash_is_written_from_sqlite(tmp_path):
    store, cid, rig = _campaign(tmp_path, runs=1)
    Campaign(store, cid, lambda: rig).run()
    p = tmp_path / "out" / "runs.jsonl"
    keep = [ln for ln in p.read_text().splitlines() if json.loads(ln).get("mode") != "hardware"]
    p.write_text("\n".join(keep) + "\n")            # killed between the SQLite commit and the line
    Campaign(store, cid, lambda: rig).run()
    hw = [r for r in ResultStore(tmp_path / "out").rows() if r.get("mode") == "hardware"]
    assert len(hw) == 1 and hw[0] == store.runs(cid)[0]


def test_a_reset_that_cannot_reach_its_tolerance_pauses_with_the_reason(tmp_path):
    store, cid, rig = _campaign(tmp_path, runs=1, robots_timeout_s=1.0)
    c = Campaign(store, cid, lambda: rig)
    c.return_on_pause = True        # the CLI: return, resume by running again
    assert c.run() == "paused"
    rec = store.get(cid)
    assert rec["state"] == "paused" and "did not reach their start poses" in rec["reason"]
    assert store.done(cid) == set()


def test_ctrl_c_stops_the_robots_and_leaves_the_campaign_paused(tmp_path):
    store, cid, rig = _campaign(tmp_path, runs=1)

    def on_status(st):
        if st.get("phase") == "trial" and st.get("t", 0) > 3:
            raise KeyboardInterrupt
    c = Campaign(store, cid, lambda: rig, on_status=on_status)
    with pytest.raises(KeyboardInterrupt):
        c.run()
    assert store.get(cid)["state"] == "paused" and "Ctrl-C" in store.get(cid)["reason"]
    assert all(rig.plant.commanded(i) == (0, 0) for i in range(rig.plant.n))


def test_start_poses_are_the_fallback_runs():
    poses, obj = start_poses("real-robot", 12345)
    plant = build_plant(get_scenario("real-robot"), 12345)
    assert np.allclose(poses, plant.robot_states()) and obj == get_scenario("real-robot").object_pose


def test_spec_and_lab_battery_field_are_bounded():
    from pydantic import ValidationError

    from hil.lab_config import RobotModel
    with pytest.raises(ValueError):
        CampaignSpec("real-robot", 0)
    with pytest.raises(ValueError):
        CampaignSpec("real-robot", 1, reset_speed_mps=1.0)
    with pytest.raises(ValueError):
        CampaignSpec("nope", 1)
    assert RobotModel(name="e1", port="/dev/rfcomm0", rigid_body="e1", battery_min_v=3.4).battery_min_v == 3.4
    for bad in (1.0, 9.0, float("nan")):
        with pytest.raises(ValidationError):
            RobotModel(name="e1", port="/dev/rfcomm0", rigid_body="e1", battery_min_v=bad)
