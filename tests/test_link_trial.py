"""Fallback trials whose wheel commands cross real links as e-puck bytes."""
import time

import numpy as np
import pytest

from hil import epuck_codec as C
from hil.clock import SimClock
from hil.fallback import build_plant, run_fallback_trial
from hil.link_io import open_fallback_links
from hil.scenarios import get_scenario
from hil.trial import TrialOptions, TrialRunner

SEED = 5          # real-robot seed 5 delivers in about 42 s simulated


def summary(link, protocol="epuck1-binary"):
    r = run_fallback_trial(get_scenario("real-robot"), TrialOptions(seed=SEED, max_time_s=120),
                           link=link, protocol=protocol)
    s = r.summary()
    s.pop("wall_time_s")
    return s


def test_identical_results_whichever_link_carries_the_bytes():
    direct = summary("direct")
    assert direct["delivered"]
    for link in ("loopback", "pty", "tcp"):
        assert summary(link) == direct, link


@pytest.mark.parametrize("protocol", ["epuck1-text", "epuck2"])
def test_identical_results_whichever_protocol(protocol):
    assert summary("loopback", protocol) == summary("direct")


def is_drive(cmd):
    if isinstance(cmd, C.SetSpeed):
        return (cmd.left, cmd.right) != (0, 0)
    return False


def is_stop(cmd):
    return isinstance(cmd, (C.Stop, C.SetSpeed)) and not is_drive(cmd)


def rig(link="pty", protocol="epuck1-binary", seed=SEED, max_time=60.0):
    scn = get_scenario("real-robot")
    plant = build_plant(scn, seed)
    io = open_fallback_links(plant, link, protocol, lockstep=True)
    runner = TrialRunner(scn, plant.frame, io, SimClock(0.1, plant.step),
                         TrialOptions(seed=seed, max_time_s=max_time, stop_on_delivery=False))
    return scn, plant, io, runner


def test_link_dropped_mid_trial_robot_lost_then_back_with_stop_first():
    scn, plant, io, runner = rig()
    robot = io.robots[2]
    log = []
    marks = {}

    def on_tick(st):
        k = len(log)
        log.append(io.lost().copy())
        if k == 30:
            robot.drop_link()
            marks["drop_tick"] = k
        if k == 60:
            robot.restore_link()
            marks["t_restore"] = time.monotonic()
            marks["restore_tick"] = k
            deadline = time.monotonic() + 3.0
            while io.group["r2"].state != "connected" and time.monotonic() < deadline:
                time.sleep(0.01)
            marks["back_after_s"] = time.monotonic() - marks["t_restore"]
    runner.on_tick = on_tick
    try:
        res = runner.run()
    finally:
        io.close()
    lost = np.array(log)
    # lost within one tick of the drop; the others never
    first_lost = int(np.flatnonzero(lost[:, 2])[0])
    assert 30 <= first_lost <= 31 + 1
    assert not lost[:, [0, 1, 3, 4]].any()
    assert res.ended_by == "timeout" and len(log) > 100          # the trial went on
    # back within 2 s of the link returning, and stop came first
    assert marks["back_after_s"] <= 2.0
    after = [c for t, c in robot.history if t >= marks["t_restore"] and (is_stop(c) or is_drive(c))]
    assert after and is_stop(after[0]), after[:3]
    assert any(is_drive(c) for c in after)                     # and it was driven again
    assert not lost[-5:, 2].any()


def test_keyboard_interrupt_leaves_every_virtual_robot_stopped():
    scn, plant, io, runner = rig()

    def progress(t, d):
        if t >= 5.0:
            raise KeyboardInterrupt
    runner.opt.progress = progress
    try:
        with pytest.raises(KeyboardInterrupt):
            runner.run()
        was_driving = [any(is_drive(c) for _, c in r.history) for r in io.robots]
        assert all(was_driving)
        assert all(r.speeds == (0, 0) for r in io.robots)
        assert all(plant.commanded(i) == (0.0, 0.0) for i in range(plant.n))
    finally:
        io.close()
    assert all(r.speeds == (0, 0) for r in io.robots)


def test_estop_stops_every_virtual_robot_within_one_tick():
    scn, plant, io, runner = rig(link="tcp")
    ticks = []

    def on_tick(st):
        ticks.append(st["t"])
        if len(ticks) == 20:
            runner.estop()
    runner.on_tick = on_tick
    try:
        res = runner.run()
        assert res.ended_by == "estop" and len(ticks) <= 21
        assert all(r.speeds == (0, 0) for r in io.robots)
    finally:
        io.close()


def test_close_sends_stop_to_every_robot():
    scn, plant, io, runner = rig(link="loopback")
    io.command(np.full((5, 2), 300))
    assert all(r.speeds == (300, 300) for r in io.robots)
    io.close()
    assert all(r.speeds == (0, 0) for r in io.robots)
