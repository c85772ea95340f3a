"""The e-puck2 WiFi link reads the robot's sensor stream (tag and body in
separate writes), and link timing comes from the protocol's defaults or the
lab configuration: no spurious loss with a streaming robot or a slow
Bluetooth radio, a real silence is lost within the configured time."""
from __future__ import annotations

import threading
import time

import pytest
from pydantic import ValidationError

from hil import epuck_codec as C
from hil.epuck_link import LINK_DEFAULTS, LinkGroup, open_link
from hil.lab_config import RobotModel
from sim_fallback.radio import RadioModel, radio_for
from sim_fallback.server_loop import ServerLoop
from sim_fallback.virtual_epuck import IdealWheels, VirtualEpuck, serve_pty, serve_tcp


def wifi_rig(period_s, tag_gap_s=0.001, n=1, radio=None, **opts):
    loop = ServerLoop()
    radio = radio or RadioModel(wifi_period_s=period_s, wifi_tag_gap_s=tag_gap_s)
    robots = [VirtualEpuck(IdealWheels(), protocol="epuck2-wifi", name=f"w{i}", radio=radio) for i in range(n)]
    servers = [serve_tcp(rb, loop=loop) for rb in robots]
    group = LinkGroup([open_link(s.url, "epuck2-wifi", f"w{i}", **opts) for i, s in enumerate(servers)])
    return loop, robots, servers, group


def close_rig(loop, servers, group):
    group.close()
    for s in servers:
        s.close()
    loop.close()


def drive(group, seconds, hz=10.0, speeds=None):
    """Send changing speeds at ``hz`` for ``seconds``; return the refused count."""
    refused = 0
    k = 0
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        sp = speeds or ((200 + 10 * (k % 20), 150 - 10 * (k % 20)))
        for link in group:
            refused += link.command_speeds(*sp) == 0
        k += 1
        time.sleep(1.0 / hz)
    return refused


@pytest.mark.parametrize("period_s", [0.02, 0.015, 0.066])
def test_streaming_robot_no_spurious_loss_no_garbage(no_leaks, period_s):
    """The issue's measurement, shorter: 6 s at 10 Hz against a robot that
    streams (1 ms between tag and body).  Old link: reconnects, refused
    commands, a garbage packet taken as the acknowledgement."""
    loop, robots, servers, group = wifi_rig(period_s)
    try:
        assert group.wait_connected(3.0), group.states()
        link, rb = group["w0"], robots[0]
        seen = []
        stop = threading.Event()

        def watch():                                   # every state the link reports
            while not stop.is_set():
                st = link.latest_state()
                if st is not None:
                    seen.append(st[1])
                time.sleep(0.005)
        th = threading.Thread(target=watch)
        th.start()
        refused = drive(group, 6.0)
        stop.set()
        th.join()
        h = link.health()
        print(f"period {period_s * 1000:.0f} ms: packets {h['packets']} rate {h['packet_rate_hz']:.1f} Hz, "
              f"confirmed {h['confirmed']}, resent {h['resent']}, superseded {h['superseded']}, "
              f"confirm latency median {h['latency_ms_median']:.0f} ms")
        assert refused == 0
        assert h["timeouts"] == h["errors"] == h["reconnects"] == 0
        assert h["state"] == "connected"
        assert h["skipped_bytes"] == 0                 # never cut a packet
        assert all(p.battery_raw == rb.battery_raw and p.selector == 15 for p in seen)
        assert h["packet_rate_hz"] == pytest.approx(1 / period_s, rel=0.5)
        assert h["state_age_s"] < 0.5
        assert h["confirmed"] >= 1
        assert rb.speeds == link.health()["last_speeds"] or rb.speeds[0] >= 200
    finally:
        close_rig(loop, servers, group)
    assert robots[0].speeds == (0, 0)                  # close() sent stop, shown applied


def test_a_tag_arriving_alone_does_not_desync(no_leaks):
    # 30 ms between tag and body: every tag is read alone, then its body
    loop, robots, servers, group = wifi_rig(0.05, tag_gap_s=0.03)
    try:
        assert group.wait_connected(3.0)
        drive(group, 1.5, speeds=(300, 300))
        h = group["w0"].health()
        assert h["skipped_bytes"] == 0 and h["timeouts"] == 0 and h["packets"] >= 15
        assert group["w0"].latest_state()[1].selector == 15
    finally:
        close_rig(loop, servers, group)


def test_command_judged_applied_from_the_reported_steps(no_leaks):
    loop, robots, servers, group = wifi_rig(0.02)
    try:
        assert group.wait_connected(3.0)
        link, rb = group["w0"], robots[0]
        seq = link.command_speeds(400, -400)
        assert link.wait_acked(seq, 1.0)               # steps moved +/-: applied
        # a robot whose motors ignore the command: never shown applied, re-sent
        real = rb._set_speeds
        rb._set_speeds = lambda l, r: real(400, -400)
        seq = link.command_speeds(-300, 300)
        assert not link.wait_acked(seq, 1.0)
        h = link.health()
        assert h["resent"] >= 2 and h["state"] == "connected"
        rb._set_speeds = real
        assert link.wait_acked(seq, 1.0)               # the re-sent command lands now
    finally:
        close_rig(loop, servers, group)


def test_lost_when_no_packet_for_the_configured_time(no_leaks):
    loop, robots, servers, group = wifi_rig(0.02, timeout_s=0.3)
    try:
        assert group.wait_connected(3.0)
        link, rb = group["w0"], robots[0]
        time.sleep(0.2)
        assert link.health()["state_age_s"] < 0.1
        rb.wifi_packets = lambda: []                   # the robot goes silent (connection stays up)
        t0 = time.monotonic()
        while link.state != "lost" and time.monotonic() - t0 < 2:
            time.sleep(0.005)
        took = time.monotonic() - t0
        assert link.state == "lost" and 0.25 <= took <= 0.45, took
        assert link.command_speeds(100, 100) == 0
        del rb.wifi_packets
        assert link.wait_connected(3.0)
        assert link.health()["reconnects"] == 1
    finally:
        close_rig(loop, servers, group)


def test_realistic_wifi_radio_with_stalls_keeps_the_link(no_leaks):
    loop, robots, servers, group = wifi_rig(0.0, n=3, radio=radio_for("realistic", "epuck2-wifi", 5))
    try:
        assert group.wait_connected(3.0)
        assert drive(group, 5.0) == 0
        for h in group.health().values():
            assert h["timeouts"] == h["reconnects"] == 0 and h["state"] == "connected"
    finally:
        close_rig(loop, servers, group)


# -------------------------------------------------------------- Bluetooth
@pytest.mark.parametrize("protocol,firmware", [("epuck1-text", "epuck1"), ("epuck1-binary", "epuck1"),
                                               ("epuck2", "epuck2")])
def test_bluetooth_defaults_survive_a_slow_radio(no_leaks, protocol, firmware):
    """Round trips of 30-70 ms with stalls: the old fixed 50 ms timeout lost
    the link; the per-protocol default (0.5 s) does not."""
    loop = ServerLoop()
    rb = VirtualEpuck(IdealWheels(), protocol=firmware, radio=radio_for("realistic", protocol, 2))
    srv = serve_pty(rb, loop)
    link = open_link(srv.path, protocol, "b0")
    try:
        assert link.timeout_s == LINK_DEFAULTS[protocol]["timeout_s"] == 0.5
        assert link.wait_connected(3.0)
        rb.reply_delay_s = 0.06                        # a slow stretch on top of the radio's latency
        g = LinkGroup([link])
        assert drive(g, 3.0) == 0
        h = link.health()
        print(f"{protocol}: round trip median {h['latency_ms_median']:.0f} ms p99 {h['latency_ms_p99']:.0f} ms")
        assert h["timeouts"] == h["reconnects"] == 0 and h["latency_ms_median"] > 50
    finally:
        link.close()
        srv.close()
        loop.close()


# ------------------------------------------------------------ lab config
def test_link_timing_per_robot_in_the_lab_configuration():
    base = dict(name="e1", rigid_body="epuck1", port="/dev/rfcomm0", protocol="epuck2-wifi")
    r = RobotModel(**base, link={"timeout_s": 0.8, "confirm_timeout_s": 0.25})
    assert r.link_options() == {"timeout_s": 0.8, "confirm_timeout_s": 0.25}
    assert RobotModel(**base).link_options() == {}
    for bad in ({"timeout_s": 0.0}, {"timeout_s": 11}, {"keepalive_s": 0.01}, {"retries": 3}):
        with pytest.raises(ValidationError):
            RobotModel(**base, link=bad)


def test_open_robot_links_passes_each_robots_timing(no_leaks):
    from hil.links import open_robot_links
    loop = ServerLoop()
    robots = [VirtualEpuck(IdealWheels(), protocol="epuck1"), VirtualEpuck(IdealWheels(), protocol="epuck2-wifi")]
    servers = [serve_pty(robots[0], loop), serve_tcp(robots[1], loop=loop)]
    models = [RobotModel(name="a", rigid_body="a", port=servers[0].path, protocol="epuck1-text",
                         link={"timeout_s": 1.5}),
              RobotModel(name="b", rigid_body="b", port=servers[1].url, protocol="epuck2-wifi")]
    group = open_robot_links(models)
    try:
        assert group["a"].timeout_s == 1.5
        assert group["b"].timeout_s == LINK_DEFAULTS["epuck2-wifi"]["timeout_s"]
        assert group["b"].confirm_timeout_s == LINK_DEFAULTS["epuck2-wifi"]["confirm_timeout_s"]
    finally:
        group.close()
        for s in servers:
            s.close()
        loop.close()


@pytest.mark.parametrize("protocol,firmware", [("epuck1-text", "epuck1"), ("epuck1-binary", "epuck1"),
                                               ("epuck2", "epuck2")])
def test_a_slow_reply_does_not_delay_the_next_command(no_leaks, protocol, firmware):
    """Round trip 150 ms, commands every 100 ms: each command is written as
    soon as it is handed over (pipelined), none is skipped, replies are
    counted off in order (no retry, no timeout)."""
    loop = ServerLoop()
    rb = VirtualEpuck(IdealWheels(), protocol=firmware)
    srv = serve_pty(rb, loop)
    link = open_link(srv.path, protocol, "b0", keepalive_s=None)
    try:
        assert link.wait_connected(3.0)
        rb.reply_delay_s = 0.15
        t0 = time.monotonic()
        for k in range(20):
            assert link.command_speeds(100 + k, -k) > 0
            time.sleep(0.1)
        seq = link.command_speeds(500, 500)
        assert link.wait_acked(seq, 1.0)
        h = link.health()
        got = [c for t, c in rb.history if t >= t0]
        speeds = [(c.left, c.right) if isinstance(c, C.SetSpeed) else (c.actuators.left, c.actuators.right)
                  for c in got if isinstance(c, (C.SetSpeed, C.SetActuators))]
        print(f"{protocol}: handoff p99 {h['handoff_ms_p99']:.1f} ms, round trip median "
              f"{h['latency_ms_median']:.0f} ms, pipelined {h['pipelined']}")
        assert speeds == [(100 + k, -k) for k in range(20)] + [(500, 500)]
        assert h["handoff_ms_p99"] < 30 and h["pipelined"] >= 10
        assert h["timeouts"] == h["retries"] == 0 and rb.speeds == (500, 500)
    finally:
        link.close()
        srv.close()
        loop.close()


def test_twin_world_names_each_robots_protocol_and_radio(no_leaks):
    from sim_fallback.lab_sim import LabSim, default_world
    w = default_world(3, 5999)
    w["robots"][0]["protocol"] = "epuck2-wifi"
    w["robots"][1].update(protocol="epuck2-wifi", radio="ideal")
    w["robots"][2]["protocol"] = "epuck1-text"
    w["wifi_port"] = 0
    sim = LabSim(w)            # the lab twin: realistic unless the world says otherwise
    try:
        sim.start()
        assert [sim.robots[n].radio.name for n in ("e1", "e2", "e3")] == ["realistic", "ideal", "realistic"]
        assert sim.ports["e1"].startswith("socket://127.0.0.10:") and sim.ports["e2"].startswith("socket://127.0.0.11:")
        assert sim.ports["e3"].startswith("/dev/")
        assert sim.robots["e1"].radio.wifi_period_s == 0.02 and sim.robots["e3"].radio.fragment_bytes
    finally:
        sim.close()
    w["robots"][0]["radio"] = "perfect"
    with pytest.raises(ValueError, match="radio"):
        LabSim(w)
