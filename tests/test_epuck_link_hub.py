"""The shared link I/O thread (hil.link_hub, io="hub"): one thread for all
links, a port that blocks on open or stops taking bytes delays nobody, a
crashing conversation still stops its robot, and the per-link thread driver
(io="thread") still carries every safety property."""
from __future__ import annotations

import os
import threading
import time
import tty

import pytest
from test_epuck_link import arrival, is_stop, tick_until

from hil.epuck_link import EpuckLink, LinkGroup, LinkTimeout, SerialTransport, open_link
from sim_fallback.server_loop import ServerLoop
from sim_fallback.virtual_epuck import IdealWheels, VirtualEpuck, serve_pty


class Robots:
    def __init__(self, n, protocol="epuck1-text", **link_opts):
        self.loop = ServerLoop()
        self.robots = [VirtualEpuck(IdealWheels(), protocol="epuck1", name=f"r{i}") for i in range(n)]
        self.servers = [serve_pty(rb, loop=self.loop) for rb in self.robots]
        link_opts.setdefault("timeout_s", 0.05)
        self.group = LinkGroup([open_link(s.path, protocol, f"r{i}", **link_opts)
                                for i, s in enumerate(self.servers)])

    def close(self):
        self.group.close()
        for s in self.servers:
            s.close()
        self.loop.close()


@pytest.fixture
def robots(no_leaks):
    made = []

    def make(*a, **kw):
        r = Robots(*a, **kw)
        made.append(r)
        return r
    yield make
    for r in made:
        r.close()
    for r in made:
        assert all(rb.speeds == (0, 0) for rb in r.robots), "a robot was left driving"


def link_threads():
    return [t for t in threading.enumerate() if t.name.startswith("epuck-link")]


def test_twenty_links_share_one_io_thread_which_ends_with_them(robots):
    r = robots(20)
    assert r.group.wait_connected(5.0), r.group.states()
    assert {l.io for l in r.group} == {"hub"}
    assert [t.name for t in link_threads()] == ["epuck-link-hub"]
    for k in range(5):
        res = r.group.send_all({f"r{i}": (k + 1, -i) for i in range(20)}, wait=True)
        assert all(res.values()), res
        assert [rb.speeds for rb in r.robots] == [(k + 1, -i) for i in range(20)]
    r.group.close()
    deadline = time.monotonic() + 2.0
    while link_threads() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert link_threads() == []
    assert all(rb.speeds == (0, 0) for rb in r.robots)


def test_thread_io_still_one_thread_per_link(robots):
    r = robots(3, io="thread")
    assert r.group.wait_connected(3.0)
    assert len(link_threads()) == 3 and {l.io for l in r.group} == {"thread"}


@pytest.mark.parametrize("io", ["hub", "thread"])
def test_drop_reconnect_estop_and_close_on_either_driver(robots, io):
    r = robots(3, "epuck1-binary", io=io)
    g, r0 = r.group, r.robots[0]
    assert g.wait_connected(3.0)
    assert all(g.send_all({n: (200, 200) for n in g.links}, wait=True).values())
    r0.drop_link()
    assert tick_until(g, lambda: g["r0"].state == "lost", (300, 300), 1.0) is not None
    assert g.lost() == ["r0"] and r0.speeds == (200, 200)
    r0.restore_link()
    t_restore = time.monotonic()
    assert tick_until(g, lambda: g["r0"].state == "connected", (400, 400), 3.0) is not None
    after = [c for t, c in r0.history if t >= t_restore]
    assert after and is_stop(after[0]), after[:3]            # reconnection stops first
    assert all(g.send_all({n: (500, -500) for n in g.links}, wait=True).values())
    th = threading.Thread(target=g.estop)                     # e-stop from another thread
    t = time.monotonic()
    th.start()
    th.join()
    while any(rb.speeds != (0, 0) for rb in r.robots) and time.monotonic() - t < 1:
        time.sleep(0.001)
    assert time.monotonic() - t < 0.1
    assert all(l.command_speeds(300, 300) == 0 for l in g)    # latched
    g.release_estop()
    assert all(g.send_all({n: (60, 60) for n in g.links}, wait=True).values())
    g.close()
    assert set(g.states().values()) == {"closed"}
    assert all(rb.speeds == (0, 0) for rb in r.robots)


def test_a_port_that_blocks_on_open_delays_no_other_link(robots):
    """Opening /dev/rfcomm0 blocks until the Bluetooth connection is up; on the
    hub that wait runs in a helper thread, so the other links keep their timing."""
    r = robots(3)
    g = r.group
    assert g.wait_connected(3.0)
    slow_robot = VirtualEpuck(IdealWheels(), protocol="epuck1", name="slow")
    slow_srv = serve_pty(slow_robot, loop=r.loop)
    r.servers.append(slow_srv)
    opened = threading.Event()

    def slow_open():
        time.sleep(0.8)
        opened.set()
        return SerialTransport(slow_srv.path)
    slow = EpuckLink("slow", "epuck1-text", slow_open, io="hub", timeout_s=0.05)
    try:
        worst = 0.0
        for k in range(5):
            t = time.monotonic()
            g.send_all({f"r{i}": (k + 10, i) for i in range(3)})
            for i, rb in enumerate(r.robots):
                deadline = t + 0.5
                while arrival(rb, t, (k + 10, i)) is None and time.monotonic() < deadline:
                    time.sleep(0.001)
                worst = max(worst, arrival(rb, t, (k + 10, i)) - t)
            time.sleep(0.05)
        assert not opened.is_set()                  # all of that happened while it was opening
        assert worst < 0.1, worst                   # blocking would cost 800 ms
        assert slow.wait_connected(3.0)
        seq = slow.command_speeds(7, 7)
        assert seq and slow.wait_acked(seq, 1.0)
        assert slow_robot.speeds == (7, 7)
    finally:
        slow.close()
    assert slow_robot.speeds == (0, 0) and slow.state == "closed"


def test_buffered_write_never_waits_and_times_out_when_nobody_reads(no_leaks):
    """io="hub" writes: what the OS does not take is kept (the caller never
    waits); bytes older than the write timeout are a transport error."""
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        tr = SerialTransport(os.ttyname(slave), write_timeout_s=0.1)
        tr.buffer_writes = True
        try:
            big = b"x" * 200_000                     # far more than a pty buffers
            t = time.monotonic()
            tr.write(big)
            assert time.monotonic() - t < 0.05
            assert tr.out_deadline() is not None      # something is kept back
            got = bytearray()
            os.set_blocking(master, False)
            deadline = time.monotonic() + 5.0
            while (tr.out_deadline() is not None or len(got) < len(big)) and time.monotonic() < deadline:
                try:
                    got += os.read(master, 65536)
                except BlockingIOError:
                    pass
                tr.flush()
            assert bytes(got) == big and tr.out_deadline() is None
            tr.write(big)                             # now nobody reads
            time.sleep(0.15)
            with pytest.raises(LinkTimeout, match="timed out"):
                tr.flush()
        finally:
            tr.close()
    finally:
        os.close(master)
        os.close(slave)


def test_a_crashing_conversation_stops_its_robot_and_spares_the_others(robots, capsys):
    r = robots(3)
    g = r.group
    assert g.wait_connected(3.0)
    assert all(g.send_all({n: (100, 100) for n in g.links}, wait=True).values())
    bad = g["r0"]

    def broken(left, right):
        raise RuntimeError("a bug in the dialect")
    bad.dialect.drive = broken
    g.send_all({n: (150, 150) for n in g.links})
    deadline = time.monotonic() + 2.0
    while bad.state != "closed" and time.monotonic() < deadline:
        time.sleep(0.01)
    assert bad.state == "closed" and "worker crashed" in bad.health()["last_error"]
    assert r.robots[0].speeds == (0, 0)                      # stopped on the way out
    assert g.lost() == ["r0"]
    assert g.send_all({"r1": (33, 3), "r2": (33, 4)}, wait=True) == {"r1": True, "r2": True}
    assert r.robots[1].speeds == (33, 3) and r.robots[2].speeds == (33, 4)
    assert "a bug in the dialect" in capsys.readouterr().err


def test_no_wake_up_is_lost_when_wakes_race_the_hub(no_leaks):
    """Two threads wake two untimed conversations as fast as the hub serves
    them, with the GIL switching every microsecond so a wake lands anywhere in
    the hub's loop.  Every wake is served at once and none waits for the
    hub's safety cap (``lost_wakes``).  Before the fix the hub cleared its
    'signalled' flag before draining the wake pipe: a wake drained there left
    the flag set, later wakes were skipped, and a hub with only untimed waits
    (robots idle, a close pending) slept for ever: in CI every later link
    test then failed on the stuck hub thread."""
    import sys

    from hil.link_hub import IDLE, LinkHub, LinkTask

    served = [0, 0]
    stop = threading.Event()

    def conversation(i):
        while not stop.is_set():
            yield (IDLE, None)
            served[i] += 1

    tasks = [LinkHub.start(LinkTask(conversation(i), lambda: None, lambda err: None)) for i in range(2)]
    hub = tasks[0].hub
    slow = []

    def waker(i, n=15000):
        for k in range(n):
            before = served[i]
            tasks[i].wake()
            t0 = time.monotonic()
            while served[i] == before:
                if time.monotonic() - t0 > 1.0:
                    slow.append((i, k))
                    break
                time.sleep(0)

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        threads = [threading.Thread(target=waker, args=(i,)) for i in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        sys.setswitchinterval(old)
        stop.set()
        for t in tasks:
            t.wake()
    assert hub.lost_wakes == 0 and not slow, (hub.lost_wakes, slow[:5])
    assert min(served) >= 15000
