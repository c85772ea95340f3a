"""NatNet bound and checked (issue 21 item 2), through the real server and the
lab twin's NatNet server: every socket of the source on the configured
interface only, never 0.0.0.0; frames from any other sender (127.0.0.2 is
another host on loopback's 127.0.0.0/8; a network namespace when available)
are counted, reported and never used."""
from __future__ import annotations

import os
import shutil
import socket
import subprocess
import threading
import time
import uuid

import pytest

from test_server_util import Server, free_port, health_message, lab_world, trial_state, wait_for

GOAL = [0.65, 0.0]


def _udp_sockets_of(pid: int) -> list[tuple[str, int]]:
    """Local (address, port) of every UDP socket process ``pid`` holds (from /proc)."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    out = []
    with open(f"/proc/{pid}/net/udp") as f:
        for line in f.readlines()[1:]:
            parts = line.split()
            if parts[9] in inodes:
                hexip, hexport = parts[1].split(":")
                ip = socket.inet_ntoa(bytes.fromhex(hexip)[::-1])
                out.append((ip, int(hexport, 16)))
    return out


class Spoofer(threading.Thread):
    """Sends NatNet frames from ``src`` that put the object at the goal."""

    def __init__(self, sim, target, src=("127.0.0.2", 0), rate_hz=200.0, netns: str | None = None):
        super().__init__(daemon=True)
        from sim_fallback.natnet_server import encode_frame, floor_bodies_to_natnet
        self.sim, self.target, self.rate_hz = sim, target, rate_hz
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(src)
        self.stop_ev = threading.Event()
        self.sent = 0
        self._enc, self._bodies = encode_frame, floor_bodies_to_natnet

    def packet(self, k: int) -> bytes:
        poses = dict(self.sim._floor_poses())
        poses[self.sim.object_tracking] = (GOAL[0], GOAL[1], 0.0)
        ns = time.monotonic_ns()
        return self._enc((3, 1), 10_000_000 + k, self._bodies(poses, self.sim.natnet_ids()), k / 120.0,
                         (ns, ns, ns))

    def run(self):
        k = 0
        while not self.stop_ev.is_set():
            try:
                self.sock.sendto(self.packet(k), self.target)
                self.sent += 1
            except OSError:
                pass
            k += 1
            self.stop_ev.wait(1.0 / self.rate_hz)

    def close(self):
        self.stop_ev.set()
        self.join(2)
        self.sock.close()


@pytest.fixture
def natnet_lab():
    from sim_fallback.lab_sim import LabSim
    sim = LabSim(lab_world(3, free_port(socket.SOCK_DGRAM)), pose_source="natnet").start()
    try:
        yield sim, sim.lab_config()
    finally:
        sim.close()


def _client_address(sim):
    return wait_for(lambda: next(iter(sim.natnet.clients()), None), 20, what="the server's NatNet client")


def test_spoofed_natnet_frames_are_refused_and_reported(natnet_lab, tmp_path):
    """Old code: the source listened on 0.0.0.0 and used frames from anyone; the
    spoofed object at the goal ended the trial "delivered" within seconds."""
    sim, cfg = natnet_lab
    with Server(tmp_path / "data", cfg) as srv, srv.client() as c:
        tid = c.post("/trials", json={"mode": "hardware", "goal": GOAL, "max_time_s": 120,
                                      "start": True}).json()["id"]
        wait_for(lambda: trial_state(c, tid)["state"] == "running", 30, what="trial running")
        bound = _udp_sockets_of(srv.proc.pid)
        assert bound and all(ip == "127.0.0.1" for ip, _ in bound), bound      # never 0.0.0.0
        client = _client_address(sim)
        spoofers = [Spoofer(sim, (ip, port)) for ip, port in [client] + [b for b in bound if b != client]]
        for s in spoofers:
            s.start()
        try:
            time.sleep(4.0)
            st = trial_state(c, tid)
        finally:
            for s in spoofers:
                s.close()
        assert sum(s.sent for s in spoofers) > 200
        assert st["state"] == "running", (st["state"], st.get("summary"))   # not "delivered" by the spoof
        ps = st["pose_source"]
        assert ps["packets_refused"] > 0 and ps["refused_from"] == "127.0.0.2", ps
        assert ps["frames_received"] > 100
        events = [e["text"] for e in c.get(f"/trials/{tid}/events").json()]
        assert any("refused" in e and "127.0.0.2" in e for e in events), events
        assert st["pose_source"]["bound"].startswith("127.0.0.1:")
        health = health_message(srv)["pose_source"]           # the status page's health panel
        assert health["packets_refused"] >= ps["packets_refused"] and health["refused_from"] == "127.0.0.2"
        c.post(f"/trials/{tid}/stop")


def test_source_binds_the_interface_and_checks_the_sender_in_process(natnet_lab):
    """The source alone: bound addresses, the sender check and the alert, and no
    spoofed pose ever in a frame."""
    from hil.sources.natnet_live import NatNetSource
    sim, cfg = natnet_lab
    src = NatNetSource(server_address="127.0.0.1", local_interface="127.0.0.1",
                       command_port=sim.natnet.command_port)
    got = []
    src.on_alert = got.append
    try:
        assert all(h == "127.0.0.1" for h, _ in src.bound_addresses())
        assert src.read(3.0) is not None
        sp = Spoofer(sim, src.bound_addresses()[0])
        sp.start()
        frames = []
        t_end = time.monotonic() + 1.5
        while time.monotonic() < t_end:
            f = src.read(0.5)
            if f is not None:
                frames.append(f)
        sp.close()
        assert sp.sent > 100 and src.packets_refused >= sp.sent - 5
        assert all(f.index < 10_000_000 for f in frames)           # no spoofed frame number
        assert got and "127.0.0.2" in got[0] and src.alerts == got[:len(src.alerts)]
        # another port on the server's own address is refused too (unicast: Motive's command port only)
        sp2 = Spoofer(sim, src.bound_addresses()[0], src=("127.0.0.1", 0), rate_hz=100)
        n0 = src.packets_refused
        sp2.start()
        time.sleep(0.5)
        sp2.close()
        assert src.packets_refused - n0 >= sp2.sent - 5 > 20
    finally:
        src.close()
    with pytest.raises(ValueError, match="every interface"):
        NatNetSource(server_address="127.0.0.1", local_interface="0.0.0.0",
                     command_port=sim.natnet.command_port, connect_timeout_s=0.5)


def _netns_available() -> str | None:
    if os.geteuid() != 0 or shutil.which("ip") is None:
        return "needs root and iproute2 (ip netns)"
    name = f"hilt{uuid.uuid4().hex[:6]}"
    r = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
    if r.returncode != 0:
        return f"ip netns unavailable: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return None


@pytest.mark.skipif(_netns_available() is not None, reason=str(_netns_available()))
def test_a_host_in_another_network_namespace_reaches_no_natnet_socket(natnet_lab, tmp_path):
    """A truly separate host (a network namespace over a veth pair) sends frames
    to every UDP port the server holds, at this host's veth address: nothing
    listens there (old code: the unicast data socket on 0.0.0.0 took them)."""
    sim, cfg = natnet_lab
    tag = uuid.uuid4().hex[:5]
    ns, host_if, ns_if = f"hil{tag}", f"hh{tag}", f"hn{tag}"
    sh = lambda *a: subprocess.run(a, check=True, capture_output=True)   # noqa: E731
    sh("ip", "netns", "add", ns)
    try:
        sh("ip", "link", "add", host_if, "type", "veth", "peer", "name", ns_if)
        sh("ip", "link", "set", ns_if, "netns", ns)
        sh("ip", "addr", "add", "10.213.7.1/30", "dev", host_if)
        sh("ip", "link", "set", host_if, "up")
        sh("ip", "netns", "exec", ns, "ip", "addr", "add", "10.213.7.2/30", "dev", ns_if)
        sh("ip", "netns", "exec", ns, "ip", "link", "set", ns_if, "up")
        with Server(tmp_path / "data", cfg) as srv, srv.client() as c:
            tid = c.post("/trials", json={"mode": "hardware", "goal": GOAL, "max_time_s": 120,
                                          "start": True}).json()["id"]
            wait_for(lambda: trial_state(c, tid)["state"] == "running", 30, what="trial running")
            ports = [p for _, p in _udp_sockets_of(srv.proc.pid)]
            assert ports
            sp = Spoofer(sim, ("127.0.0.1", 1))
            pkt = sp.packet(0)
            sp.sock.close()
            script = ("import socket,sys,time\n"
                      "s=socket.socket(socket.AF_INET,socket.SOCK_DGRAM)\n"
                      "pkt=bytes.fromhex(sys.argv[1]);ports=[int(p) for p in sys.argv[2].split(',')]\n"
                      "for k in range(300):\n"
                      "  for p in ports: s.sendto(pkt,('10.213.7.1',p))\n"
                      "  time.sleep(0.01)\n")
            subprocess.run(["ip", "netns", "exec", ns, "python3", "-c", script, pkt.hex(),
                            ",".join(map(str, ports))], check=True, timeout=60)
            st = trial_state(c, tid)
            assert st["state"] == "running", (st["state"], st.get("summary"))
            c.post(f"/trials/{tid}/stop")
    finally:
        subprocess.run(["ip", "link", "del", host_if], capture_output=True)
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)


@pytest.mark.parametrize("delay_s", [0.0, 0.4])
def test_frames_before_the_model_definitions_are_held_then_delivered_named(delay_s):
    """Issue 25: frames that arrived before MODELDEF were dropped (11-23 per
    connect); now they are held and delivered, named, in order."""
    from hil.sources.natnet_live import NatNetSource
    from sim_fallback.natnet_server import NatNetServer, RigidBodySample
    names = {1: "epuck1", 2: "object"}
    srv = NatNetServer(lambda: [RigidBodySample(1, (0.1, 0.05, 0.2)), RigidBodySample(2, (0.3, 0.05, 0.1))],
                       names, rate_hz=120.0, modeldef_delay_s=delay_s).start()
    src = None
    try:
        src = NatNetSource(server_address="127.0.0.1", local_interface="127.0.0.1",
                           command_port=srv.command_port, modeldef_wait_s=2.0, max_queue=8192)
        time.sleep(delay_s + 0.6)
    finally:
        srv.close()                        # the stream ends: what was received can all be read
    try:
        time.sleep(0.3)
        frames = []
        while (f := src.read(0.3)) is not None:
            frames.append(f)
        held = src.frames_before_names
    finally:
        src.close()
    if delay_s:
        assert held >= 0.5 * delay_s * 120, held               # they came before the definitions ...
    assert getattr(src, "frames_dropped_before_names", 0) == 0
    assert len(frames) == src.frames_received > 50              # ... and every one was delivered
    assert all(set(f.bodies) == {"epuck1", "object"} for f in frames)     # named, never "1" / "2"
    idx = [f.index for f in frames]
    assert idx == sorted(idx)
