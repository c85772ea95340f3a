"""The trial loop's two clocks (DESIGN.md decision 1).

* :class:`SimClock`: simulated time in lockstep with the plant.  ``tick()``
  advances the plant by one period, so trials run as fast as the machine can
  and are reproducible from a seed.
* :class:`WallClock`: wall time at a fixed rate (10 Hz on hardware); ``tick()``
  sleeps until the next deadline and records tick jitter.

Nothing else in the stack reads the wall clock for control decisions.
"""
from __future__ import annotations

import time
from typing import Callable


class SimClock:
    def __init__(self, period_s: float = 0.1, advance: Callable[[float], None] | None = None):
        self.period_s = float(period_s)
        self._advance = advance
        self._ticks = 0

    @property
    def simulated(self) -> bool:
        return True

    def now(self) -> float:
        return self._ticks * self.period_s

    def tick(self) -> None:
        if self._advance is not None:
            self._advance(self.period_s)
        self._ticks += 1


class WallClock:
    def __init__(self, period_s: float = 0.1, advance: Callable[[float], None] | None = None,
                 monotonic: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep):
        self.period_s = float(period_s)
        self._advance = advance   # a plant driven in real time (fallback at wall speed)
        self._mono, self._sleep = monotonic, sleep
        self._t0 = self._mono()
        self._ticks = 0
        self.jitter_s: list[float] = []  # lateness of each tick start against its deadline

    @property
    def simulated(self) -> bool:
        return False

    def now(self) -> float:
        return self._mono() - self._t0

    def tick(self) -> None:
        if self._advance is not None:
            self._advance(self.period_s)
        self._ticks += 1
        deadline = self._t0 + self._ticks * self.period_s
        delay = deadline - self._mono()
        if delay > 0:
            self._sleep(delay)
        self.jitter_s.append(max(0.0, self._mono() - deadline))
