"""udp-json pose port bound and checked (issue 21 item 4), through the real
server and the lab twin: an exclusive bind nobody else can share, senders off
the allow-list refused, a second sender detected, refused and reported, and a
warning when the stream is unsigned."""
from __future__ import annotations

import json
import socket
import threading
import time

import pytest

from test_server_util import Server, health_message, lab_twin, trial_state, wait_for

GOAL = [0.65, 0.0]


def _bind_attempts(port: int) -> list[str]:
    """Ways another local process could try to take the pose port; what succeeded."""
    took = []
    for host, opt in (("127.0.0.1", socket.SO_REUSEADDR), ("127.0.0.1", getattr(socket, "SO_REUSEPORT", None)),
                      ("0.0.0.0", socket.SO_REUSEADDR), ("127.0.0.1", None)):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if opt is not None:
                s.setsockopt(socket.SOL_SOCKET, opt, 1)
            s.bind((host, port))
            took.append(f"{host} opt={opt}")
        except OSError:
            pass
        finally:
            s.close()
    return took


class SecondSender(threading.Thread):
    """Another twin's poses: the object at the goal."""

    def __init__(self, port: int, bodies: dict, src=("127.0.0.1", 0), rate_hz=60.0):
        super().__init__(daemon=True)
        self.port, self.bodies, self.rate_hz = port, bodies, rate_hz
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(src)
        self.stop_ev, self.sent = threading.Event(), 0

    def run(self):
        k = 0
        while not self.stop_ev.is_set():
            d = {"t": 1e6 + k / self.rate_hz, "frame": 10_000_000 + k, "bodies": self.bodies}
            try:
                self.sock.sendto(json.dumps(d).encode(), ("127.0.0.1", self.port))
                self.sent += 1
            except OSError:
                pass
            k += 1
            self.stop_ev.wait(1.0 / self.rate_hz)

    def close(self):
        self.stop_ev.set()
        self.join(2)
        self.sock.close()


def test_pose_port_is_exclusive_and_a_second_sender_is_refused_and_reported(tmp_path):
    """Old code: SO_REUSEADDR let another process bind the pose port; a second
    sender's poses mixed into the trial (here: its object at the goal), with no
    word of it; no warning for the unsigned stream."""
    with lab_twin(3) as (sim, cfg):
        port = cfg["pose_source"]["port"]
        with Server(tmp_path / "data", cfg) as srv, srv.client() as c:
            tid = c.post("/trials", json={"mode": "hardware", "goal": GOAL, "max_time_s": 120,
                                          "start": True}).json()["id"]
            wait_for(lambda: trial_state(c, tid)["state"] == "running", 30, what="trial running")
            assert _bind_attempts(port) == []            # nobody else can take the port
            fake = {name: [0.0, 0.5, 0.0] for name in sim.natnet_ids()}
            fake[sim.object_tracking] = [GOAL[0], GOAL[1], 0.0]
            second = SecondSender(port, fake)
            second.start()
            try:
                time.sleep(4.0)
                st = trial_state(c, tid)
            finally:
                second.close()
            assert second.sent > 100
            assert st["state"] == "running", (st["state"], st.get("summary"))   # not "delivered" by it
            ps = st["pose_source"]
            assert ps["other_sender_datagrams"] >= second.sent - 10 and ps["signed"] is False, ps
            events = [e["text"] for e in c.get(f"/trials/{tid}/events").json()]
            assert any("second sender" in e for e in events), events
            assert any("unsigned" in e for e in events), events
            health = health_message(srv)["pose_source"]       # the status page's health panel
            assert health["other_sender_datagrams"] >= ps["other_sender_datagrams"], health
            c.post(f"/trials/{tid}/stop")


def test_second_bind_fails_in_process():
    from hil.sources.udp_json import UdpJsonSource
    src = UdpJsonSource("127.0.0.1", 0)
    try:
        port = src.sock.getsockname()[1]
        assert _bind_attempts(port) == []
        with pytest.raises(OSError, match="cannot bind"):
            UdpJsonSource("127.0.0.1", port)
        assert any("unsigned" in a for a in src.alerts)
    finally:
        src.close()
    with pytest.raises(ValueError, match="every interface"):
        UdpJsonSource("0.0.0.0", 0)


def _other_address() -> str | None:
    """A non-loopback address of this machine (datagrams between two local
    addresses never leave it), or None."""
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("192.0.2.1", 9))          # TEST-NET-1: nothing is sent
            a = s.getsockname()[0]
        return None if a.startswith("127.") else a
    except OSError:
        return None


@pytest.mark.skipif(_other_address() is None, reason="no non-loopback address on this machine")
def test_senders_off_the_allow_list_are_refused():
    from hil.sources.udp_json import UdpJsonSource
    addr = _other_address()
    src = UdpJsonSource(addr, 0, timeout_s=0.05, allowed_hosts=[addr])       # the lab names its own address
    port = src.sock.getsockname()[1]
    frames = []
    t = threading.Thread(target=lambda: frames.extend(src), daemon=True)
    t.start()
    try:
        src.allowed_hosts = ()            # now only loopback may send: addr's datagrams are refused
        src._allowed_cache.clear()
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((addr, 0))
        for k in range(50):
            s.sendto(json.dumps({"t": k, "bodies": {"a": [0, 0, 0]}}).encode(), (addr, port))
        s.close()
        wait_for(lambda: src.refused_datagrams >= 50, 5, what="refused datagrams")
        assert frames == [] and any("allow-list" in a for a in src.alerts)
    finally:
        src.close()
        t.join(2)
