"""The trial loop's two clocks (DESIGN.md decision 1).

* :class:`SimClock`: simulated time in lockstep with the plant.  ``tick()``
  advances the plant by one period, so trials run as fast as the machine can
  and are reproducible from a seed.
* :class:`PacedSimClock`: simulated time paced to wall time x a factor (a
  fallback or replay trial watched live).
* :class:`WallClock`: wall time at a fixed rate (10 Hz on hardware); ``tick()``
  sleeps until the next deadline and records tick jitter.  It starts at its
  first reading, so a runner is built with its clock before the set-up that
  precedes the loop (the kernels' warm-up).

Nothing else in the stack reads the wall clock for control decisions.
"""
from __future__ import annotations

import time
from typing import Callable

from .limits import TICK_PERIOD_S

MAX_SLEEP_SLICE_S = 0.05      # a paced tick sleeps in slices this long, watching for stop


class SimClock:
    def __init__(self, period_s: float = TICK_PERIOD_S, advance: Callable[[float], None] | None = None):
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


class PacedSimClock:
    """Simulated time in lockstep with the plant, paced to wall time x ``factor``
    (None: as fast as possible, as :class:`SimClock`)."""

    def __init__(self, period_s: float, advance: Callable[[float], None] | None, factor: float | None,
                 interrupted: Callable[[], bool] | None = None):
        self._sim = SimClock(period_s, advance)
        self.period_s = float(period_s)
        self.factor = factor
        # polled while a tick sleeps: a stop ends the wait at once, so the
        # loop sees it within one slice whatever the factor
        self.interrupted = interrupted or (lambda: False)
        self._t0 = time.monotonic()

    simulated = True

    def now(self) -> float:
        return self._sim.now()

    def tick(self) -> None:
        self._sim.tick()
        if self.factor:
            deadline = self._t0 + self._sim.now() / self.factor
            while not self.interrupted():
                delay = deadline - time.monotonic()
                if delay <= 0:
                    break
                time.sleep(min(delay, MAX_SLEEP_SLICE_S))


class WallClock:
    def __init__(self, period_s: float = TICK_PERIOD_S, advance: Callable[[float], None] | None = None,
                 monotonic: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep):
        self.period_s = float(period_s)
        self._advance = advance   # a plant driven in real time (fallback at wall speed)
        self._mono, self._sleep = monotonic, sleep
        self._t0: float | None = None   # set by the first reading (start)
        self._ticks = 0
        self.jitter_s: list[float] = []  # lateness of each tick start against its deadline

    @property
    def simulated(self) -> bool:
        return False

    def start(self) -> None:
        """Tick 0 is now (called by the first reading when nobody called it)."""
        self._t0 = self._mono()

    def now(self) -> float:
        if self._t0 is None:
            self.start()
        return self._mono() - self._t0

    def tick(self) -> None:
        if self._t0 is None:
            self.start()
        if self._advance is not None:
            self._advance(self.period_s)
        self._ticks += 1
        deadline = self._t0 + self._ticks * self.period_s
        delay = deadline - self._mono()
        if delay > 0:
            self._sleep(delay)
        self.jitter_s.append(max(0.0, self._mono() - deadline))
