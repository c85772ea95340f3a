"""One lab, end to end, through the real commands and a real server, on the
lab twin with hidden miscalibration, for each pose source (udp-json, natnet,
camera):

twin --write-lab lab.yaml -> [camera: hil calibrate arena --config lab.yaml
--live, from the twin's MJPEG stream] -> hil calibrate robots --config lab.yaml ->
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


def start_twin(tmp_path: Path, n: int = N_ROBOTS, seed: int | None = SEED, pose_source: str = "udp-json",
               world: dict | None = None):
    """The twin in its own process (seed None: no hidden miscalibration; ``world``:
    extra world sections over the default world, e.g. ``{"camera": {...}}``)."""
    lab = tmp_path / "lab.yaml"
    port = free_port(socket.SOCK_DGRAM) if pose_source == "udp-json" else 0
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    mis = ["--miscalibrate", str(seed)] if seed is not None else []
    args = []
    if world:
        import yaml
        from sim_fallback.lab_sim import default_world
        w = {**default_world(n, port), **world}
        (tmp_path / "world.yaml").write_text(yaml.safe_dump(w))
        args = [str(tmp_path / "world.yaml")]
    proc = subprocess.Popen([sys.executable, "-m", "sim_fallback.lab_sim", *args, "--robots", str(n), "--pose-port",
                             str(port), "--pose-source", pose_source, *mis,
                             "--write-lab", str(lab)],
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


def calibrate_arena_live(lab: Path, tmp_path: Path):
    """``hil calibrate arena --config lab.yaml --live``: the floor homography
    from the configured camera (the twin's MJPEG stream), written into lab.yaml."""
    before = load_lab_config(lab)
    r = hil("calibrate", "arena", "--config", str(lab), "--live", "--out", str(tmp_path / "floor.yaml"),
            "--no-plot")
    assert r.returncode == 0, r.stderr + r.stdout
    assert "4 markers" in r.stdout, r.stdout
    after = load_lab_config(lab)
    assert after.camera.floor == str((tmp_path / "floor.yaml").resolve())
    assert after.camera.intrinsics == before.camera.intrinsics
    assert after.robots == before.robots and after.pose_source == before.pose_source
    return r


@pytest.mark.parametrize("kind", ["udp-json", "natnet", "camera"])
def test_twin_calibrate_serve_hardware_trial_delivers_with_one_file(tmp_path, kind):
    t_start = time.monotonic()
    twin, lab, hello = start_twin(tmp_path, pose_source=kind)
    try:
        before = load_lab_config(lab)
        names = [f"e{i + 1}" for i in range(N_ROBOTS)]
        assert [r.name for r in before.robots] == names and before.pose_source.kind == kind
        assert all(r.calibration is None for r in before.robots) and before.twin is not None
        if kind == "camera":
            print("\n" + calibrate_arena_live(lab, tmp_path).stdout)
            before = load_lab_config(lab)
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
        errors = recovery_errors(cal, state["hidden"])
        print(kind, "recovered - hidden:", errors)
        # the camera (10 fps, pixel noise, frames dropped under load) sees the wheel
        # factors less sharply: 1-4.6 % on the bench, up to 8.8 % on a loaded machine
        assert_recovered(errors, wheel_pct=10.0 if kind == "camera" else 5.0)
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


def recovery_errors(cal, hidden) -> dict:
    """Per robot: heading offset error (deg), marker offset error (mm), worst wheel factor error (%)."""
    out = {}
    for rb in cal.robots:
        h = hidden[rb.name]
        m = rb.marker_mount
        out[rb.name] = (
            round(math.degrees(m.heading_offset_rad - h["heading_offset_rad"]), 2),
            round(1000 * math.hypot(m.offset_x_m - h["marker_offset_m"][0], m.offset_y_m - h["marker_offset_m"][1]), 2),
            round(100 * max(abs(rb.calibration.left_factor / h["wheel_factors"][0] - 1),
                            abs(rb.calibration.right_factor / h["wheel_factors"][1] - 1)), 2))
    return out


def assert_recovered(errors: dict, wheel_pct: float = 4.0) -> None:
    for name, (head_deg, off_mm, wheel) in errors.items():
        assert abs(head_deg) < 2.5 and off_mm < 3.0 and wheel < wheel_pct, (name, errors[name])


def test_camera_trial_after_a_delivered_one_starts_from_the_reset(tmp_path):
    """Two camera trials in a row on one server: the first delivers, the twin is
    reset, the second must transport the object again.  Before the fix it
    "delivered" in 0.0 s: its first camera frame had been rendered before the
    reset and showed the object at the goal.  (No hidden miscalibration, so no
    robot calibration is needed; a goal 0.55 m from the start keeps it short.  The
    camera sends each frame 0.2 s after it read the world, as an IP camera does:
    at 10 fps a frame of the old world is then always on its way when the reset
    comes.  Not more: the trial steers on poses one camera latency plus up to a
    frame and a tick old, and the paper's controller, given poses 0.4-0.5 s old,
    now and then pushes the object past the goal's side and stalls there, about
    0.2 m off (bench/bench_pose_delay.py, 60 seeded fallback trials with poses 0.2 /
    0.3 / 0.4 / 0.5 s old: 0, 0, 6, 6 stalled).  With 0.3 s it failed 1 run in 8 even
    with the camera read newest-frame-first (load 5-13); read frame by frame, a
    slow tracker's poses seconds old made it fail every time.)"""
    twin, lab, _ = start_twin(tmp_path, seed=None, pose_source="camera", world={"camera": {"latency_s": 0.2}})
    try:
        with Server(tmp_path / "data", extra=("--config", str(lab))) as srv:
            c = srv.client()
            got = []
            for k in range(2):
                # the second trial is asked for the moment the first has ended
                tid = c.post("/trials", json={"mode": "hardware", "start": True, "goal": [0.1, 0.0],
                                              "max_time_s": 120}).json()["id"]
                st = wait_ended(c, tid, 200)
                s = st["summary"]
                events = [e["text"] for e in c.get(f"/trials/{tid}/events").json()]
                got.append((s["delivered"], s["transport_time_s"], s["ended_by"]))
                print(f"camera trial {k + 1}: {s['ended_by']}, transport {s['transport_time_s']} s, "
                      f"final distance {s['final_distance_m']}")
                assert any("lab twin reset" in e for e in events)
                # (the final distance tells a stall beside the goal (about 0.2 m) from a
                # trial that never moved the object (0.55 m); the last events seldom do)
                assert s["delivered"], (k, s["ended_by"], s["final_distance_m"], s["time_to_first_contact_s"],
                                        events[-5:])
            # both moved the object 0.55 m: at the robots' top speed (0.13 m/s) no
            # faster than ~4 s, never 0.0 s
            for delivered, t, _ in got:
                assert t is not None and t > 5.0, got
    finally:
        stop_twin(twin)
