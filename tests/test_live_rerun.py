"""The live rerun stream of a running trial: served by rerun's own gRPC server
on 127.0.0.1, announced in ``GET /trials/{id}`` (``live_rerun_url``), with the
same entities as the trial's ``.rrd`` file.

The viewer side is rerun's own: the ``rerun`` binary shipped with rerun-sdk
(the viewer's executable; ``rerun --save`` connects to the stream exactly as
``rerun --connect`` does and writes what it receives), read back with the
Python SDK's ``rerun.chunk.RrdReader`` while the trial still runs.  (The
Python SDK has no reader for a gRPC stream of its own.)  The binary's
analytics are turned off by a private config directory: nothing leaves the
machine."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import warnings

import pytest

from test_server_util import Server, free_port, trial_state, wait_ended, wait_for


def rerun_viewer_env(tmp_path) -> dict:
    """Environment for the rerun binary: analytics off, its files in tmp_path."""
    cfg = tmp_path / "xdg-config" / "rerun"
    cfg.mkdir(parents=True)
    (cfg / "analytics.json").write_text(json.dumps({
        "analytics_enabled": False, "analytics_id": "0" * 32, "metadata": {},
        "config_file_path": str(cfg / "analytics.json"),
        "data_dir_path": str(tmp_path / "xdg-data" / "rerun" / "analytics")}))
    return dict(os.environ, XDG_CONFIG_HOME=str(tmp_path / "xdg-config"),
                XDG_DATA_HOME=str(tmp_path / "xdg-data"), RUST_LOG="warn")


def viewer_save(url: str, out, env) -> subprocess.Popen:
    """rerun's viewer binary, connected to ``url``, saving what it receives to ``out``
    (its own server bound to loopback on a free port)."""
    return subprocess.Popen([sys.executable, "-m", "rerun_cli", "--bind", "127.0.0.1", "--port", str(free_port()),
                             "--save", str(out), url], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def entities(path) -> dict[str, int]:
    """Entity path -> rows, of an .rrd (complete or still being written)."""
    from rerun.chunk import RrdReader
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")          # a file still being written has no footer yet
        chunks = list(RrdReader(str(path)).stream())
    out: dict[str, int] = {}
    for c in chunks:
        if c.entity_path.startswith("/__"):      # rerun's own bookkeeping (properties)
            continue
        out[c.entity_path] = out.get(c.entity_path, 0) + c.num_rows
    return out


CORE = {"/robots", "/object", "/robots/velocity", "/plots/distance_to_goal_m", "/plots/object_speed_mps",
        "/arena/walls", "/arena/goal", "/info"}


def test_viewer_receives_running_trials_entities(tmp_path):
    pytest.importorskip("rerun_cli")
    env = rerun_viewer_env(tmp_path)
    got = tmp_path / "viewer.rrd"
    with Server(tmp_path / "data") as srv:
        c = srv.client()
        tid = c.post("/trials", json={"mode": "fallback", "robots": 4, "realtime_factor": 2.0,
                                      "max_time_s": 600, "start": True}).json()["id"]
        st = wait_for(lambda: (lambda s: s if s["state"] == "running" and s["live_rerun_url"] else None)(
            trial_state(c, tid)), 30, what="the trial running with its live url")
        url = st["live_rerun_url"]
        assert url.startswith("rerun+http://127.0.0.1:") and url.endswith("/proxy")
        viewer = viewer_save(url, got, env)
        try:
            # the viewer receives the trial's entities while it runs
            seen = wait_for(lambda: (lambda e: e if CORE <= set(e) and e["/robots"] >= 20 else None)(
                entities(got) if got.is_file() and got.stat().st_size else {}), 40, 0.5,
                "the viewer to receive the running trial's entities")
            assert trial_state(c, tid)["state"] == "running"
            print("received while running:", seen)
            c.post(f"/trials/{tid}/stop")
            st = wait_ended(c, tid, 30)
            assert st["live_rerun_url"] is None              # announced only while it runs
            # the stream ends with the trial: the viewer saves and exits
            viewer.wait(20)
        finally:
            if viewer.poll() is None:
                viewer.send_signal(signal.SIGTERM)
                viewer.wait(10)
        live = entities(got)
        recorded = entities(srv.data / "trials" / str(tid) / "trial.rrd")
    assert set(live) == set(recorded), (sorted(live), sorted(recorded))
    assert CORE <= set(recorded)
    assert live["/robots"] >= recorded["/robots"] - 1 > 20    # every tick (the last may race the close)


def test_live_stream_off_by_default_for_unpaced_trials(tmp_path):
    with Server(tmp_path / "data") as srv:
        c = srv.client()
        tid = c.post("/trials", json={"mode": "fallback", "robots": 3, "max_time_s": 2000,
                                      "start": True}).json()["id"]
        wait_for(lambda: trial_state(c, tid)["state"] == "running", 30)
        time.sleep(0.5)
        st = trial_state(c, tid)
        c.post(f"/trials/{tid}/stop")
        assert st["live_rerun_url"] is None and st["request"]["live_rerun"] is None
        wait_ended(c, tid, 30)
