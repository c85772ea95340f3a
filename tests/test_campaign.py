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


# ------------------------------------------------- controls reach every wait
def _operator_rig():
    """The plant with the object 0.3 m off its start: the reset waits for the (scripted) operator."""
    rig = PlantRig(link="loopback", operator_delay_s=5.0)
    ob = rig.plant.object_body
    ob.position = (ob.position[0] + 0.3, ob.position[1])
    return rig


WAITS = {   # where the campaign is -> (a status that says so, the rig, reset by)
    "operator wait": (lambda st: str(st.get("waiting_for") or "").startswith("the operator"), _operator_rig,
                      "operator"),
    "robots to their start poses": (lambda st: st.get("step") == "robots to their start poses" and
                                    st.get("phase") == "reset", lambda: PlantRig(link="loopback"), "swarm"),
    "trial": (lambda st: st.get("phase") == "trial" and st.get("t", 0) > 2, lambda: PlantRig(link="loopback"),
              "swarm"),
    "between runs": (lambda st: (st.get("event") or {}).get("kind") == "run", lambda: PlantRig(link="loopback"),
                     "swarm"),
}


@pytest.mark.parametrize("how", ["stop", "e-stop, then stop once paused"])
@pytest.mark.parametrize("where", list(WAITS))
def test_a_stop_or_an_e_stop_ends_every_wait_with_the_robots_stopped(tmp_path, where, how):
    """A stop (or an e-stop, then a stop the moment the e-stop pause is
    published, while the latched links are still closing: the defect where the
    pause's own clean-up wiped the stop) ends the campaign from each of its waits."""
    at, make_rig, by = WAITS[where]
    rig = make_rig()
    store, cid, rig = _campaign(tmp_path, runs=2, rig=rig, reset_by=by)
    c = Campaign(store, cid, lambda: rig)
    asked = []

    def on_status(st):
        if not asked and at(st):
            asked.append(where)
            (c.stop if how == "stop" else c.estop)()
        elif how != "stop" and st.get("state") == "paused" and st.get("reason") == "e-stop" and len(asked) == 1:
            asked.append("stop")
            c.stop()
    c.on_status = on_status
    result = {}
    th = threading.Thread(target=lambda: result.setdefault("state", c.run()), daemon=True)
    th.start()
    th.join(120)
    assert not th.is_alive(), f"the campaign still runs after a stop ({where}, {how}): {store.get(cid)}"
    assert result["state"] == "stopped" and store.get(cid)["state"] == "stopped"
    assert len(asked) == (1 if how == "stop" else 2)
    assert store.done(cid) == ({0} if where == "between runs" else set())
    assert all(rig.plant.commanded(i) == (0, 0) for i in range(rig.plant.n))
    kinds = [e["kind"] for e in store.events(cid)]
    assert kinds[-1] == "stopped" and "resumed" not in kinds
    if how != "stop":
        assert "paused: e-stop" in [e["text"] for e in store.events(cid)]


def test_an_e_stop_during_an_auto_resuming_pause_waits_for_resume(tmp_path):
    """A lost-link pause resumes by itself once the fault clears; an e-stop
    that comes during it turns it into an e-stop pause that does not."""
    store, cid, rig = _campaign(tmp_path, runs=1, rig=PlantRig(link="loopback"))
    c = Campaign(store, cid, lambda: rig, clear_for_s=0.5)
    seen = []

    def on_status(st):
        if not seen and st.get("phase") == "trial" and st.get("t", 0) > 1:
            seen.append("fault")
            c._fault = ("link", "lost link: r0 (test)")
        elif seen == ["fault"] and st.get("state") == "paused":
            seen.append("estop")
            c.estop()
        elif seen == ["fault", "estop"] and st.get("reason") == "e-stop":
            seen.append("e-stop pause")
    c.on_status = on_status
    c.return_on_pause = True           # an e-stop pause returns (the CLI); the link pause does not
    assert c.run() == "paused"
    assert seen == ["fault", "estop", "e-stop pause"]
    assert store.get(cid)["reason"] == "e-stop" and store.done(cid) == set()
    assert "resumed" not in [e["kind"] for e in store.events(cid)]


def test_an_implausible_battery_figure_is_no_reading_not_a_low_battery():
    """A link going down once gave 0.30 V on the twin: that paused the campaign
    on "low battery" before the link's loss was seen."""
    from hil.campaign_rigs import _battery_from_health
    from hil.limits import BATTERY_V_PER_RAW
    got = _battery_from_health({"a": {"battery_raw": 245, "state": "connected"},
                                "b": {"battery_raw": 2800, "state": "connected"},
                                "c": {"battery_raw": 3400, "state": "lost"}, "d": {}})
    assert got == {"a": None, "b": 2800 * BATTERY_V_PER_RAW, "c": None, "d": None}
