"""Links against virtual e-pucks over real ptys, loopback TCP and in-process
loopback: commands arrive, losses are noticed within a tick, reconnection sends
a stop first, noise does not desynchronise, a slow robot delays nobody, and
close/e-stop leave every robot at speed 0."""
from __future__ import annotations

import statistics
import threading
import time

import pytest

from hil import epuck_codec as C
from hil.epuck_link import LinkGroup, check_url, open_link, open_loopback_link
from hil.link_evidence import STILL_SPAN_S
from sim_fallback.sercom_firmware import quantise_epuck1
from sim_fallback.server_loop import ServerLoop
from sim_fallback.virtual_epuck import IdealWheels, VirtualEpuck, serve_pty, serve_tcp

FIRMWARE = {"epuck1-text": "epuck1", "epuck1-binary": "epuck1", "epuck2": "epuck2",
            "epuck2-wifi": "epuck2-wifi"}
TIMEOUT_S = 0.05


class Rig:
    """N virtual robots, each served over ``transport``, linked in one group."""

    def __init__(self, n, protocol="epuck1-text", transport="pty", **link_opts):
        self.loop = ServerLoop() if transport != "loopback" else None
        self.robots = [VirtualEpuck(IdealWheels(), protocol=FIRMWARE[protocol], name=f"r{i}")
                       for i in range(n)]
        self.servers, links = [], []
        link_opts.setdefault("timeout_s", TIMEOUT_S)
        for i, rb in enumerate(self.robots):
            if transport == "pty":
                srv = serve_pty(rb, loop=self.loop)
                links.append(open_link(srv.path, protocol, f"r{i}", **link_opts))
            elif transport == "tcp":
                # 50 ms loss threshold: the firmware's Nagle (no TCP_NODELAY) against the
                # PC's delayed ACKs spaces packets up to ~40 ms, so these rigs keep NODELAY
                srv = serve_tcp(rb, loop=self.loop, nodelay=True)
                links.append(open_link(srv.url, protocol, f"r{i}", **link_opts))
            else:
                srv = None
                links.append(open_loopback_link(rb, protocol, f"r{i}", **link_opts))
            if srv:
                self.servers.append(srv)
        self.group = LinkGroup(links)
        assert self.group.wait_connected(3.0), self.group.states()

    def close(self):
        self.group.close()
        for s in self.servers:
            s.close()
        if self.loop:
            self.loop.close()


@pytest.fixture
def rigs(no_leaks):
    made = []

    def make(*a, **kw):
        rig = Rig(*a, **kw)
        made.append(rig)
        return rig
    yield make
    for rig in made:
        rig.close()
    for rig in made:
        assert all(rb.speeds == (0, 0) for rb in rig.robots), "a robot was left driving"


def is_drive(cmd) -> bool:
    if isinstance(cmd, C.SetSpeed):
        return (cmd.left, cmd.right) != (0, 0)
    if isinstance(cmd, (C.SetActuators, C.WifiRequest)):
        return (cmd.actuators.left, cmd.actuators.right) != (0, 0)
    return False


def is_stop(cmd) -> bool:
    return isinstance(cmd, (C.Stop, C.SetSpeed, C.SetActuators, C.WifiRequest)) and not is_drive(cmd)


def arrival(robot, since, speeds):
    """Clock time the robot first received a drive with ``speeds`` after ``since``."""
    for t, c in list(robot.history):
        if t < since:
            continue
        if isinstance(c, C.SetSpeed) and (c.left, c.right) == speeds:
            return t
        if isinstance(c, (C.SetActuators, C.WifiRequest)) and \
                (c.actuators.left, c.actuators.right) == speeds:
            return t
    return None


# ------------------------------------------------------------------- inputs
def test_bad_urls_and_protocols_are_rejected_clearly():
    with pytest.raises(ValueError, match="unknown e-puck protocol"):
        open_link("/dev/null", "epuck3", "a")
    with pytest.raises(ValueError, match="no such device"):
        open_link("/dev/rfcomm-does-not-exist", "epuck1-text", "a")
    with pytest.raises(ValueError, match="socket://HOST:PORT"):
        check_url("socket://localhost")
    with pytest.raises(ValueError, match="unsupported URL scheme"):
        check_url("http://127.0.0.1:80")
    with pytest.raises(ValueError, match="needs robot="):
        open_link("loopback", "epuck1-text", "a")
    with pytest.raises(ValueError, match="non-empty"):
        check_url("")
    robot = VirtualEpuck(IdealWheels(), protocol="epuck1")
    with pytest.raises(ValueError, match="does not match"):
        open_loopback_link(robot, "epuck2-wifi", "a")
    with pytest.raises(TypeError, match="open_loopback"):
        open_loopback_link(object(), "epuck1-text", "a")


def test_bad_speeds_are_rejected(rigs):
    link = rigs(1, transport="loopback").group["r0"]
    with pytest.raises(TypeError, match="steps/s"):
        link.command_speeds("fast", 0)
    with pytest.raises(ValueError, match="finite"):
        link.command_speeds(float("nan"), 0)
    with pytest.raises(KeyError, match="no link named"):
        LinkGroup([link]).send_all({"nobody": (1, 1)})


# ------------------------------------------------------------------ traffic
@pytest.mark.parametrize("protocol,transport", [
    ("epuck1-text", "pty"), ("epuck1-binary", "pty"), ("epuck2", "pty"),
    ("epuck2-wifi", "tcp"), ("epuck1-text", "tcp"), ("epuck2", "loopback")])
def test_commands_reach_the_robot(rigs, protocol, transport):
    rig = rigs(2, protocol, transport)
    limit = 1100 if protocol.startswith("epuck2") else 1000
    for k in range(5):
        res = rig.group.send_all({"r0": (100 * k, -50), "r1": (limit, -limit)}, wait=True)
        assert res == {"r0": True, "r1": True}
        assert rig.robots[0].speeds == (100 * k, -50)
        assert rig.robots[1].speeds == (limit, -limit)
    with pytest.raises(ValueError, match="outside"):        # beyond the firmware: refused, not clamped
        rig.group.send_all({"r0": (0, 0), "r1": (limit + 1, 0)}, wait=True)
    assert rig.robots[1].speeds == (limit, -limit) and rig.robots[0].speeds == (400, -50)
    first = [c for _, c in rig.robots[0].history if not isinstance(c, C.GetBattery)][0]
    assert is_stop(first)                                     # handshake is a stop
    h = rig.group["r0"].health()
    assert h["state"] == "connected" and h["acked"] >= 6 and h["timeouts"] == 0
    # WiFi: "latency" is until the stream shows the command applied; a stopped
    # wheel is only shown still after STILL_SPAN_S of packets (issue 23, L2)
    slack_ms = STILL_SPAN_S * 1000 + 100 if protocol == "epuck2-wifi" else 0
    assert h["latency_ms_median"] is not None and h["latency_ms_p99"] < 50 + slack_ms
    assert h["battery_raw"] is None or h["battery_raw"] == 3400


def test_loopback_lockstep_is_deterministic(no_leaks):
    def trial():
        t = [0.0]
        robots = [VirtualEpuck(IdealWheels(clock=lambda: t[0]), clock=lambda: t[0]) for _ in range(3)]
        group = LinkGroup([open_loopback_link(rb, "epuck1-binary", f"r{i}", keepalive_s=None)
                           for i, rb in enumerate(robots)])
        assert group.wait_connected(1.0)
        for k in range(40):
            res = group.send_all({f"r{i}": (10 * k + i, -k) for i in range(3)}, wait=True)
            assert all(res.values())
            t[0] += 0.1                           # the plant steps after every command landed
        counters = [rb.step_counters() for rb in robots]
        group.close()
        return counters, [[c for _, c in rb.history] for rb in robots]
    a, b = trial(), trial()
    assert a == b
    # the e-puck1's stepper timer runs at 10000 / floor(10000 / v) steps/s
    assert a[0][0] == (int(sum(quantise_epuck1(10 * k) * 0.1 for k in range(40)) + 1e-9),
                       -int(sum(quantise_epuck1(k) * 0.1 for k in range(40)) + 1e-9))


def test_low_battery_shows_in_health(rigs):
    rig = rigs(1, "epuck1-text", "loopback", keepalive_s=0.02)
    rig.robots[0].set_low_battery(2600)
    deadline = time.monotonic() + 1.0
    while rig.group["r0"].health()["battery_raw"] != 2600 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert rig.group["r0"].health()["battery_raw"] == 2600


@pytest.mark.parametrize("protocol", ["epuck1-text", "epuck1-binary"])
def test_battery_is_read_while_commands_flow(rigs, protocol):
    """Commands every 20 ms never leave the link idle for a keep-alive, yet
    the battery is read every battery_poll_s between two commands."""
    rig = rigs(1, protocol, "pty", battery_poll_s=0.2)
    link, robot = rig.group["r0"], rig.robots[0]
    t0 = time.monotonic()
    seen = set()
    while time.monotonic() - t0 < 1.5:
        link.command_speeds(100, -100)
        if time.monotonic() - t0 > 0.7 and robot.battery_raw != 2600:
            robot.set_low_battery(2600)
        seen.add(link.health()["battery_raw"])
        time.sleep(0.02)
    h = link.health()
    assert h["battery_raw"] == 2600 and h["battery_age_s"] < 0.5
    assert None in seen or len(seen) >= 2          # it changed while driving
    polls = [c for c in robot.commands(since=0) if type(c).__name__ == "GetBattery"]
    assert 4 <= len(polls) <= 12                   # ~every 0.2 s over 1.5 s, not every tick
    assert h["timeouts"] == 0 and link.state == "connected"


# ------------------------------------------------------------- loss/reconnect
def tick_until(group, cond, speeds, timeout_s, period_s=0.1):
    """Send ``speeds`` every ``period_s`` until ``cond()``; return elapsed seconds."""
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout_s:
            return None
        group.send_all({n: speeds for n in group.links})
        deadline = time.monotonic() + period_s
        while time.monotonic() < deadline and not cond():
            time.sleep(0.002)
    return time.monotonic() - t0


@pytest.mark.parametrize("protocol,transport", [
    ("epuck1-text", "pty"), ("epuck1-binary", "pty"), ("epuck2-wifi", "tcp")])
def test_drop_lost_within_a_tick_then_reconnect_with_stop_first(rigs, protocol, transport):
    rig = rigs(3, protocol, transport)
    g, r0 = rig.group, rig.robots[0]
    g.send_all({n: (200, 200) for n in g.links}, wait=True)
    r0.drop_link()
    t_drop = time.monotonic()
    lost_after = tick_until(g, lambda: g["r0"].state == "lost", (300, 300), 1.0)
    assert lost_after is not None and lost_after <= 0.1, g.health()["r0"]
    assert g.lost() == ["r0"]
    # the others kept their timing meanwhile
    t = time.monotonic()
    g.send_all({"r1": (111, 1), "r2": (111, 2)})
    for rb, sp in ((rig.robots[1], (111, 1)), (rig.robots[2], (111, 2))):
        deadline = time.monotonic() + 0.5
        while arrival(rb, t, sp) is None and time.monotonic() < deadline:
            time.sleep(0.001)
        # the WiFi firmware reads a command once per socket-task cycle (15 ms, socket_e-puck2.c)
        assert arrival(rb, t, sp) - t < 0.02 + (0.015 if protocol == "epuck2-wifi" else 0.0)
    assert g["r1"].state == g["r2"].state == "connected"
    assert g["r0"].command_speeds(500, 500) == 0          # refused while lost
    assert r0.speeds == (200, 200)                        # still driving: nobody can reach it
    time.sleep(0.3)
    r0.restore_link()
    t_restore = time.monotonic()
    back_after = tick_until(g, lambda: g["r0"].state == "connected", (400, 400), 3.0)
    assert back_after is not None and back_after <= 2.0
    after = [c for t, c in r0.history if t >= t_restore and (is_stop(c) or is_drive(c))]
    assert after and is_stop(after[0]), after[:3]
    assert r0.speeds == (0, 0) or is_stop(after[0])
    assert g.send_all({"r0": (123, 45)}, wait=True) == {"r0": True}
    assert r0.speeds == (123, 45)
    assert g["r0"].health()["reconnects"] == 1
    assert t_drop < t_restore


def test_keepalive_notices_a_silent_drop_without_commands(rigs):
    rig = rigs(1, "epuck1-text", "pty", keepalive_s=0.05)
    rig.robots[0].drop_link()
    t = time.monotonic()
    while rig.group["r0"].state != "lost" and time.monotonic() - t < 1.0:
        time.sleep(0.005)
    assert time.monotonic() - t < 0.2


def test_send_all_wait_reports_a_lost_link(rigs):
    rig = rigs(2, "epuck1-binary", "pty")
    rig.robots[1].drop_link()
    t = time.monotonic()
    res = rig.group.send_all({"r0": (10, 10), "r1": (10, 10)}, wait=True)
    assert res == {"r0": True, "r1": False}
    assert time.monotonic() - t < 0.2
    assert rig.group["r1"].state == "lost"


# --------------------------------------------------------------------- noise
@pytest.mark.parametrize("protocol", ["epuck1-text", "epuck1-binary", "epuck2"])
def test_garbage_and_banner_mid_stream_do_not_desync(rigs, protocol):
    rig = rigs(1, protocol, "pty")
    g, rb, link = rig.group, rig.robots[0], rig.group["r0"]
    for k in range(30):
        if k % 3 == 0:
            rb.inject_garbage(b"\x93\xfe#", before_next_reply=True)
        if k % 5 == 1:
            rb.inject_banner(before_next_reply=True)
        if k % 7 == 2:
            rb.inject_banner()                   # between replies
        assert g.send_all({"r0": (k, -k)}, wait=True) == {"r0": True}
        assert rb.speeds == (k, -k)
    h = link.health()
    assert h["state"] == "connected" and h["timeouts"] == 0 and h["reconnects"] == 0
    if protocol == "epuck1-text":
        # garbage glued to a banner line counts as that banner, not as stray
        assert h["banners"] >= 6 and h["stray"] >= 8
    if protocol == "epuck1-binary":
        assert h["retries"] >= 10                # echo mismatch -> flushed and re-sent


def test_not_found_reply_is_retried_once(rigs):
    rig = rigs(1, "epuck1-text", "loopback")
    rb = rig.robots[0]
    real = rb.receive
    state = {"n": 0}

    def garbled(data):
        if data.startswith(b"D") and state["n"] == 0:
            state["n"] += 1
            return C.NOT_FOUND_LINE              # as if the line arrived garbled
        return real(data)
    rb.receive = garbled
    assert rig.group.send_all({"r0": (77, 77)}, wait=True) == {"r0": True}
    assert rb.speeds == (77, 77) and rig.group["r0"].health()["retries"] == 1


# ---------------------------------------------------------------- timing
def test_slow_robot_does_not_delay_the_others(rigs):
    rig = rigs(4, "epuck1-text", "pty")
    g = rig.group
    rig.robots[0].reply_delay_s = 0.2            # answers after 200 ms
    worst, calls = [], []
    for k in range(10):
        sp = {f"r{i}": (k + 1, i) for i in range(4)}
        t = time.monotonic()
        g.send_all(sp)
        calls.append(time.monotonic() - t)
        deadline = t + 0.1
        while time.monotonic() < deadline:
            time.sleep(0.002)
        lat = [arrival(rig.robots[i], t, (k + 1, i)) for i in (1, 2, 3)]
        assert None not in lat, (k, lat)
        worst.append(max(x - t for x in lat))
    assert max(calls) < 0.005                     # the caller never blocks
    worst.sort()
    # The others' commands leave within 5 ms (median); a tail on a loaded CI
    # machine is scheduling, not the slow robot: blocking on it would cost
    # 200 ms on every tick.  (The bench measures p99 on a quiet machine.)
    assert statistics.median(worst) <= 0.005, worst
    assert worst[-1] < 0.1, worst
    assert g["r1"].state == g["r2"].state == g["r3"].state == "connected"
    assert g["r0"].health()["timeouts"] >= 1     # 200 ms > its 50 ms timeout
    rig.robots[0].reply_delay_s = 0


# ------------------------------------------------------------------ safety
def test_estop_from_another_thread_and_close_stop_everything(rigs):
    rig = rigs(3, "epuck1-binary", "pty")
    g = rig.group
    g.send_all({n: (500, -500) for n in g.links}, wait=True)
    assert all(rb.speeds == (500, -500) for rb in rig.robots)
    th = threading.Thread(target=g.estop)
    t = time.monotonic()
    th.start()
    th.join()
    while any(rb.speeds != (0, 0) for rb in rig.robots) and time.monotonic() - t < 1:
        time.sleep(0.001)
    assert time.monotonic() - t < 0.1
    assert all(l.command_speeds(300, 300) == 0 for l in g)        # latched
    time.sleep(0.02)
    assert all(rb.speeds == (0, 0) for rb in rig.robots)
    g.release_estop()
    assert all(g.send_all({n: (50, 50) for n in g.links}, wait=True).values())
    assert g.stop_all(wait_ack=True) == {n: True for n in g.links}
    g.send_all({n: (60, 60) for n in g.links}, wait=True)
    g.close()
    assert all(rb.speeds == (0, 0) for rb in rig.robots)
    assert set(g.states().values()) == {"closed"}


def test_close_stops_a_robot_whose_link_was_lost(rigs):
    rig = rigs(2, "epuck1-text", "pty")
    g, r1 = rig.group, rig.robots[1]
    g.send_all({"r0": (100, 100), "r1": (100, 100)}, wait=True)
    r1.drop_link()
    tick_until(g, lambda: g["r1"].state == "lost", (100, 100), 1.0)
    r1.restore_link()
    g.close()                                    # reconnects once just to stop
    assert r1.speeds == (0, 0) and rig.robots[0].speeds == (0, 0)


def test_deadman_stops_a_robot_whose_commands_stop_coming(rigs):
    """A stalled control loop must not leave a robot driving on its last command."""
    rig = rigs(2, "epuck1-binary", "pty")
    g = rig.group
    assert g.send_all({"r0": (300, 300), "r1": (200, 200)}, wait=True) == {"r0": True, "r1": True}
    assert rig.robots[0].speeds == (300, 300)
    deadline = time.monotonic() + 2.0
    while rig.robots[0].speeds != (0, 0) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert rig.robots[0].speeds == (0, 0) and rig.robots[1].speeds == (0, 0)
    assert g["r0"].health()["deadman_stops"] == 1
    assert g["r0"].state == "connected"                 # and it can be driven again
    assert g.send_all({"r0": (100, 100)}, wait=True) == {"r0": True}
    assert rig.robots[0].speeds == (100, 100)


def test_a_closed_link_under_a_running_group_counts_as_lost(rigs):
    rig = rigs(2, "epuck1-text", "pty")
    rig.group["r1"].close()
    assert rig.group.lost() == ["r1"]
