"""Robot I/O through e-puck links: the trial runner's wheel commands cross a
link as the bytes an e-puck's firmware reads.

* :class:`LinkIO` wraps a :class:`~hil.epuck_link.LinkGroup` for the runner
  (robot i = the i-th name).  In ``lockstep`` (simulated clock) every tick
  waits until each link has acknowledged its command, so the plant only steps
  once every virtual robot has applied it: the same results as the direct
  path, whichever transport carries the bytes.  On wall time the commands
  are handed to the link workers and the loop never blocks.
* :func:`open_fallback_links` puts a virtual e-puck on each plant robot and
  reaches it over ``loopback`` (in-process, both codecs), a ``pty`` (opened
  exactly as ``/dev/rfcomm0`` would be) or ``tcp`` on 127.0.0.1.
"""
from __future__ import annotations

import numpy as np

import enum

from .epuck_link import LinkGroup, open_link, open_loopback_link
from .link_dialects import EpuckProtocol
from .link_state import ConfirmMode
from .limits import robot_names
from .link_transport import LOOPBACK_URL


class FallbackLink(str, enum.Enum):
    """How a fallback trial reaches its virtual e-pucks."""
    LOOPBACK = LOOPBACK_URL      # in-process, both codecs
    PTY = "pty"                  # a pty, opened as /dev/rfcomm0 would be
    TCP = "tcp"                  # socket:// on 127.0.0.1


# protocol -> the virtual robot's firmware flavour
LINKS = tuple(k.value for k in FallbackLink)


class LinkIO:
    def __init__(self, group: LinkGroup, names: list[str], lockstep: bool,
                 ack_timeout_s: float = 1.0, servers=(), robots=()):
        self.group, self.names, self.lockstep = group, list(names), lockstep
        self.ack_timeout_s = ack_timeout_s
        self.servers = list(servers)
        self.robots = list(robots)          # virtual robots (fallback only)
        self._closed = False

    def command(self, steps: np.ndarray) -> None:
        # values go to the links' choke point as they are (no int() here: a
        # conversion before the check could hide a NaN or wrap a huge value)
        cmds = {nm: (l, r) for nm, (l, r) in zip(self.names, np.asarray(steps).tolist())}
        self.group.send_all(cmds, wait=self.lockstep, timeout_s=self.ack_timeout_s if self.lockstep else None)

    def stop_all(self) -> None:
        self.group.stop_all(wait_ack=True, timeout_s=0.5)

    def estop(self) -> None:
        self.group.estop()

    def lost(self) -> np.ndarray:
        lost = set(self.group.lost())
        return np.array([nm in lost for nm in self.names], bool)

    def health(self) -> dict:
        return self.group.health()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.group.close()          # sends stop to every robot first
        finally:
            for s in self.servers:
                s.close()


def open_fallback_links(plant, link: str, protocol: str, lockstep: bool = True,
                        names: list[str] | None = None, timeout_s: float | None = None) -> LinkIO:
    """Virtual e-pucks on the plant's robots, reached through real links."""
    from sim_fallback.server_loop import ServerLoop
    from sim_fallback.virtual_epuck import VirtualEpuck, serve_pty, serve_tcp
    from sim_fallback.world_settings import FIRMWARE

    if link not in LINKS:
        raise ValueError(f"link must be one of {LINKS}, got {link!r}")
    if protocol not in FIRMWARE:
        raise ValueError(f"protocol must be one of {sorted(FIRMWARE)}, got {protocol!r}")
    link, protocol = FallbackLink(link), EpuckProtocol(protocol)
    if protocol is EpuckProtocol.EPUCK2_WIFI and link is FallbackLink.PTY:
        raise ValueError("epuck2-wifi is a TCP protocol: use --link tcp or loopback")
    names = names or robot_names(plant.n)
    # Lockstep trials do not need wall-clock keep-alive polls (they would add
    # entries to the robots' command history at wall-clock times).
    # (nor the deadman: simulated time may pause between ticks).
    opts = {"keepalive_s": None, "command_ttl_s": None, "confirm": ConfirmMode.PACKET} if lockstep else {}
    if timeout_s is None and lockstep:
        # In simulated time a slow answer must not become a lost robot (it
        # would change the results): wait up to 1 s for each acknowledgement.
        timeout_s = 1.0
    if timeout_s is not None:
        opts["timeout_s"] = timeout_s
    robots, links, servers = [], [], []
    loop = ServerLoop() if link is not FallbackLink.LOOPBACK else None
    if loop is not None:
        servers.append(loop)
    try:
        for i, nm in enumerate(names):
            # Fallback trials give the same results whichever link carries the
            # bytes: exact wheel speeds (no e-puck1 quantisation), and in
            # lockstep one WiFi packet per request (a wall-clock stream cannot
            # be in step with a simulated plant).  The lab twin has both.
            robot = VirtualEpuck(plant.wheel_port(i), protocol=FIRMWARE[protocol], name=nm,
                                 motor_quantisation=False, wifi_stream=not lockstep)
            robots.append(robot)
            if link is FallbackLink.LOOPBACK:
                # in simulated time the exchange runs in the loop's thread
                links.append(open_loopback_link(robot, protocol, nm, inline=lockstep, **opts))
            elif link is FallbackLink.PTY:
                srv = serve_pty(robot, loop)
                servers.insert(0, srv)
                links.append(open_link(srv.path, protocol, nm, **opts))
            else:
                srv = serve_tcp(robot, loop=loop)
                servers.insert(0, srv)
                links.append(open_link(srv.url, protocol, nm, **opts))
        group = LinkGroup(links)
        if not group.wait_connected(5.0):
            raise ConnectionError(f"virtual robots did not connect over {link}: {group.states()}")
    except BaseException:
        for ln in links:
            ln.close()
        for s in servers:
            s.close()
        raise
    return LinkIO(group, names, lockstep, ack_timeout_s=2 * (timeout_s or 0.05) + 0.5,
                  servers=servers, robots=robots)
