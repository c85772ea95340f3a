"""``/campaigns`` on a real server (``hil serve``) with the lab twin: a
campaign runs unattended; the server SIGKILLed midway, a restarted server
resumes it and it ends with every run once; pause / resume / stop; the robots
are busy for hardware trials while it runs; bad requests are refused."""
from __future__ import annotations

import socket
import time

from sim_fallback.lab_sim import LabSim, default_world
from test_server_util import Server, free_port, wait_for

RUNS = 10          # the SIGKILL test: the 10-run campaign (short runs: 3 s trials)


def _lab(port):
    return LabSim({**default_world(5, port), "operator": {"delay_s": 1.0}})


def _body(runs=RUNS):
    return {"experiment": "real-robot", "runs": runs, "reset_by": "operator", "set": ["max_time_s=3"],
            "reset_speed_mps": 0.12}


def _status(c, cid):
    return c.get(f"/campaigns/{cid}").json()


def test_a_campaign_survives_a_killed_server_and_ends_with_every_run_once(tmp_path):
    port = free_port(socket.SOCK_DGRAM)
    with _lab(port) as sim:
        cfg = sim.lab_config(pose_port=port)
        srv = Server(tmp_path / "data", cfg).start()
        try:
            c = srv.client()
            r = c.post("/campaigns", json=_body())
            assert r.status_code == 201, r.text
            cid = r.json()["id"]
            # midway, and in the middle of a run (its trial), so that run is not kept and is run again
            wait_for(lambda: (lambda st: st["runs_done"] >= RUNS // 2 - 1 and (st["live"] or {}).get("phase")
                              == "trial")(_status(c, cid)), 400, every_s=0.2, what="a trial midway")
            st = _status(c, cid)
            assert st["runs_total"] == RUNS and st["state"] == "running" and st["runs_done"] < RUNS
            # the robots are the campaign's: no hardware trial meanwhile
            t = c.post("/trials", json={"mode": "hardware", "start": True})
            assert t.status_code == 409 and "campaign" in t.json()["detail"]
            srv.kill()                                         # SIGKILL: no clean-up at all
            killed_at = st["runs_done"]
            srv = Server(tmp_path / "data", cfg).start()       # the same data folder
            c = srv.client()
            wait_for(lambda: _status(c, cid)["state"] == "finished", 900, every_s=0.5, what="the campaign's end")
            st = _status(c, cid)
            assert st["runs_done"] == RUNS
            texts = [e["text"] for e in st["events"]]
            assert any("server restarted: resuming" in t for t in texts), texts
            assert any(f"running: {k} of {RUNS} runs done" in t for t in texts for k in (killed_at, killed_at + 1))
            assert sim.resets == 0                     # never the twin's teleport reset
        finally:
            srv.stop()
    import json
    import sqlite3
    with sqlite3.connect(tmp_path / "data" / "trials.sqlite") as con:
        stored = {r[0]: json.loads(r[1]) for r in con.execute(
            "SELECT run, row FROM campaign_runs WHERE campaign_id = ?", (cid,))}
    assert sorted(stored) == list(range(RUNS))
    out = tmp_path / "data" / "campaigns" / str(cid)
    rows = [json.loads(ln) for ln in (out / "runs.jsonl").read_text().splitlines() if ln.strip()]
    hw = [r for r in rows if r.get("mode") == "hardware"]
    assert sorted(r["campaign_run"] for r in hw) == list(range(RUNS))        # each run once
    assert all(r == stored[r["campaign_run"]] for r in hw)                    # the same record in both
    assert len({r["seed"] for r in hw}) == RUNS
    assert sorted(r["seed"] for r in rows if r.get("mode") != "hardware") == sorted(r["seed"] for r in hw)
    assert (out / "report.md").is_file()
    with sqlite3.connect(tmp_path / "data" / "trials.sqlite") as con:
        trials = list(con.execute("SELECT id, campaign_run, state FROM trials WHERE campaign_id = ?", (cid,)))
    done = [(tid, k) for tid, k, state in trials if state == "finished"]
    assert sorted(k for _, k in done) == list(range(RUNS))          # each run's trial once in the trials table
    assert {stored[k]["trial_id"] for _, k in done} == {tid for tid, _ in done}
    # the run the SIGKILL cut is a trial too, aborted by the restart; it is not a run of the campaign
    assert all(state == "aborted" for _, _, state in trials if state != "finished")


def test_pause_resume_stop_and_bad_requests(tmp_path):
    port = free_port(socket.SOCK_DGRAM)
    with _lab(port) as sim, Server(tmp_path / "data", sim.lab_config(pose_port=port)) as srv:
        c = srv.client()
        for bad in ({"experiment": "nope", "runs": 1}, {"experiment": "real-robot", "runs": 0},
                    {"experiment": "real-robot", "runs": 1, "reset_by": "teleport"},
                    {"experiment": "real-robot", "runs": 1, "set": ["max_time_s=-1"]},
                    {"experiment": "real-robot", "runs": 1, "reset_speed_mps": 5.0},
                    {"experiment": "real-robot", "runs": 1, "extra": 1}):
            r = c.post("/campaigns", json=bad)
            assert r.status_code == 422, (bad, r.text)
        assert c.get("/campaigns").json() == []
        cid = c.post("/campaigns", json=_body(5)).json()["id"]
        wait_for(lambda: _status(c, cid)["phase"] in ("reset", "trial"), 60, every_s=0.2, what="running")
        assert c.post("/campaigns", json=_body(1)).status_code == 409      # one at a time
        assert c.post(f"/campaigns/{cid}/pause").status_code == 200
        wait_for(lambda: _status(c, cid)["state"] == "paused", 30, every_s=0.2, what="paused")
        time.sleep(0.5)
        assert all(v == (0.0, 0.0) for v in sim.commanded().values())
        assert c.post(f"/campaigns/{cid}/resume").status_code == 200
        wait_for(lambda: _status(c, cid)["state"] == "running", 30, every_s=0.2, what="resumed")
        assert c.post("/estop").status_code == 200
        wait_for(lambda: _status(c, cid)["state"] == "paused", 30, every_s=0.2, what="e-stop pause")
        assert _status(c, cid)["reason"] == "e-stop"
        assert c.post(f"/campaigns/{cid}/stop").status_code == 200
        wait_for(lambda: _status(c, cid)["state"] == "stopped", 30, every_s=0.2, what="stopped")
        assert c.get("/campaigns/999").status_code == 404
        assert c.post("/trials", json={"mode": "hardware", "max_time_s": 1.0, "start": True}).status_code == 201


def test_each_campaign_run_is_a_trial_with_a_hardware_trials_records(tmp_path):
    """Each run's trial is in the trials table (GET /trials) with its campaign
    and run number, recorded as a hardware trial is: per-tick metrics rows,
    events, poses.csv, trial.rrd, summary; the run's record names its trial."""
    port = free_port(socket.SOCK_DGRAM)
    with _lab(port) as sim, Server(tmp_path / "data", sim.lab_config(pose_port=port)) as srv:
        c = srv.client()
        hw = c.post("/trials", json={"mode": "hardware", "max_time_s": 1.0, "start": True, "record_rrd": False})
        assert hw.status_code == 201, hw.text
        wait_for(lambda: c.get(f"/trials/{hw.json()['id']}").json()["state"] in ("finished", "stopped"), 60,
                 every_s=0.2, what="a hardware trial's end")
        cid = c.post("/campaigns", json=dict(_body(2), record_rrd=True)).json()["id"]
        try:
            wait_for(lambda: _status(c, cid)["state"] == "finished", 240, every_s=0.5, what="the campaign's end")
        except AssertionError:
            raise AssertionError(f"the campaign did not end: {_status(c, cid)}") from None
        listed = c.get("/trials").json()
        runs = sorted((t for t in listed if t["campaign_id"] == cid), key=lambda t: t["campaign_run"])
        assert [t["campaign_run"] for t in runs] == [0, 1], listed
        assert all(t["mode"] == "hardware" and t["state"] == "finished" for t in runs), runs
        plain = next(t for t in listed if t["id"] == hw.json()["id"])
        assert plain["campaign_id"] is None and plain["campaign_run"] is None
        import json
        import sqlite3
        with sqlite3.connect(tmp_path / "data" / "trials.sqlite") as con:
            rows = {r[0]: json.loads(r[1]) for r in con.execute(
                "SELECT run, row FROM campaign_runs WHERE campaign_id = ?", (cid,))}
        for t in runs:
            tid = t["id"]
            st = c.get(f"/trials/{tid}").json()
            assert st["request"]["campaign"] == cid and st["request"]["campaign_run"] == t["campaign_run"]
            assert st["files"] == {"poses_csv": True, "recording_rrd": True}
            row = rows[t["campaign_run"]]
            assert row["trial_id"] == tid
            assert st["summary"]["ended_by"] == row["ended_by"] and st["summary"]["seed"] == row["seed"]
            metrics = c.get(f"/trials/{tid}/metrics", params={"limit": 1000}).json()
            ticks = metrics if isinstance(metrics, list) else metrics.get("rows", metrics.get("metrics"))
            assert len(ticks) >= 20 and len(ticks) == st["ticks"] == st["summary"]["ticks_recorded"]
            assert ticks[0]["robots"] is not None
            csv = c.get(f"/trials/{tid}/poses.csv")
            assert csv.status_code == 200 and len(csv.text.splitlines()) > len(ticks)   # header + a row a tick
            assert c.get(f"/trials/{tid}/recording.rrd").status_code == 200
            assert any(e["text"].startswith("ended: finished") for e in c.get(f"/trials/{tid}/events").json())
            assert (tmp_path / "data" / "trials" / str(tid) / "summary.json").is_file()
        assert sim.resets == 1          # the plain hardware trial's teleport; never a campaign run's
