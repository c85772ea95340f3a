"""Inline (lockstep) links off their happy path.

An inline link runs each command's exchange in the caller's thread; a reply
the in-process loopback already holds is judged at once (``run_inline``), and
every other course continues in the general conversation (``exchange``) from
where it stands: a reply that comes late, one that arrives in pieces, a speed
echo that proves the chain was garbled (sent again), and silence (lost).  Each
test checks the robot's side as well as the link's figures.
"""
from __future__ import annotations

import threading
import time

import pytest

from hil import epuck_codec as C
from hil.epuck_link import open_loopback_link
from sim_fallback.virtual_epuck import IdealWheels, VirtualEpuck


@pytest.fixture
def rig():
    made = []

    def make(protocol="epuck1-binary", timeout_s=0.3):
        fw = {"epuck1-text": "epuck1", "epuck1-binary": "epuck1"}.get(protocol, protocol)
        rb = VirtualEpuck(IdealWheels(), protocol=fw, name="r0", motor_quantisation=False, wifi_stream=False)
        link = open_loopback_link(rb, protocol, "r0", inline=True, timeout_s=timeout_s)
        made.append(link)
        assert link.state == "connected"
        return rb, link
    yield make
    for link in made:
        link.close()


@pytest.mark.parametrize("protocol", ["epuck1-binary", "epuck1-text", "epuck2", "epuck2-wifi"])
def test_a_reply_at_hand_acknowledges_at_once(rig, protocol):
    rb, link = rig(protocol)
    seq = link.command_speeds(120, -80)
    assert seq and link.st.acked_seq == seq          # acknowledged before command_speeds returned
    assert rb.speeds == (120, -80)
    h = link.health()
    assert h["acked"] >= 2 and h["retries"] == 0 and h["state"] == "connected"


@pytest.mark.parametrize("protocol", ["epuck1-binary", "epuck1-text"])
def test_a_late_reply_is_waited_for(rig, protocol):
    rb, link = rig(protocol)
    rb.reply_delay_s = 0.05                          # nothing to read when the write returns
    t = time.monotonic()
    seq = link.command_speeds(200, 10)
    took = time.monotonic() - t
    assert seq and link.st.acked_seq == seq and rb.speeds == (200, 10)
    assert took >= 0.05                              # it waited for the reply, in the caller's thread
    assert link.health()["latency_ms_p99"] >= 50.0
    assert link.state == "connected"


def test_a_reply_in_two_pieces_is_put_together(rig):
    rb, link = rig("epuck1-binary")
    real = rb.receive

    later: list[bytes] = []

    def halves(data):
        out = real(data)
        if len(out) == 4:                            # the speed echo: half now, half 30 ms later
            later.append(out[2:])
            return out[:2]
        return out
    rb.receive = halves
    port = link.tr

    def deliver():
        time.sleep(0.03)
        port.send_unsolicited(later.pop())
    threading.Thread(target=deliver, daemon=True).start()
    seq = link.command_speeds(-300, 300)
    assert seq and link.st.acked_seq == seq and rb.speeds == (-300, 300)
    assert link.health()["retries"] == 0 and link.state == "connected"


def test_a_garbled_echo_sends_the_chain_again(rig):
    rb, link = rig("epuck1-binary")
    real = rb.receive
    state = {"n": 0}

    def garbled(data):
        out = real(data)
        if len(out) == 4 and state["n"] == 0:        # the first echo does not match the command
            state["n"] += 1
            return C.encode_binary_replies([C.Speeds(1, 2)])
        return out
    rb.receive = garbled
    seq = link.command_speeds(333, -222)
    assert seq and link.st.acked_seq == seq
    assert rb.speeds == (333, -222)
    h = link.health()
    assert h["retries"] == 1 and h["state"] == "connected"
    sent = [c for _, c in rb.history if isinstance(c, C.SetSpeed)]
    assert sent[-2:] == [C.SetSpeed(333, -222)] * 2  # the chain went twice


def test_silence_loses_the_link_after_its_timeout(rig):
    rb, link = rig("epuck1-binary", timeout_s=0.1)
    rb.receive = lambda data: b""                    # the robot hears nothing, answers nothing
    t = time.monotonic()
    seq = link.command_speeds(50, 50)
    took = time.monotonic() - t
    assert seq and link.st.acked_seq < seq
    assert 0.1 <= took < 1.0
    assert link.state == "lost"
    assert link.health()["timeouts"] == 1
