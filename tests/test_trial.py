"""The trial runner: determinism, fail-safe exits, controls, a delivered trial."""
import json
import subprocess
import sys
import threading

import numpy as np
import pytest

from hil.clock import SimClock
from hil.fallback import DirectPlantIO, build_plant, run_fallback_trial
from hil.scenarios import get_scenario, list_scenarios
from hil.trial import TrialOptions, TrialRunner


class RecordingIO(DirectPlantIO):
    """Direct plant I/O that remembers what it was told."""

    def __init__(self, plant):
        super().__init__(plant)
        self.stops = 0
        self.commands = []

    def command(self, steps):
        super().command(steps)
        self.commands.append(np.array(steps))

    def stop_all(self):
        super().stop_all()
        self.stops += 1


def runner_for(scn, seed=0, **opt):
    plant = build_plant(scn, seed)
    io = RecordingIO(plant)
    r = TrialRunner(scn, plant.frame, io, SimClock(0.1, plant.step), TrialOptions(seed=seed, **opt))
    return r, plant, io


def test_every_named_scenario_builds_and_places_robots():
    for name in list_scenarios():
        scn = get_scenario(name)
        plant = build_plant(scn, 1)
        assert plant.n == scn.n_robots


def test_real_robot_trial_delivers():
    r = run_fallback_trial(get_scenario("real-robot"), TrialOptions(seed=0))
    assert r.delivered and r.ended_by == "delivered"
    assert r.transport_time_s <= 900 and r.final_distance_m <= 0.1
    assert r.time_to_first_contact_s is not None and r.time_to_first_contact_s < r.transport_time_s
    assert r.ticks[-1].distance_to_goal_m <= 0.1


def test_same_seed_same_result_different_seed_differs():
    scn = get_scenario("real-robot")
    a = run_fallback_trial(scn, TrialOptions(seed=3, max_time_s=40)).summary()
    b = run_fallback_trial(scn, TrialOptions(seed=3, max_time_s=40)).summary()
    c = run_fallback_trial(scn, TrialOptions(seed=4, max_time_s=40)).summary()
    for d in (a, b, c):
        d.pop("wall_time_s")
    assert a == b
    assert a != c


def test_timeout_ends_in_stop():
    r, plant, io = runner_for(get_scenario("real-robot"), max_time_s=5)
    res = r.run()
    assert res.ended_by == "timeout" and io.stops >= 1
    assert all(plant.commanded(i) == (0.0, 0.0) for i in range(plant.n))


def test_exception_in_loop_stops_every_robot():
    r, plant, io = runner_for(get_scenario("real-robot"))
    calls = {"n": 0}
    real = r.frames

    def failing():
        calls["n"] += 1
        if calls["n"] == 30:
            raise RuntimeError("pose source died")
        return real()
    r.frames = failing
    with pytest.raises(RuntimeError):
        r.run()
    assert io.stops >= 1 and r.result.ended_by == "error"
    assert any(np.abs(c).sum() > 0 for c in io.commands)           # robots were driving
    assert all(plant.commanded(i) == (0.0, 0.0) for i in range(plant.n))


def test_keyboard_interrupt_stops_every_robot():
    r, plant, io = runner_for(get_scenario("real-robot"))
    n = {"k": 0}

    def progress(t, d):
        n["k"] += 1
        if n["k"] == 20:
            raise KeyboardInterrupt
    r.opt.progress = progress
    with pytest.raises(KeyboardInterrupt):
        r.run()
    assert r.result.ended_by == "interrupted"
    assert all(plant.commanded(i) == (0.0, 0.0) for i in range(plant.n))


def test_estop_from_another_thread_stops_within_one_tick():
    r, plant, io = runner_for(get_scenario("real-robot"))
    seen = []

    def on_tick(st):
        seen.append(st["t"])
        if len(seen) == 25:
            threading.Thread(target=r.estop).start()
    r.on_tick = on_tick
    res = r.run()
    assert res.ended_by == "estop"
    assert len(seen) <= 27                                      # ended within a tick or so
    assert all(plant.commanded(i) == (0.0, 0.0) for i in range(plant.n))


def test_goal_change_and_robot_failure_requests():
    r, plant, io = runner_for(get_scenario("real-robot"), max_time_s=3)

    def on_tick(st):
        if abs(st["t"] - 1.0) < 1e-9:
            r.change_goal((0.2, 0.5))
            r.fail_robot(2)
    r.on_tick = on_tick
    res = r.run()
    assert r.task.goal.tolist() == [0.2, 0.5]
    assert res.failed_robots == [2]
    later = io.commands[-1]
    assert later[2].tolist() == [0, 0]
    with pytest.raises(ValueError):
        r.fail_robot(99)


def test_stale_robot_gets_zero_command():
    r, plant, io = runner_for(get_scenario("real-robot"), max_time_s=3, stale_after_s=0.5)
    real = plant.frame

    def frames():
        f = real()
        bodies = dict(f.bodies)
        if f.t > 1.0:
            bodies.pop("r1")             # robot 1 no longer tracked
        return type(f)(f.t, bodies)
    r.frames = frames
    r.run()
    late = [c for c in io.commands[-10:]]
    assert all(c[1].tolist() == [0, 0] for c in late)
    assert any(np.abs(c[0]).sum() > 0 for c in late)


def test_cli_demo_writes_summary(tmp_path):
    out = tmp_path / "demo"
    cmd = [sys.executable, "-m", "hil.cli", "demo", "--seed", "1", "--max-time", "20", "--out", str(out),
           "--quiet"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    s = json.loads((out / "summary.json").read_text())
    for key in ("scenario", "seed", "robots", "delivered", "transport_time_s", "sim_time_s", "wall_time_s"):
        assert key in s
    assert s["scenario"] == "real-robot" and s["seed"] == 1 and s["robots"] == 5
    assert (out / "trial.rrd").stat().st_size > 1000
    assert "real-robot seed 1" in p.stdout and p.stdout.count("\n") == 1
    # the same command again: the same summary, wall time aside
    p2 = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    s2 = json.loads((out / "summary.json").read_text())
    s.pop("wall_time_s"), s2.pop("wall_time_s")
    assert s == s2


def test_cli_demo_bad_scenario_is_a_clear_error():
    p = subprocess.run([sys.executable, "-m", "hil.cli", "demo", "--scenario", "nope"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "unknown scenario 'nope'" in p.stderr


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_cli_demo_signal_ends_in_stop(tmp_path, sig):
    import signal
    import time
    import os
    import json
    p = subprocess.Popen([sys.executable, "-m", "hil.cli", "demo", "--realtime", "--link", "pty",
                          "--quiet", "--max-time", "120", "--out", str(tmp_path)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=dict(os.environ, PYTHONFAULTHANDLER="1"),
                         # started as a background job would be: SIGINT ignored
                         # (it must still stop the robots)
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        # ready when the robots are driven: the trial's poses file has rows
        # (a fixed delay lost the race on a loaded machine: the signal came
        # before the demo had installed its handlers)
        poses = tmp_path / "poses.csv"
        deadline = time.monotonic() + 90
        while not (poses.exists() and poses.read_text().count("\n") > 12):
            if p.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"hil demo did not start driving robots (exit {p.poll()})")
            time.sleep(0.1)
        p.send_signal(getattr(signal, sig))
        try:
            out, err = p.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            # A hang is a failure; make it say where (faulthandler dumps every
            # thread's stack on SIGABRT).
            p.send_signal(signal.SIGABRT)
            out, err = p.communicate(timeout=10)
            pytest.fail(f"hil demo still running 30 s after {sig}; its threads:\n{err[-6000:]}")
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 130, err
    assert "every robot was sent stop" in err and "Traceback" not in err, err
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["ended_by"] == "interrupted", s
