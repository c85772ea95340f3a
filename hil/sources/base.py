"""The pose-source interface, body-to-role mapping and the pose tracker.

Every pose source (Motive CSV replay, NatNet live, camera, simulation) is a
:class:`PoseSource`: an iterable of :class:`hil.model.Frame` objects with a
``close()`` method, usable as a context manager::

    with MotiveCsvSource("take.csv") as src:
        for frame in src:
            tracker.update(body_map.apply(frame))

:class:`BodyMap` turns tracking names (Motive rigid-body names, NatNet ids,
marker ids) into the roles the stack uses (robot names and ``"object"``);
bodies it does not know are dropped.

:class:`PoseTracker` is fed frames and keeps, per body, the last valid pose, a
velocity estimate (vx, vy in m/s, yaw rate in rad/s) and staleness.  All
times come from ``Frame.t``; nothing here reads the wall clock.
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, Mapping, Protocol, runtime_checkable

from hil.model import BodyPose, Frame

REPORT_EVERY_S = 10.0    # a refused / second sender is reported again (with its count) this often

__all__ = [
    "Clock", "PoseSource", "ListSource", "BodyMap", "BodyMapError",
    "BodyVelocity", "PoseTracker", "OBJECT_ROLE",
]

OBJECT_ROLE = "object"


# --------------------------------------------------------------------- clock
@runtime_checkable
class Clock(Protocol):
    """What a paced source needs from the trial runner's clock.

    ``now()`` is in seconds on the clock's own time base; ``sleep(s)`` lets
    that time advance by ``s`` seconds (a wall clock sleeps, a simulated clock
    just advances).
    """

    def now(self) -> float: ...

    def sleep(self, seconds: float) -> None: ...


# -------------------------------------------------------------------- source
class PoseSource(ABC):
    """An iterable of :class:`Frame` with ``close()``; also a context manager.

    Subclasses implement :meth:`_frames` (a generator) and may override
    :meth:`_close`.  Iterating a closed source raises ``ValueError``.
    """

    _closed: bool = False
    _on_alert = None

    @abstractmethod
    def _frames(self) -> Iterator[Frame]:
        """Yield frames in source order."""

    def _close(self) -> None:
        """Release resources (files, sockets).  Called once."""

    def __iter__(self) -> Iterator[Frame]:
        if self._closed:
            raise ValueError(f"{type(self).__name__} is closed")
        return self._frames()

    # alerts: what a source noticed that its consumer must hear about (refused
    # senders, a second sender); kept, and handed to ``on_alert`` once set
    @property
    def alerts(self) -> list[str]:
        return list(self.__dict__.get("_alerts", ()))

    def alert(self, text: str) -> None:
        """Report ``text``: kept in :attr:`alerts` (the last 100) and handed to ``on_alert``."""
        kept = self.__dict__.setdefault("_alerts", [])
        kept.append(text)
        del kept[:-100]
        cb = self._on_alert
        if cb is not None:
            try:
                cb(text)
            except Exception:
                pass

    @property
    def on_alert(self):
        return self._on_alert

    @on_alert.setter
    def on_alert(self, cb) -> None:
        """A callable(str) (e.g. a trial's event log); alerts so far are handed to it at once."""
        self._on_alert = cb
        if cb is not None:
            for text in self.alerts:
                try:
                    cb(text)
                except Exception:
                    pass

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._close()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class ListSource(PoseSource):
    """Frames from an in-memory sequence (tests, simulation, recordings)."""

    def __init__(self, frames: Iterable[Frame]):
        self._items = list(frames)

    def _frames(self) -> Iterator[Frame]:
        yield from self._items


# ------------------------------------------------------------------ body map
class BodyMapError(ValueError):
    """A body map that cannot be used (bad YAML, duplicate roles, ...)."""


class BodyMap:
    """Mapping from tracked names or numeric ids to roles.

    Keys are tracked names (``"device02"``) or ids (``3`` or ``"3"``; ids are
    compared as strings); values are roles: robot names (``"epuck1"``) or
    ``"object"``.  Two keys may not share a role.  Bodies not in the map are
    ignored by :meth:`apply`.

    YAML / dict form (the ``bodies:`` level is optional)::

        bodies:
          device02: epuck1
          device03: epuck2
          device05: object
          7: epuck3          # a NatNet rigid-body id
    """

    def __init__(self, mapping: Mapping[object, str]):
        roles: dict[str, str] = {}
        seen: dict[str, str] = {}
        for key, role in mapping.items():
            if not isinstance(role, str) or not role.strip():
                raise BodyMapError(f"role for {key!r} must be a non-empty string, got {role!r}")
            k = str(key).strip()
            if not k:
                raise BodyMapError("empty tracked name in body map")
            if k in roles:
                raise BodyMapError(f"tracked name {k!r} appears twice")
            if role in seen:
                raise BodyMapError(f"role {role!r} is given to both {seen[role]!r} and {k!r}")
            roles[k] = role
            seen[role] = k
        self._roles = roles

    # construction
    @classmethod
    def from_dict(cls, data: Mapping) -> "BodyMap":
        if not isinstance(data, Mapping):
            raise BodyMapError(f"body map must be a mapping, got {type(data).__name__}")
        if "bodies" in data:
            inner = data["bodies"]
            if not isinstance(inner, Mapping):
                raise BodyMapError("'bodies' must be a mapping of tracked name -> role")
            data = inner
        return cls(data)

    @classmethod
    def from_yaml(cls, source: str | Path) -> "BodyMap":
        """Load from a YAML file path, or from YAML text when given a str with a newline or colon
        that is not an existing file."""
        import yaml

        p = Path(source) if not isinstance(source, Path) else source
        try:
            is_file = p.is_file()
        except OSError:
            is_file = False
        where = str(p) if is_file else "<yaml text>"
        try:
            text = p.read_text(encoding="utf-8") if is_file else str(source)
        except UnicodeDecodeError:
            raise BodyMapError(f"{where}: not a text (UTF-8) file") from None
        except OSError as exc:
            raise BodyMapError(f"{where}: cannot read: {exc.strerror or exc}") from None
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise BodyMapError(f"{where}: invalid YAML: {exc}") from exc
        if data is None:
            data = {}
        try:
            return cls.from_dict(data)
        except BodyMapError as exc:
            raise BodyMapError(f"{where}: {exc}") from None

    # queries
    def role_of(self, tracked: object) -> str | None:
        return self._roles.get(str(tracked))

    @property
    def roles(self) -> list[str]:
        return list(self._roles.values())

    @property
    def robots(self) -> list[str]:
        return [r for r in self._roles.values() if r != OBJECT_ROLE]

    def as_dict(self) -> dict[str, str]:
        return dict(self._roles)

    def __len__(self) -> int:
        return len(self._roles)

    def __contains__(self, tracked: object) -> bool:
        return str(tracked) in self._roles

    def apply(self, frame: Frame) -> Frame:
        """The same frame with bodies renamed to roles; unknown bodies dropped."""
        out = {}
        for name, pose in frame.bodies.items():
            role = self._roles.get(str(name))
            if role is not None:
                out[role] = pose
        return Frame(frame.t, out, frame.index)

    def __repr__(self) -> str:
        return f"BodyMap({self._roles!r})"


# ------------------------------------------------------------------- tracker
@dataclass(frozen=True)
class BodyVelocity:
    """Floor-frame velocity of one body: m/s and rad/s."""

    vx: float
    vy: float
    yaw_rate: float


def _wrap_angle(a: float) -> float:
    a = math.fmod(a + math.pi, 2 * math.pi)
    if a <= 0.0:
        a += 2 * math.pi
    return a - math.pi


class _Track:
    __slots__ = ("pose", "t_valid", "vel", "first_seen")

    def __init__(self, first_seen: float):
        self.pose: BodyPose | None = None
        self.t_valid: float | None = None
        self.vel: tuple[float, float, float] | None = None
        self.first_seen = first_seen


def _finite_pose(p: BodyPose) -> bool:
    return bool(p.valid) and math.isfinite(p.x) and math.isfinite(p.y) and math.isfinite(p.yaw)


class PoseTracker:
    """Per-body last valid pose, smoothed velocity and staleness, from frame times only.

    Velocity: finite difference between consecutive *valid* samples (invalid,
    non-finite or time-reversed samples are skipped), yaw difference wrapped to
    (-pi, pi], smoothed by a first-order filter with time constant
    ``smoothing_s`` (0 = raw differences).  When two valid samples are more
    than ``max_gap_s`` apart (default ``stale_after_s``) the estimate restarts:
    a difference across a long gap says little about the current motion, so
    the velocity is unknown (``None``) until the next valid pair.  A jump
    faster than ``max_speed_mps`` (if given) is treated as an outlier sample
    and ignored.

    Staleness: a known body (seen in any frame, or listed in ``expected``)
    whose last valid sample is older than ``stale_after_s`` at time ``now``
    (or that was never valid) is stale.
    """

    def __init__(self, stale_after_s: float = 0.5, smoothing_s: float = 0.05,
                 max_gap_s: float | None = None, max_speed_mps: float | None = None,
                 expected: Iterable[str] = ()):
        if stale_after_s <= 0:
            raise ValueError(f"stale_after_s must be positive, got {stale_after_s}")
        if smoothing_s < 0:
            raise ValueError(f"smoothing_s must be >= 0, got {smoothing_s}")
        self.stale_after_s = float(stale_after_s)
        self.smoothing_s = float(smoothing_s)
        self.max_gap_s = float(max_gap_s) if max_gap_s is not None else self.stale_after_s
        self.max_speed_mps = max_speed_mps
        self._tracks: dict[str, _Track] = {}
        self._latest_t: float | None = None
        self._expected = set(expected)

    # feeding
    def update(self, frame: Frame) -> None:
        t = float(frame.t)
        if not math.isfinite(t):
            return
        if self._latest_t is None or t > self._latest_t:
            self._latest_t = t
        for name, pose in frame.bodies.items():
            tr = self._tracks.get(name)
            if tr is None:
                tr = self._tracks[name] = _Track(t)
            if not _finite_pose(pose):
                continue
            if tr.t_valid is None:
                tr.pose, tr.t_valid = pose, t
                continue
            dt = t - tr.t_valid
            if dt <= 0:  # duplicate or out-of-order sample: keep what we have
                continue
            if dt > self.max_gap_s:
                tr.pose, tr.t_valid, tr.vel = pose, t, None
                continue
            vx = (pose.x - tr.pose.x) / dt
            vy = (pose.y - tr.pose.y) / dt
            if self.max_speed_mps is not None and math.hypot(vx, vy) > self.max_speed_mps:
                continue
            wz = _wrap_angle(pose.yaw - tr.pose.yaw) / dt
            if tr.vel is None or self.smoothing_s == 0:
                tr.vel = (vx, vy, wz)
            else:
                a = dt / (self.smoothing_s + dt)
                ox, oy, ow = tr.vel
                tr.vel = (ox + a * (vx - ox), oy + a * (vy - oy), ow + a * (wz - ow))
            tr.pose, tr.t_valid = pose, t

    def feed(self, frames: Iterable[Frame]) -> None:
        for f in frames:
            self.update(f)

    # queries
    @property
    def names(self) -> set[str]:
        return set(self._tracks) | self._expected

    @property
    def latest_t(self) -> float | None:
        return self._latest_t

    def pose(self, name: str) -> BodyPose | None:
        """Last valid pose of ``name`` (None if never valid)."""
        tr = self._tracks.get(name)
        return tr.pose if tr else None

    def velocity(self, name: str) -> BodyVelocity | None:
        """Smoothed velocity, or None while unknown (fewer than two valid samples close enough)."""
        tr = self._tracks.get(name)
        if tr is None or tr.vel is None:
            return None
        return BodyVelocity(*tr.vel)

    def stale(self, now: float | None = None) -> set[str]:
        """Names whose last valid sample is older than ``stale_after_s`` at ``now``
        (default: the latest frame time seen)."""
        if now is None:
            now = self._latest_t
        out = set()
        for name in self.names:
            tr = self._tracks.get(name)
            if tr is None or tr.t_valid is None:
                out.add(name)
            elif now is not None and now - tr.t_valid > self.stale_after_s:
                out.add(name)
        return out

    def is_stale(self, name: str, now: float | None = None) -> bool:
        return name in self.stale(now)
