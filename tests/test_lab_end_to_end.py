"""One lab, end to end, through the real commands and a real server, on the
lab twin with hidden miscalibration (udp-json pose source):

twin --write-lab lab.yaml -> hil calibrate robots --config lab.yaml ->
hil serve --config lab.yaml -> POST /trials {"mode": "hardware", "start": true}
-> delivered.  The same file all the way.  (Transport times with and without
calibration: bench/bench_lab_calibration.py.)"""
from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.lab_config import load_lab_config
from test_server_util import ROOT, Server, free_port, wait_ended

N_ROBOTS = 5
SEED = 3


def start_twin(tmp_path: Path, n: int = N_ROBOTS, seed: int = SEED):
    lab = tmp_path / "lab.yaml"
    port = free_port(socket.SOCK_DGRAM)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "sim_fallback.lab_sim", "--robots", str(n), "--pose-port",
                             str(port), "--miscalibrate", str(seed), "--write-lab", str(lab)],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    if not line:
        proc.kill()
        raise RuntimeError("twin did not start: " + proc.stderr.read()[-2000:])
    return proc, lab, json.loads(line)


def stop_twin(proc):
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()


def hil(*args, timeout=120) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=timeout)


def test_twin_calibrate_serve_hardware_trial_delivers_with_one_file(tmp_path):
    t_start = time.monotonic()
    twin, lab, hello = start_twin(tmp_path)
    try:
        before = load_lab_config(lab)
        names = [f"e{i + 1}" for i in range(N_ROBOTS)]
        assert [r.name for r in before.robots] == names
        assert all(r.calibration is None for r in before.robots) and before.twin is not None
        t0 = time.monotonic()
        r = hil("calibrate", "robots", "--config", str(lab), "--quiet")
        t_cal = time.monotonic() - t0
        assert r.returncode == 0, r.stderr + r.stdout
        print("\n" + r.stdout)
        cal = load_lab_config(lab)
        assert [rb.name for rb in cal.robots] == names               # no robot added
        assert [rb.port for rb in cal.robots] == [rb.port for rb in before.robots]
        assert cal.twin == before.twin and cal.pose_source == before.pose_source
        assert all(rb.calibration and rb.marker_mount for rb in cal.robots)
        # the hidden truth (GET /state on the twin) is what calibration found
        import urllib.request
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        state = json.loads(opener.open(hello["reset_url"].replace("/reset", "/state"), timeout=5).read())
        for rb in cal.robots:
            h = state["hidden"][rb.name]
            d = math.degrees(rb.marker_mount.heading_offset_rad - h["heading_offset_rad"])
            assert abs(d) < 2.0, (rb.name, d)
            assert abs(rb.calibration.left_factor / h["wheel_factors"][0] - 1) < 0.04
        srv = Server(tmp_path / "data", extra=("--config", str(lab)))
        with srv:
            log = srv.log.read_text()
            assert f"ready at {srv.url}" in log and f"robots found: {N_ROBOTS}" in log
            assert str((tmp_path / "data").resolve()) in log
            c = srv.client()
            t1 = time.monotonic()
            tid = c.post("/trials", json={"mode": "hardware", "start": True, "max_time_s": 150}).json()["id"]
            st = wait_ended(c, tid, 200)
            s = st["summary"]
            print(f"calibrate robots: {t_cal:.1f} s; hardware trial: {st['state']} {s['ended_by']}, "
                  f"transport {s['transport_time_s']} s (wall {time.monotonic() - t1:.1f} s); "
                  f"whole test {time.monotonic() - t_start:.1f} s")
            assert s["delivered"], s
            events = [e["text"] for e in c.get(f"/trials/{tid}/events").json()]
            assert any("lab twin reset" in e for e in events)
        assert load_lab_config(lab) == cal            # serve read it, changed nothing
    finally:
        stop_twin(twin)
