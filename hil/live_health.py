"""Robot health for the status page (the WebSocket's ``health`` message).

Per robot: link state (ok / lost / reconnecting), round-trip latency,
battery (volts, low warning), pose age and tracking name, commanded wheel
speeds; for the pose source: its kind, frame rate and the age of its last
frame (and whatever the source itself reports, e.g. NatNet latency).

Built only from what the parts already expose: a running hardware trial's
links (``LinkIO.health()``) and pose reader (:class:`hil.sources.latest.LatestFrame`),
or, when no hardware trial runs, a :class:`StandbyMonitor` that watches the
server's held links (:mod:`hil.held_links`: it never opens a robot's port
itself) and keeps the pose source open while a status page watches, so a lab
sees that every robot answers and is tracked before it presses start.  The
monitor only ever sends stop and battery polls; it lets go of the pose source
before a hardware trial opens it (and on e-stop), and closes itself a few
seconds after the last page stopped watching.
"""
from __future__ import annotations

import collections
import math
import threading
import time

from .limits import BATTERY_LOW_RAW, BATTERY_V_PER_RAW

LINK_STATES = {"connected": "ok", "lost": "lost", "connecting": "reconnecting",
               "reconnecting": "reconnecting", "closed": "closed"}
STANDBY_IDLE_CLOSE_S = 5.0          # no page watching for this long: let the ports go


SHOWN = frozenset({"name", "url", "state", "last_speeds", "protocol", "latency_ms_median", "latency_ms_p99",
                   "battery_raw", "battery_age_s", "last_error", "reconnects", "timeouts", "estopped"})


def _num(x):
    return x if isinstance(x, (int, float)) and math.isfinite(x) else None


def link_entry(h: dict | None) -> dict:
    """Panel fields of one link's ``health()`` dict (None: no link)."""
    if not h:
        return {"link": "none"}
    raw = h.get("battery_raw")
    out = {"link": LINK_STATES.get(h.get("state"), h.get("state") or "none"),
           "link_state": h.get("state"), "estopped": bool(h.get("estopped")),
           "latency_ms": _num(h.get("latency_ms_median")), "latency_ms_p99": _num(h.get("latency_ms_p99")),
           "battery_v": round(raw * BATTERY_V_PER_RAW, 2) if isinstance(raw, (int, float)) else None,
           "battery_low": bool(isinstance(raw, (int, float)) and raw < BATTERY_LOW_RAW),
           "battery_age_s": _num(h.get("battery_age_s")),
           "speeds": list(h.get("last_speeds") or (0, 0)), "last_error": h.get("last_error") or "",
           "reconnects": h.get("reconnects"), "timeouts": h.get("timeouts")}
    # fields other parts may add (packet rate, radio quality, ...): passed on as they are
    for k, v in h.items():
        if k not in out and k not in SHOWN and isinstance(v, (int, float, str)):
            out.setdefault("extra", {})[k] = _num(v) if isinstance(v, float) else v
    return out


def latest_frame(lf):
    """(newest frame or None, its monotonic receive time, frames received) of a
    :class:`hil.sources.latest.LatestFrame` (frame and time read together, under its lock)."""
    if lf is None or not hasattr(lf, "newest_received"):
        return None, 0.0, 0
    f, recv = lf.newest_received()
    return f, recv, getattr(lf, "frames_received", 0)


FULL_HEALTH_EVERY_S = 1.0           # latency percentiles etc.: at most this often (they sort 1000 samples)


class LinkHealthCache:
    """A link group's ``health()`` figures, recomputed in full at most every
    ``FULL_HEALTH_EVERY_S``; in between only each link's state and e-stop
    flag are read afresh (cheap), so a dropped link shows at once while the
    hardware loop's thread seldom waits for the GIL behind the panel."""

    def __init__(self):
        self._group = None
        self._t = -math.inf
        self._full: dict = {}

    def get(self, group) -> dict:
        now = time.monotonic()
        if group is not self._group or now - self._t >= FULL_HEALTH_EVERY_S:
            self._group, self._t = group, now
            self._full = group.health()
            return self._full
        out = {}
        for name, h in self._full.items():
            link = group.links.get(name)
            if link is not None:
                h = dict(h, state=link.state, estopped=getattr(link, "_estopped", h.get("estopped")))
            out[name] = h
        return out


class PoseWatch:
    """Frame rate and per-body last-seen times of a :class:`LatestFrame`, by sampling it."""

    def __init__(self, latest, window_s: float = 2.0):
        self.latest, self.window_s = latest, window_s
        self._counts: collections.deque = collections.deque()
        self._seen: dict[str, float] = {}
        self._pose: dict[str, list] = {}      # last valid pose per body (role name)

    def sample(self, kind: str) -> dict:
        f, recv, n = latest_frame(self.latest)
        now = time.monotonic()
        self._counts.append((now, n))
        while len(self._counts) > 2 and now - self._counts[0][0] > self.window_s:
            self._counts.popleft()
        t0, n0 = self._counts[0]
        rate = (n - n0) / (now - t0) if now - t0 > 0.2 else None
        if f is not None:
            for name, b in f.bodies.items():
                if b.valid:
                    self._seen[name] = max(self._seen.get(name, 0.0), recv)
                    self._pose[name] = [round(b.x, 4), round(b.y, 4), round(b.yaw, 4)]
        out = {"kind": kind, "frames_received": n, "rate_hz": None if rate is None else round(rate, 1),
               "last_frame_age_ms": None if f is None else round((now - recv) * 1e3, 1)}
        src = getattr(self.latest, "source", None)
        for attr in ("latency_ms", "rejected_datagrams", "bad_datagrams"):
            v = getattr(src, attr, None)
            if isinstance(v, (int, float)):
                out[attr] = _num(v)
        extra = getattr(src, "stats", None) or getattr(src, "health", None)   # NatNet: stats()
        if callable(extra):
            try:
                out.update({k: v for k, v in extra().items() if isinstance(v, (int, float, str, type(None)))})
            except Exception:
                pass
        return out

    def pose(self, body: str) -> list | None:
        return self._pose.get(body)

    def age_s(self, body: str) -> float | None:
        t = self._seen.get(body)
        return None if t is None else round(time.monotonic() - t, 3)


def robot_entries(robots, links: dict, watch: PoseWatch | None, in_trial: int | None) -> list[dict]:
    out = []
    for r in robots:
        e = {"name": r.name, "tracking": r.tracking_name(), "protocol": r.protocol, "in_trial": in_trial,
             **link_entry(links.get(r.name))}
        e["pose_age_s"] = watch.age_s(r.name) if watch is not None else None
        e["pose"] = watch.pose(r.name) if watch is not None else None
        out.append(e)
    return out


class StandbyMonitor:
    """The configured robots' links and pose source, open while a page watches
    and no hardware trial runs (see module doc)."""

    def __init__(self, get_config, links):
        if links is None or not hasattr(links, "open"):
            raise TypeError("StandbyMonitor takes the server's held links (hil.held_links.HeldLinks)")
        self.get_config = get_config
        self.links = links                    # the server's held links (hil.held_links): used, never opened here
        self._lock = threading.RLock()
        self._cfg = None
        self.group = None
        self.latest = None
        self.watch: PoseWatch | None = None
        self.error: str | None = None
        self._paused = 0
        self._touched = 0.0
        self._reaper: threading.Timer | None = None
        self._links = LinkHealthCache()

    # --------------------------------------------------------- lifecycle
    def touch(self) -> None:
        """A page is watching: open (or keep open) the links and the pose source."""
        with self._lock:
            self._touched = time.monotonic()
            cfg = self.get_config()
            if self._cfg is not None and cfg is not self._cfg:
                self._close()                 # the configuration changed
            if self._paused or self.group is not None:
                return
            self._open(cfg)

    def _open(self, cfg) -> None:
        from .epuck_link import LinkGroup
        self._cfg, self.error = cfg, None
        errs = []
        self.group = self.links.open() or LinkGroup([])      # the held links: never opened here
        if self.links.error:
            errs.append(self.links.error)
        if cfg.pose_source.kind != "none":
            try:
                from .sources.factory import open_lab_frames
                self.latest = open_lab_frames(cfg)      # as a hardware trial reads it
                self.watch = PoseWatch(self.latest)
            except Exception as e:
                errs.append(f"pose source: {type(e).__name__}: {e}")
        self.error = "; ".join(errs) or None
        self._arm_reaper()

    def _arm_reaper(self) -> None:
        def reap():
            with self._lock:
                if self.group is not None and time.monotonic() - self._touched >= STANDBY_IDLE_CLOSE_S:
                    self._close()
                elif self.group is not None:
                    self._arm_reaper()
        self._reaper = threading.Timer(1.0, reap)
        self._reaper.daemon = True
        self._reaper.start()

    def _close(self) -> None:
        latest = self.latest
        self.group = self.latest = self.watch = None     # the held links stay open (the server's)
        self._cfg = None
        if self._reaper is not None:
            self._reaper.cancel()
        if latest is not None:
            latest.close()

    def release(self) -> None:
        """Let every port go now (a hardware trial is about to open them); stays
        closed until :meth:`resume`."""
        with self._lock:
            self._paused += 1
            self._close()

    def resume(self) -> None:
        with self._lock:
            self._paused = max(0, self._paused - 1)

    def estop(self) -> None:
        """Latched stop on the monitor's links (returns at once)."""
        g = self.group
        if g is not None:
            g.estop()

    def close(self) -> None:
        with self._lock:
            self._paused += 1
            self._close()

    # ------------------------------------------------------------ status
    def link_health(self, name: str) -> dict | None:
        g = self.group
        if g is None or name not in g.links:
            return None
        return g[name].health()

    def health(self) -> dict | None:
        with self._lock:
            g, cfg, watch = self.group, self._cfg, self.watch
            if g is None or cfg is None:
                return None
            links = self._links.get(g)
            pose = watch.sample(cfg.pose_source.kind) if watch is not None else {"kind": cfg.pose_source.kind}
            return {"source": "standby", "trial": None, "error": self.error,
                    "robots": robot_entries(cfg.robots, links, watch, None), "pose_source": pose,
                    "object_pose": watch.pose("object") if watch is not None else None}


def trial_health(h, cfg) -> dict:
    """Health of a running hardware trial (its handle ``h``)."""
    links = {}
    group = getattr(h.io, "group", None)
    if group is not None and hasattr(group, "links"):
        cache = getattr(h, "link_health_cache", None)
        if cache is None:
            cache = h.link_health_cache = LinkHealthCache()
        try:
            links = cache.get(group)
        except Exception:
            links = {}
    watch = getattr(h, "pose_watch", None)
    if watch is None and getattr(h, "latest", None) is not None:
        watch = h.pose_watch = PoseWatch(h.latest)
    pose = watch.sample(cfg.pose_source.kind) if watch is not None else {"kind": cfg.pose_source.kind}
    names = h.robot_names or []
    robots = [cfg.robot(n) for n in names]
    entries = robot_entries(robots, links, watch, h.id)
    runner = h.runner
    if runner is not None and getattr(h, "latest", None) is not None:
        # exact ages from the trial's own bookkeeping (frame times)
        f, recv, _ = latest_frame(h.latest)
        if f is not None:
            extra = time.monotonic() - recv
            for i, e in enumerate(entries):
                seen = float(runner.last_seen[i]) if i < len(runner.last_seen) else -math.inf
                e["pose_age_s"] = round(f.t - seen + extra, 3) if math.isfinite(seen) else None
    status = h.status or {}
    states = status.get("roles") or status.get("states") or []
    for i, e in enumerate(entries):
        e["trial_state"] = states[i] if i < len(states) else None
    return {"source": "trial", "trial": h.id, "error": None, "robots": entries, "pose_source": pose}


class HealthCadence:
    """When the status page's next ``health`` message is made (about every
    0.25 s).  While a hardware trial runs, right after one of its tick
    messages (the first at least ``AFTER_TICK_S`` after the last health
    message), i.e. while the trial loop is busy with that tick: a timer of its
    own would now and then fall on the moment the loop wakes for its next
    deadline, and the loop's thread would then wait for the GIL behind the
    panel (tick jitter).  A timer only when no hardware trial runs
    (``EVERY_S``) or its ticks stop coming (``STALL_S``)."""

    EVERY_S = 0.25
    AFTER_TICK_S = 0.2
    STALL_S = 0.5

    def __init__(self, now: float):
        self.last = now

    def sent(self, now: float, hardware_running: bool) -> float:
        """A health message went out at ``now``: seconds until the timer makes the next."""
        self.last = now
        return self.STALL_S if hardware_running else self.EVERY_S

    def after(self, msg: dict, now: float) -> bool:
        """True when ``msg`` (just sent) should bring the next health message now."""
        return (msg.get("type") == "tick" and msg.get("mode") == "hardware"
                and now - self.last >= self.AFTER_TICK_S)


def health_message(manager) -> dict:
    """The ``health`` WebSocket message: a running campaign's figures (its
    ``health_hooks``: the links and pose reader it holds, in its resets and
    waits as in its trials), else the running hardware trial's, else the
    standby monitor's (opened by this call when a page watches)."""
    cfg = manager.get_config()
    msg = {"type": "health", "wall_time": time.time(), "live_rerun": {}}
    for h in list(manager.handles.values()):
        url = h.extra.get("live_rerun_url")
        if url and h.state in ("starting", "running"):
            msg["live_rerun"][str(h.id)] = url
    hw = manager.running_hardware()
    body = None
    for hook in getattr(manager, "health_hooks", ()):     # a campaign: its rig's links and pose reader
        body = hook(hw, cfg)
        if body is not None:
            break
    if body is not None:
        pass
    elif hw is not None:
        body = trial_health(hw, hw.cfg or cfg)
    else:
        standby = manager.standby
        body = None
        if cfg.robots or cfg.pose_source.kind != "none":
            standby.touch()
            body = standby.health()
        if body is None:
            body = {"source": "none", "trial": None, "error": standby.error,
                    "robots": [{"name": r.name, "tracking": r.tracking_name(), "protocol": r.protocol,
                                "in_trial": None, "link": "none", "pose_age_s": None} for r in cfg.robots],
                    "pose_source": {"kind": cfg.pose_source.kind}}
    msg.update(body)
    return msg
