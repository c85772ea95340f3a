"""Links against robot doubles that burst as the firmware does (issue 23,
L1-L3): a WiFi robot without TCP_NODELAY whose sensor packets arrive several
per read and repeat, a Bluetooth robot whose acknowledgements take 250-650 ms.

* L1: a command counts as applied only on evidence (packets received at
  distinct times, or step counters that advanced as commanded); a reversal
  the robot never applied is not confirmed, it is re-sent.
* L2: a repeated sensor buffer (identical step counters) does not make a stop
  look applied while the wheels still turn.
* L3: ``health()`` latency is measured per reply from the write it answers
  (the oldest outstanding one), not from the newest write.
"""
from __future__ import annotations

import time

from firmware_doubles import BurstyWifiRobot, SlowAckBtRobot
from hil.epuck_link import open_link
from hil.link_state import percentile_ms

N_REVERSALS = 6


def _wifi(robot, **opts):
    link = open_link(robot.url, "epuck2-wifi", "w0", keepalive_s=None, command_ttl_s=None, **opts)
    assert link.wait_connected(3.0), link.health()
    return link


def _until(cond, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.01)
    return cond()


def test_l1_a_reversal_the_robot_never_applied_is_not_confirmed(no_leaks):
    robot = BurstyWifiRobot(period_s=0.01, burst=5)
    link = _wifi(robot)
    false_confirms = never_landed = 0
    try:
        speed = 300
        for k in range(N_REVERSALS):
            robot.deaf = False
            assert link.wait_acked(link.command_speeds(speed, speed), 1.5), link.health()
            robot.deaf = True                         # the reversal is lost on the radio
            resent0 = link.health()["resent"]
            if link.wait_acked(link.command_speeds(-speed, -speed), 0.6):
                false_confirms += 1
            else:
                assert link.health()["resent"] > resent0      # not shown applied: re-sent
            robot.deaf = False                        # the radio is back: a re-send lands
            never_landed += not _until(lambda: robot.speeds == (-speed, -speed), 1.5)
            speed = -speed
        h = link.health()
        print(f"L1: {false_confirms} of {N_REVERSALS} unapplied reversals confirmed, "
              f"{never_landed} never re-sent; packets {h['packets']}, "
              f"{sum(robot.sends) / max(1, len(robot.sends)):.0f} per send, resent {h['resent']}")
        assert false_confirms == never_landed == 0
    finally:
        link.close()
        robot.close()


def test_l1_reversals_applied_in_bursts_are_confirmed(no_leaks):
    robot = BurstyWifiRobot(period_s=0.01, burst=5, repeat=2)
    link = _wifi(robot)
    try:
        speed = 300
        for _ in range(N_REVERSALS):
            assert link.wait_acked(link.command_speeds(speed, -speed), 1.5), link.health()
            assert robot.speeds == (speed, -speed)
            speed = -speed
        assert link.wait_acked(link.command_speeds(15, 0), 1.5)      # too slow to show in a burst
        assert link.stop(wait_ack=True, timeout_s=1.5)
    finally:
        link.close()
        robot.close()
    assert robot.speeds == (0, 0)


def test_l2_a_repeated_buffer_does_not_confirm_a_stop_the_robot_never_applied(no_leaks):
    robot = BurstyWifiRobot(period_s=0.01, burst=1, repeat=3)
    link = _wifi(robot)
    false_stops = never_landed = 0
    try:
        for _ in range(N_REVERSALS):
            robot.deaf = False
            assert link.wait_acked(link.command_speeds(300, 300), 1.5)
            robot.deaf = True                         # the stop is lost: the wheels still turn
            if link.stop(wait_ack=True, timeout_s=0.6):
                false_stops += 1
            robot.deaf = False
            never_landed += not _until(lambda: robot.speeds == (0, 0), 1.5)   # re-sent until it landed
        print(f"L2: {false_stops} of {N_REVERSALS} unapplied stops confirmed, {never_landed} never "
              f"re-sent; resent {link.health()['resent']}")
        assert false_stops == never_landed == 0
    finally:
        link.close()
        robot.close()


def test_l3_latency_counts_from_the_write_each_reply_answers(no_leaks):
    robot = SlowAckBtRobot(delay_s=(0.25, 0.65), seed=23)
    link = open_link(robot.path, "epuck1-text", "b0", timeout_s=3.0, keepalive_s=None, command_ttl_s=None)
    try:
        assert link.wait_connected(3.0)
        t_end = time.monotonic() + 4.0
        k = 0
        while time.monotonic() < t_end:
            link.command_speeds(100 + k % 50, 100)
            k += 1
            time.sleep(0.1)
        assert link.wait_acked(link.command_speeds(0, 0), 3.0)
        h = link.health()
        delays = robot.ack_delays
        robot_ms = {q: percentile_ms(delays, q) for q in (0.5, 0.99)}
        print(f"L3: robot's radio held its {len(delays)} replies {min(delays) * 1000:.0f}-"
              f"{max(delays) * 1000:.0f} ms (median {robot_ms[0.5]:.0f}, p99 {robot_ms[0.99]:.0f}); "
              f"link latency median {h['latency_ms_median']:.0f} p99 {h['latency_ms_p99']:.0f} ms; "
              f"pipelined {h['pipelined']}, timeouts {h['timeouts']}")
        assert h["timeouts"] == 0 and h["pipelined"] > 0 and max(delays) >= 0.25
        # a reply's latency (written -> reply read) is longer than the time the
        # robot's radio held that reply, reply by reply: so is every percentile,
        # up to the two sets' different members (the link's window also holds the
        # last stop's reply) and the robot's own clock reads: 1 ms.  Counted from
        # the newest write instead, the median falls by a pipelined reply's wait
        # (hundreds of ms at these delays)
        assert h["latency_ms_median"] >= robot_ms[0.5] - 1.0
        assert h["latency_ms_p99"] >= robot_ms[0.99] - 1.0
    finally:
        link.close()
        robot.close()


def test_l1_l2_against_the_twins_firmware_wifi_robot(no_leaks):
    """The same against the lab twin's WiFi robot (sim_fallback, the ESP32
    socket task, no TCP_NODELAY): a reversal or a stop its motors never took
    is never confirmed, and lands once the motors obey again."""
    from sim_fallback.server_loop import ServerLoop
    from sim_fallback.virtual_epuck import IdealWheels, VirtualEpuck, serve_tcp
    loop = ServerLoop()
    rb = VirtualEpuck(IdealWheels(), protocol="epuck2-wifi", name="t0")
    srv = serve_tcp(rb, loop=loop)
    link = _wifi(srv)
    real = rb._set_speeds
    false_confirms = 0
    try:
        for target in [(-300, -300), (0, 0)] * 3:
            rb._set_speeds = real
            assert link.wait_acked(link.command_speeds(300, 300), 1.5)
            rb._set_speeds = lambda l, r: real(300, 300)      # the motors ignore what comes
            false_confirms += link.wait_acked(link.command_speeds(*target), 0.6)
            rb._set_speeds = real
            assert _until(lambda: rb.speeds == target, 1.5)   # re-sent until it landed
        print(f"twin: {false_confirms} of 6 unapplied reversals/stops confirmed; "
              f"resent {link.health()['resent']}")
        assert false_confirms == 0
    finally:
        rb._set_speeds = real
        link.close()
        srv.close()
        loop.close()
