"""The trial loop's own safety: a controller that returns a non-finite
velocity stops every robot and fails the trial with the reason (on the
direct path, over e-puck links, and through the server on the lab simulator);
a paced trial sees a stop within one sleep slice whatever its realtime factor."""
from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

import hil.trial as trial_mod
from hil.clock import SimClock
from hil.fallback import DirectPlantIO, build_plant
from hil.scenarios import get_scenario
from hil.trial import TrialFailed, TrialOptions, TrialRunner
from hil.trial_manager import PacedSimClock

from test_server_util import free_port, lab_world, wait_for


def nan_after(monkeypatch, ticks: int, robot: int = 1, value=np.nan):
    """Make the controller return ``value`` for ``robot`` from tick ``ticks`` on."""
    real = trial_mod.control_tick          # the loop's one call: sensing and controller
    calls = {"n": 0}

    def fake(*a, **kw):
        s, d = real(*a, **kw)
        calls["n"] += 1
        if calls["n"] > ticks:
            d.velocities[robot] = value
        return s, d
    monkeypatch.setattr(trial_mod, "control_tick", fake)
    return calls


class Recording(DirectPlantIO):
    def __init__(self, plant):
        super().__init__(plant)
        self.sent = []

    def command(self, steps):
        self.sent.append(np.array(steps))
        super().command(steps)


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_velocity_fails_the_trial_and_stops_every_robot(monkeypatch, value):
    scn = get_scenario("real-robot")
    plant = build_plant(scn, 0)
    io = Recording(plant)
    nan_after(monkeypatch, 20, robot=1, value=value)
    runner = TrialRunner(scn, plant.frame, io, SimClock(0.1, plant.step), TrialOptions(seed=0))
    with pytest.raises(TrialFailed, match=r"non-finite velocity .* r1"):
        runner.run()
    assert any(np.any(s != 0) for s in io.sent), "robots never drove before the fault"
    assert len(io.sent) == 20                 # nothing sent for the bad tick
    assert not np.any(plant._commands), "a robot was left driving"
    assert runner.result.ended_by == "error"


@pytest.mark.parametrize("protocol", ["epuck1-text", "epuck1-binary", "epuck2", "epuck2-wifi"])
def test_non_finite_velocity_over_links_stops_every_virtual_robot(monkeypatch, protocol):
    from hil.link_io import open_fallback_links
    scn = get_scenario("real-robot")
    plant = build_plant(scn, 0)
    io = open_fallback_links(plant, "loopback", protocol, lockstep=True)
    nan_after(monkeypatch, 10)
    try:
        runner = TrialRunner(scn, plant.frame, io, SimClock(0.1, plant.step), TrialOptions(seed=0))
        with pytest.raises(TrialFailed):
            runner.run()
        assert all(rb.speeds == (0, 0) for rb in io.robots)
        assert not np.any(plant._commands)
    finally:
        io.close()


def test_hardware_trial_with_a_non_finite_velocity_ends_failed_with_the_reason(monkeypatch, tmp_path):
    """Through the trial manager on the lab simulator (virtual e-pucks on ptys)."""
    from fastapi.testclient import TestClient
    from hil.grf_server import ServerSettings, create_app
    from hil.lab_config import parse_lab_config
    from sim_fallback.lab_sim import LabSim
    port = free_port(socket.SOCK_DGRAM)
    sim = LabSim(lab_world(3, port)).start()
    try:
        cfg = parse_lab_config(sim.lab_config(pose_port=port))
        nan_after(monkeypatch, 15, robot=2)
        with TestClient(create_app(ServerSettings(cfg, tmp_path / "data"))) as c:
            r = c.post("/trials", json={"mode": "hardware", "goal": [0.65, 0.0], "start": True,
                                        "record_rrd": False})
            assert r.status_code == 201, r.text
            tid = r.json()["id"]
            st = wait_for(lambda: (lambda s: s if s["state"] in ("failed", "finished", "stopped")
                                   else None)(c.get(f"/trials/{tid}").json()), 30, 0.1, "trial end")
            assert st["state"] == "failed", st
            assert "non-finite velocity" in st["error"] and "every robot stopped" in st["error"], st
            time.sleep(0.3)
            assert all(v == (0, 0) for v in sim.commanded().values()), sim.commanded()
            # the slot is free again
            assert c.app.state.manager.running_hardware() is None
    finally:
        sim.close()


def test_paced_tick_sees_a_stop_within_one_slice_whatever_the_factor():
    stop = threading.Event()
    clock = PacedSimClock(0.1, None, 1e-6, interrupted=stop.is_set)   # one tick would sleep 1e5 s
    done = threading.Event()

    def tick():
        clock.tick()
        done.set()
    threading.Thread(target=tick, daemon=True).start()
    time.sleep(0.3)
    assert not done.is_set()              # it does pace
    t0 = time.monotonic()
    stop.set()
    assert done.wait(5.0), "the tick slept through the stop"
    print(f"paced tick returned {1e3 * (time.monotonic() - t0):.1f} ms after the stop")


def test_paced_child_trial_wakes_on_stop(monkeypatch):
    """child_main wires the runner's stop into the clock."""
    from hil import clock as clocks
    from hil import trial_manager as tm
    made = []
    real = clocks.PacedSimClock

    class Spy(real):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            made.append(self)
    monkeypatch.setattr(clocks, "PacedSimClock", Spy)

    class Q:
        def __init__(self):
            self.items = []

        def put(self, x):
            self.items.append(x)

    class Ctrl:
        def __init__(self):
            self.ev = threading.Event()

        def recv(self):
            self.ev.wait()
            return ("stop", "stopped")
    scn = get_scenario("real-robot")
    spec = {"mode": "fallback", "scenario": scn, "seed": 0, "max_time_s": 600, "record_path": None,
            "link": "direct", "realtime_factor": 1e-6, "replay_csv": None, "robot_names": None}
    q, ctrl = Q(), Ctrl()
    th = threading.Thread(target=tm.child_main, args=(spec, q, ctrl), daemon=True)
    th.start()
    wait_for(lambda: any(k == "tick" for k, *_ in q.items), 30, what="first tick")
    t0 = time.monotonic()
    ctrl.ev.set()
    th.join(5.0)
    assert not th.is_alive(), "the paced trial did not see its stop"
    kind, summary, _ = q.items[-1]
    assert kind == "done" and summary["ended_by"] == "stopped", q.items[-1]
    assert made and made[0].factor == 1e-6
    print(f"paced child ended {1e3 * (time.monotonic() - t0):.0f} ms after stop")


def test_a_command_the_choke_point_refuses_ends_the_trial_with_every_robot_stopped(monkeypatch):
    """Whatever produced it (here: a mapping that hands over INT64_MIN, as
    np.rint(nan).astype(int) did), the link refuses it, sends nothing for that
    tick, and the loop's way out stops every robot."""
    from hil import epuck_codec as C
    from hil.link_io import open_fallback_links
    real = trial_mod.holonomic_to_steps
    calls = {"n": 0}

    def wrapped(*a, **kw):
        s = real(*a, **kw)
        calls["n"] += 1
        if calls["n"] > 10:
            s = s.astype(np.int64)
            s[0, 0] = np.iinfo(np.int64).min
        return s
    monkeypatch.setattr(trial_mod, "holonomic_to_steps", wrapped)
    scn = get_scenario("real-robot")
    plant = build_plant(scn, 0)
    io = open_fallback_links(plant, "loopback", "epuck1-binary", lockstep=True)
    try:
        runner = TrialRunner(scn, plant.frame, io, SimClock(0.1, plant.step), TrialOptions(seed=0))
        with pytest.raises(C.UnsafeWheelCommand, match="robot r0"):
            runner.run()
        assert all(rb.speeds == (0, 0) for rb in io.robots)
        drives = [c for rb in io.robots for _, c in rb.history if isinstance(c, C.SetSpeed)]
        assert drives and all(abs(c.left) <= 1000 and abs(c.right) <= 1000 for c in drives)
        assert not any(c.left == -1000 for c in drives), "the wrapped value was clamped and sent"
    finally:
        io.close()
