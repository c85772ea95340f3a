"""The configured robots' links, held by the server (issue 21: links opened once).

The server opens one link per configured robot when it starts (standby) and
keeps it: the e-stop, a ping, the health panel, a calibration job and a
hardware trial all use these very links; nothing opens a robot's port per
request.  A user of the links takes a *lease* (:meth:`HeldLinks.lease`): a
:class:`~hil.epuck_link.LinkGroup` of the held links whose ``close()`` stops
its robots and leaves the links open.

An e-stop (:meth:`HeldLinks.estop`) latches a stop on every held link and
returns at once: each link's worker sends it (latest wins), so any number of
concurrent e-stops is one stop sweep, with no thread and no port opened per
request.  The latch holds until the next lease releases it.

:func:`hil.links.open_robot_links` hands out a lease when the process holds
the robots' links (:func:`held`), so the calibration rigs and the campaign
rigs that run inside the server use them too.
"""
from __future__ import annotations

import threading
import time
import weakref

from .epuck_link import LinkGroup
from .link_hub import deferred_wakes
from .link_state import LinkStatus

__all__ = ["HeldLinks", "Lease", "held", "hold", "ping_link"]

_HELD: "HeldLinks | None" = None


def held() -> "HeldLinks | None":
    """The process's held links (the server's), or None."""
    return _HELD


def hold(links: "HeldLinks | None") -> None:
    global _HELD
    _HELD = links


class Lease(LinkGroup):
    """Some held links, for one user: ``close()`` stops the robots, keeps the links."""

    def __init__(self, links, owner: "HeldLinks"):
        super().__init__(links)
        self._owner = owner

    def close(self, timeout_s: float = 2.0) -> None:
        if self._closing:
            return
        self._closing = True
        try:
            self.stop_all(wait_ack=True, timeout_s=min(0.5, timeout_s))
        finally:
            self._owner._returned(self)


class HeldLinks:
    """One link per configured robot, opened once (see module doc)."""

    def __init__(self, get_config):
        self.get_config = get_config
        self._lock = threading.RLock()
        self._cfg = None
        self.group: LinkGroup | None = None
        self.error: str | None = None
        self.leases: set = set()
        self.estops = 0                 # e-stops latched (figures)
        self._sweep: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()   # link -> its e-stop's stop seq

    # --------------------------------------------------------- lifecycle
    def open(self) -> LinkGroup | None:
        """The held links of the lab in use (opened, or reopened after a configuration change)."""
        with self._lock:
            cfg = self.get_config()
            if self.group is not None and cfg is self._cfg:
                return self.group
            if self.group is not None and self._cfg is not None and self._same_robots(cfg):
                self._cfg = cfg
                return self.group
            self._close()
            from .epuck_link import open_link
            links, errs = [], []
            for r in cfg.robots:
                try:
                    links.append(open_link(r.port, r.protocol, r.name, require_exists=False,
                                           **r.link_options()))
                except Exception as e:
                    errs.append(f"{r.name}: {type(e).__name__}: {e}")
            self._cfg, self.error = cfg, "; ".join(errs) or None
            self.group = LinkGroup(links) if links else None
            return self.group

    def _same_robots(self, cfg) -> bool:
        key = lambda c: [(r.name, r.port, r.protocol, r.link_options()) for r in c.robots]   # noqa: E731
        return key(cfg) == key(self._cfg)

    def _close(self) -> None:
        g, self.group, self._cfg = self.group, None, None
        if g is not None:
            g.close(timeout_s=2.0)      # stop to every robot, then close

    def close(self) -> None:
        with self._lock:
            self._close()

    # --------------------------------------------------------------- use
    def holds(self, robots) -> bool:
        """Whether every robot of ``robots`` (RobotModels) has a held link on its port."""
        g = self.group
        return g is not None and all(r.name in g.links and g.links[r.name].url == r.port for r in robots)

    def lease(self, names, connect_timeout_s: float = 5.0) -> Lease:
        """The held links of ``names``, e-stop latch released, once connected
        (ConnectionError when one does not connect in time)."""
        g = self.open()
        missing = [n for n in names if g is None or n not in g.links]
        if missing:
            raise ConnectionError(f"no held link for {', '.join(missing)}: {self.error or 'not configured'}")
        lease = Lease([g[n] for n in names], self)
        lease.release_estop()
        if not lease.wait_connected(connect_timeout_s):
            lease._closing = True
            self._returned(lease)
            raise ConnectionError("robots did not connect: " + ", ".join(
                f"{n} {s}" for n, s in lease.states().items() if s != "connected"))
        with self._lock:
            self.leases.add(lease)
        return lease

    def _returned(self, lease: Lease) -> None:
        with self._lock:
            self.leases.discard(lease)

    def estop(self) -> list[str]:
        """Latched stop on every held link, at once (no thread, no port opened); the robots it hit.

        Concurrent e-stops are one stop sweep: a link whose stop from an earlier
        e-stop is still on its way (:meth:`_stop_on_its_way`) is left to it:
        nothing but stops can be handed to a latched link, so that stop is the
        robot's last command, and a link that fails sends a stop first when it
        reconnects.  Every other link gets a new latched stop."""
        g = self.group
        if g is None:
            return []
        todo = [link for link in g if not self._stop_on_its_way(link)]
        if todo:
            with deferred_wakes():                 # one wake-up of the link hub for the sweep
                for link in todo:
                    self._sweep[link] = link.estop()     # its stop's number (0: not handed over)
        self.estops += 1
        return list(g.links)

    def _stop_on_its_way(self, link) -> bool:
        """Whether the stop of an earlier e-stop is still on its way on ``link``:
        latched since (only stops are handed over while latched), connected, that
        stop neither acknowledged nor failed (lost or reconnected)."""
        seq = self._sweep.get(link, 0)
        st = getattr(link, "st", None)
        if not seq or st is None:
            return False
        with st.cv:
            return (st.estopped and st.status == LinkStatus.CONNECTED
                    and max(st.acked_seq, st.failed_seq) < seq)

    def stop_all(self, timeout_s: float = 2.0) -> dict[str, bool]:
        """Stop every held robot and wait for the acknowledgements: {name: acknowledged}."""
        g = self.open()
        if g is None:
            return {}
        g.wait_connected(timeout_s)
        return g.stop_all(wait_ack=True, timeout_s=0.5)

    def link_health(self, name: str) -> dict | None:
        g = self.group
        if g is None or name not in g.links:
            return None
        return g[name].health()

    def ping(self, name: str, timeout_s: float = 2.0) -> dict:
        """A stop and a battery poll on the robot's held link: its health."""
        g = self.open()
        if g is None or name not in g.links:
            raise ConnectionError(f"no held link for {name}")
        return ping_link(g[name], timeout_s)


def ping_link(link, timeout_s: float, t0: float | None = None) -> dict:
    """On an open link: wait for it, exchange a stop and a battery poll; its health
    with ``reachable`` and ``ping_s`` (from ``t0``, default now)."""
    t0 = time.monotonic() if t0 is None else t0
    ok = link.wait_connected(timeout_s)
    if ok:
        link.stop(wait_ack=True, timeout_s=0.5)
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline and link.health().get("battery_raw") is None:
            time.sleep(0.02)
    h = link.health()
    h["reachable"] = bool(ok)
    h["ping_s"] = time.monotonic() - t0
    return h
