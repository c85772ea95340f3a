"""Links to the configured robots: open them all (connected or nothing),
stop every configured robot, ping one.  Link construction itself is
:func:`hil.epuck_link.open_link`; this module applies the lab configuration."""
from __future__ import annotations

import threading
import time

from .lab_config import RobotModel

__all__ = ["open_robot_links", "stop_robots", "ping_robot"]


def open_robot_links(robots: list[RobotModel], connect_timeout_s: float = 5.0, **opts):
    """Open a link per configured robot and wait until all are connected.

    Returns a :class:`~hil.epuck_link.LinkGroup`; raises ConnectionError (after
    closing every link, which sends stop) when one does not connect.  In a
    process that holds the robots' links (the server: :mod:`hil.held_links`)
    it is a lease of those links (its close stops the robots, keeps the links)."""
    from .epuck_link import LinkGroup, open_link
    from .held_links import held
    h = held()
    if h is not None and not opts and h.holds(robots):
        return h.lease([r.name for r in robots], connect_timeout_s)
    links = []
    try:
        for r in robots:
            links.append(open_link(r.port, r.protocol, r.name, require_exists=False,
                                   **{**r.link_options(), **opts}))
        group = LinkGroup(links)
        if not group.wait_connected(connect_timeout_s):
            raise ConnectionError("robots did not connect: " + ", ".join(
                f"{n} {s}" for n, s in group.states().items() if s != "connected"))
        return group
    except BaseException:
        for ln in links:
            ln.close(wait=False)
        for ln in links:
            ln.join(1.0)
        raise


def stop_robots(robots: list[RobotModel], timeout_s: float = 2.0) -> dict[str, bool]:
    """Open each robot's link, send stop, close: {name: stop acknowledged}.

    Robots are handled in parallel; a robot that cannot be reached is False.
    Held links (:mod:`hil.held_links`) are used as they are: no port is opened again."""
    from .epuck_link import open_link
    from .held_links import held
    h = held()
    if h is not None and h.holds(robots):
        return {k: v for k, v in h.stop_all(timeout_s).items() if k in {r.name for r in robots}}
    out: dict[str, bool] = {}

    def one(r: RobotModel):
        try:
            link = open_link(r.port, r.protocol, r.name, require_exists=False,
                             **{**r.link_options(), "keepalive_s": None})
        except Exception:
            out[r.name] = False
            return
        try:
            ok = link.wait_connected(timeout_s)   # connecting sends and acks a STOP first
            out[r.name] = bool(ok and link.stop(wait_ack=True, timeout_s=0.5))
        finally:
            link.close(timeout_s=1.0)

    threads = [threading.Thread(target=one, args=(r,), daemon=True) for r in robots]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout_s + 2.0)
    for r in robots:
        out.setdefault(r.name, False)
    return out


def ping_robot(r: RobotModel, timeout_s: float = 2.0) -> dict:
    """Open the robot's link, exchange a stop and a battery poll, close; the link's health
    (the held link when the process holds it: nothing is opened)."""
    from .epuck_link import open_link
    from .held_links import held, ping_link
    hl = held()
    if hl is not None and hl.holds([r]):
        return hl.ping(r.name, timeout_s)
    t0 = time.monotonic()
    link = open_link(r.port, r.protocol, r.name, require_exists=False,
                     **{**r.link_options(), "keepalive_s": 0.05})
    try:
        return ping_link(link, timeout_s, t0)
    finally:
        link.close(timeout_s=1.0)


