"""The one choke point before a wheel command is encoded (DESIGN.md decision 9):
finite, in range, an integer conversion that cannot wrap; on every protocol and
transport (e-puck1 text / binary, e-puck2 BT / WiFi, in-process loopback, ptys),
the direct plant path, and the wheel mapping in front of them."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from hil import epuck_codec as C
from hil.epuck_link import LinkGroup, open_link, open_loopback_link
from hil.model import EPUCK1
from hil.wheel_mapping import holonomic_to_steps
from sim_fallback.server_loop import ServerLoop
from sim_fallback.virtual_epuck import IdealWheels, VirtualEpuck, serve_pty, serve_tcp

FIRMWARE = {"epuck1-text": "epuck1", "epuck1-binary": "epuck1", "epuck2": "epuck2",
            "epuck2-wifi": "epuck2-wifi"}
INT64_MIN = np.iinfo(np.int64).min
# what np.rint(nan).astype(int) produced on the old path, and friends
BAD = [float("nan"), float("inf"), float("-inf"), 1e308, -1e308, np.float64("nan"),
       np.int64(INT64_MIN), np.int64(np.iinfo(np.int64).max), 1101, -1101, 2 ** 63, 1100.6]

numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-2000, 2000),
    st.integers(-2 ** 70, 2 ** 70),
    st.integers(-1200, 1200),
    st.floats(width=32).map(np.float32),
    st.integers(np.iinfo(np.int64).min, np.iinfo(np.int64).max).map(np.int64),
)


@settings(max_examples=500, deadline=None, derandomize=True)
@given(numbers, numbers, st.sampled_from([1000, 1100]))
def test_choke_point_returns_checked_ints_or_refuses(left, right, limit):
    try:
        out = C.check_wheel_steps(left, right, limit)
    except C.UnsafeWheelCommand:
        vals = [float(left), float(right)]
        assert any(not math.isfinite(v) or abs(v) > limit for v in vals) or \
            any(abs(round(v)) > limit for v in vals if math.isfinite(v))
        return
    for got, v in zip(out, (left, right)):
        assert type(got) is int and -limit <= got <= limit
        assert abs(got - float(v)) <= 0.5         # rounding, never a wrap or a clamp
    # what passes the check encodes on every wire
    C.encode_text_command(C.SetSpeed(*out))
    C.encode_binary_chain([C.SetSpeed(*out), C.GetSpeed()])
    C.encode_wifi_request(C.WifiRequest(C.WIFI_REQ_SENSORS, C.Actuators(left=out[0], right=out[1])))


@pytest.mark.parametrize("v", BAD, ids=repr)
def test_choke_point_refuses_every_dangerous_value(v):
    with pytest.raises(C.UnsafeWheelCommand):
        C.check_wheel_steps(v, 0, 1000)
    with pytest.raises(C.UnsafeWheelCommand):
        C.check_wheel_steps(0, v, 1000)


@pytest.mark.parametrize("v", [True, "100", None, 1j])
def test_choke_point_refuses_non_numbers(v):
    with pytest.raises(TypeError):
        C.check_wheel_steps(v, 0, 1000)


def _drives(robot):
    out = []
    for _, c in list(robot.history):
        if isinstance(c, C.SetSpeed):
            out.append((c.left, c.right))
        elif isinstance(c, (C.SetActuators, C.WifiRequest)):
            out.append((c.actuators.left, c.actuators.right))
    return [d for d in out if d != (0, 0)]


@pytest.mark.parametrize("protocol,transport", [
    ("epuck1-text", "loopback"), ("epuck1-binary", "loopback"), ("epuck2", "loopback"),
    ("epuck2-wifi", "loopback"), ("epuck1-text", "pty"), ("epuck1-binary", "pty"), ("epuck2", "pty"),
    ("epuck2-wifi", "tcp")])
def test_links_refuse_and_never_encode_a_bad_command(no_leaks, protocol, transport):
    loop = ServerLoop() if transport != "loopback" else None
    robots = [VirtualEpuck(IdealWheels(), protocol=FIRMWARE[protocol], name=f"r{i}") for i in range(2)]
    servers, links = [], []
    try:
        for i, rb in enumerate(robots):
            if transport == "loopback":
                links.append(open_loopback_link(rb, protocol, f"r{i}", timeout_s=0.05,
                                                inline=i == 0))
            elif transport == "pty":
                srv = serve_pty(rb, loop=loop)
                servers.append(srv)
                links.append(open_link(srv.path, protocol, f"r{i}", timeout_s=0.05))
            else:
                # 50 ms loss threshold: the firmware's Nagle (no TCP_NODELAY) against the
                # PC's delayed ACKs spaces packets up to ~40 ms, so these rigs keep NODELAY
                srv = serve_tcp(rb, loop=loop, nodelay=True)
                servers.append(srv)
                links.append(open_link(srv.url, protocol, f"r{i}", timeout_s=0.05))
        group = LinkGroup(links)
        assert group.wait_connected(3.0), group.states()
        for v in BAD:
            with pytest.raises(C.UnsafeWheelCommand):
                links[0].command_speeds(v, 0)
            # a group command with one bad value sends nothing to anyone
            with pytest.raises(C.UnsafeWheelCommand, match="robot r1"):
                group.send_all({"r0": (100, 100), "r1": (v, 0)}, wait=True, timeout_s=0.5)
        # and np.rint(nan).astype(int) (what the mapping used to hand over)
        with np.errstate(invalid="ignore"):
            wrapped = tuple(np.rint(np.array([np.nan, 0.0])).astype(int))
        with pytest.raises(C.UnsafeWheelCommand):
            group.send_all({"r0": wrapped, "r1": (0, 0)})
        group.stop_all(timeout_s=0.5)
        assert all(_drives(rb) == [] for rb in robots), [_drives(rb) for rb in robots]
        # a good command still goes through
        assert group.send_all({"r0": (120, -120), "r1": (0, 0)}, wait=True, timeout_s=1.0) == \
            {"r0": True, "r1": True}
        assert robots[0].speeds == (120, -120)
        group.close()
    finally:
        for ln in links:
            ln.close()
        for s in servers:
            s.close()
        if loop:
            loop.close()
    assert all(rb.speeds == (0, 0) for rb in robots)


def test_link_io_hands_raw_values_to_the_choke_point():
    """LinkIO (the trial loop's I/O) used to int() each value first."""
    from hil.fallback import build_plant
    from hil.link_io import open_fallback_links
    from hil.scenarios import get_scenario
    scn = get_scenario("real-robot")
    plant = build_plant(scn, 0)
    io = open_fallback_links(plant, "loopback", "epuck1-binary", lockstep=True)
    try:
        steps = np.zeros((plant.n, 2))
        steps[0] = (np.nan, 0)
        with pytest.raises(C.UnsafeWheelCommand):
            io.command(steps)
        steps[0] = (INT64_MIN, 0)
        with pytest.raises(C.UnsafeWheelCommand):
            io.command(steps.astype(np.int64))
        assert all(_drives(rb) == [] for rb in io.robots)
        assert not np.any(plant._commands)
    finally:
        io.close()


def test_direct_plant_path_uses_the_same_check():
    from hil.fallback import DirectPlantIO, build_plant
    from hil.scenarios import get_scenario
    plant = build_plant(get_scenario("real-robot"), 0)
    io = DirectPlantIO(plant)
    steps = np.zeros((plant.n, 2), np.int64)
    steps[1] = (INT64_MIN, 0)
    with pytest.raises(C.UnsafeWheelCommand):
        io.command(steps)
    assert not np.any(plant._commands)


@pytest.mark.parametrize("mapping", ["sim", "epuck"])
def test_wheel_mapping_never_casts_a_non_finite_speed(mapping):
    v = np.array([[0.05, 0.0], [np.nan, 0.0]])
    with pytest.raises(ValueError, match=r"robots \[1\]"):
        holonomic_to_steps(v, np.zeros(2), EPUCK1, mapping, 0.06)
    with pytest.raises(ValueError, match=r"robots \[0\]"):
        holonomic_to_steps(np.array([[0.05, 0.0]]), np.array([np.nan]), EPUCK1, mapping, 0.06)
    # infinite or huge saturates at the firmware limit (a bounded vmax is the request's job)
    for big in (np.inf, 1e300):
        steps = holonomic_to_steps(np.array([[big, 0.0]]), np.zeros(1), EPUCK1, mapping, 0.06)
        assert np.all(np.abs(steps) <= EPUCK1.max_steps_per_s)
