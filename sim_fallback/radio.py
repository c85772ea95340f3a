"""Radio timing of a virtual robot's link: latency, stalls, fragmentation.

A :class:`RadioModel` says how the bytes of one robot's link travel; the pty
and TCP servers of :mod:`sim_fallback.virtual_epuck` apply it to both
directions.  Each endpoint draws from its own seeded generator
(:meth:`RadioModel.channel`), so a run is reproducible from the seed (the
wall clock still decides when the loop thread runs).

Profiles (:data:`RADIO_PROFILES`):

* ``ideal``: an instant wire -- no latency, no stalls, every write whole.
  The default for fallback trials.
* ``realistic``: what the reference (``epuck_protocol.md``, "Bluetooth is slow
  and bursty") and public clients report.  Bluetooth (e-puck1, e-puck2 BT):
  one-way latency log-normal with median 16 ms (round trip median ~33 ms,
  p99 ~70 ms, as measured by the issue's double), a stall of 80-300 ms on
  about 1 in 300 transfers, bytes delivered in fragments of 1-24 bytes at the
  115200 baud UART rate.  WiFi (e-puck2): one-way median 3 ms, stalls of
  50-250 ms on 1 in 500 packets, sensor stream period 20 ms +- 30 %, tag and
  body in separate writes 1 ms apart.  The lab twin uses it.

Stalls stay below the links' default loss thresholds (0.5 s) on purpose: a
stall is a slow link, not a lost one; a real drop is ``drop_link()``.  A stall
is the link's, not one direction's: both directions of a robot's link share
one :class:`StallClock` (:meth:`RadioModel.link`), bytes handed over during a
stall arrive after it, and the next stall comes no sooner than one longest
stall after the last one ended -- so a request and its answer together meet
at most one stall (two independent stalls could add up past 0.5 s).
"""
from __future__ import annotations

import math
import random
import zlib
from dataclasses import dataclass, replace


@dataclass(frozen=True)
class RadioModel:
    name: str = "ideal"
    latency_median_s: float = 0.0        # one way
    latency_sigma: float = 0.0           # log-normal shape
    stall_probability: float = 0.0       # per transfer
    stall_s: tuple[float, float] = (0.0, 0.0)
    fragment_bytes: tuple[int, int] | None = None   # None: whole writes
    byte_time_s: float = 0.0             # serial pacing per byte (115200 8N1: 87 us)
    wifi_period_s: float = 0.015         # e-puck2 WiFi sensor stream period
    wifi_period_jitter: float = 0.0      # +- fraction of the period
    wifi_tag_gap_s: float = 0.0          # tag and body are two send() calls this far apart
    seed: int = 0

    def __post_init__(self):
        if self.latency_median_s < 0 or self.latency_sigma < 0 or not 0 <= self.stall_probability <= 1:
            raise ValueError(f"bad radio model {self}")
        if not 0.001 <= self.wifi_period_s <= 1.0:
            raise ValueError(f"wifi_period_s must be 0.001..1 s, got {self.wifi_period_s}")

    @property
    def ideal(self) -> bool:
        return (self.latency_median_s == 0 and self.stall_probability == 0
                and self.fragment_bytes is None and self.byte_time_s == 0)

    def with_seed(self, seed: int) -> "RadioModel":
        return replace(self, seed=int(seed))

    def _rng(self, key: str) -> random.Random:
        return random.Random(zlib.crc32(f"{self.seed}:{key}".encode()))

    def channel(self, key: str, stalls: "StallClock | None" = None) -> "RadioChannel":
        """A seeded timing source for one endpoint direction (``key`` names it);
        ``stalls`` shared with the other direction (default: its own)."""
        return RadioChannel(self, self._rng(key), stalls or StallClock(self, self._rng(key + ":stalls")))

    def link(self, key: str) -> tuple["RadioChannel", "RadioChannel"]:
        """(PC -> robot, robot -> PC) channels of one robot's link, sharing its stalls."""
        stalls = StallClock(self, self._rng(f"{key}:stalls"))
        return self.channel(f"{key}:up", stalls), self.channel(f"{key}:down", stalls)


class StallClock:
    """When one link stalls: a stall starts on a transfer with ``stall_probability``,
    lasts ``stall_s``, holds every transfer of the link (both directions) handed
    over before it ends, and is followed by at least one longest stall without one."""

    def __init__(self, model: RadioModel, rng: random.Random) -> None:
        self.m, self.rng = model, rng
        self.until = -math.inf           # the current (or last) stall ends then
        self._quiet_until = -math.inf    # no new stall before this
        self.count = 0

    def hold(self, now: float) -> float:
        """The earliest time a transfer handed over at ``now`` may arrive."""
        m = self.m
        if m.stall_probability and now >= self._quiet_until and self.rng.random() < m.stall_probability:
            self.count += 1
            self.until = now + self.rng.uniform(*m.stall_s)
            self._quiet_until = self.until + m.stall_s[1]
        return self.until if now < self.until else now


class RadioChannel:
    """Draws delivery times for one direction of one link, in order."""

    def __init__(self, model: RadioModel, rng: random.Random, stalls: StallClock) -> None:
        self.m, self.rng = model, rng
        self.stall_clock = stalls
        self._last = 0.0                 # deliveries never overtake each other

    @property
    def stalls(self) -> int:
        return self.stall_clock.count

    def latency(self, now: float = 0.0) -> float:
        """Transit time of a transfer handed over at ``now``: log-normal, plus
        the wait for a stall of the link in progress (or starting now)."""
        m = self.m
        if m.latency_median_s <= 0:
            d = 0.0
        else:
            d = m.latency_median_s * math.exp(m.latency_sigma * self.rng.gauss(0.0, 1.0))
        return d + self.stall_clock.hold(now) - now

    def schedule(self, now: float, data: bytes) -> list[tuple[float, bytes]]:
        """(delivery time, piece) for ``data`` handed over at ``now``."""
        m = self.m
        t = max(now + self.latency(now), self._last)
        if m.fragment_bytes is None:
            pieces = [data]
        else:
            lo, hi = m.fragment_bytes
            pieces, i = [], 0
            while i < len(data):
                n = self.rng.randint(lo, hi)
                pieces.append(data[i:i + n])
                i += n
        out = []
        for p in pieces:
            t += m.byte_time_s * len(p)
            out.append((t, p))
        self._last = t
        return out

    def wifi_period(self) -> float:
        m = self.m
        j = m.wifi_period_jitter
        return m.wifi_period_s * (1.0 + (self.rng.uniform(-j, j) if j else 0.0))


IDEAL = RadioModel()
REALISTIC_BT = RadioModel(name="realistic", latency_median_s=0.016, latency_sigma=0.45,
                          stall_probability=1 / 300, stall_s=(0.08, 0.3), fragment_bytes=(1, 24),
                          byte_time_s=10 / 115200)
REALISTIC_WIFI = RadioModel(name="realistic", latency_median_s=0.003, latency_sigma=0.5,
                            stall_probability=1 / 500, stall_s=(0.05, 0.25), fragment_bytes=None,
                            wifi_period_s=0.02, wifi_period_jitter=0.3, wifi_tag_gap_s=0.001)
RADIO_PROFILES = ("ideal", "realistic")


def radio_for(profile: str, protocol: str, seed: int = 0) -> RadioModel:
    """The named profile's model for a robot speaking ``protocol``."""
    if profile == "ideal":
        return IDEAL.with_seed(seed)
    if profile == "realistic":
        return (REALISTIC_WIFI if protocol == "epuck2-wifi" else REALISTIC_BT).with_seed(seed)
    raise ValueError(f"radio must be one of {RADIO_PROFILES}, got {profile!r}")
