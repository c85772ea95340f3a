"""Whether an e-puck2's WiFi sensor stream shows a wheel command applied.

A WiFi sensor packet is not an acknowledgement: it is the robot's latest
state, and the firmware (``socket_e-puck2.c``) sets no TCP_NODELAY, so
several packets arrive in one read (one receive time: no time passed between
them, as far as the PC can tell), and the ESP32 sends its sensor buffer again
until the main processor refreshes it (identical step counters).  So a
command counts as applied only on evidence that neither can fake:

* a wheel commanded to turn (|v| >= :data:`SLOW_STEPS_PER_S`): its step
  counter advanced at least :data:`MIN_STEPS` in the commanded direction from
  its lowest (highest, for reverse) point since the command was written --
  packets of one burst are fine, their counters were read at distinct robot
  times; a repeated buffer adds nothing;
* a wheel commanded to stop (or to creep too slowly to show soon): its
  counter followed the commanded speed within :data:`STILL_TOL_STEPS` over at
  least :data:`STILL_SPAN_S` of *receive* time, so the packets were received
  at distinct times and a repeated buffer (one or two socket loops, 15-66 ms)
  cannot pass for a stopped wheel: a wheel still turning at 30 steps/s or
  more shows 3 steps within the span.

Otherwise the link re-sends the command (``EpuckLink``, ``confirm_timeout_s``).

Not judged: the speed's magnitude.  Receive times within a burst say nothing
about when the robot read its counters, so a change that keeps each wheel's
direction (300 -> 200 steps/s) is shown by any forward motion; reversals,
stops and starts are what the evidence tells apart.
"""
from __future__ import annotations

import collections
import math

from hil.epuck_codec import wrap_int16

MIN_STEPS = 3                 # counter advance that proves a turning wheel
STILL_SPAN_S = 0.1            # receive time over which a still wheel must stay still
STILL_TOL_STEPS = 2           # still: counters within this of the commanded creep
SLOW_STEPS_PER_S = MIN_STEPS / STILL_SPAN_S   # 30 steps/s: slower wheels are judged "still"
TRACK_LEN = 512               # packets kept per command (7 s at 15 ms)


class AppliedEvidence:
    """Packets received since a command's first write; :meth:`add` says
    whether they now show the command ``(left, right)`` applied."""

    def __init__(self, left: int, right: int) -> None:
        self.target = (int(left), int(right))
        self._track: collections.deque = collections.deque(maxlen=TRACK_LEN)  # (t_read, (l, r))
        self._raw: tuple[int, int] | None = None
        self._lo = [math.inf, math.inf]
        self._hi = [-math.inf, -math.inf]

    def add(self, t_read: float, steps: tuple[int, int]) -> bool:
        """One sensor packet, read at ``t_read`` (one time for all packets of
        one read); True when the stream now shows the command applied."""
        if self._raw is None:
            pos = (int(steps[0]), int(steps[1]))
        else:                              # unwrap the int16 counters
            last = self._track[-1][1]
            pos = tuple(last[i] + wrap_int16(int(steps[i]) - self._raw[i]) for i in (0, 1))
        self._raw = (int(steps[0]), int(steps[1]))
        self._track.append((t_read, pos))
        for i in (0, 1):
            self._lo[i] = min(self._lo[i], pos[i])
            self._hi[i] = max(self._hi[i], pos[i])
        return self._wheel_shown(0) and self._wheel_shown(1)

    def _wheel_shown(self, i: int) -> bool:
        v = self.target[i]
        t_now, p_now = self._track[-1]
        if v >= SLOW_STEPS_PER_S:
            return p_now[i] - self._lo[i] >= MIN_STEPS
        if v <= -SLOW_STEPS_PER_S:
            return self._hi[i] - p_now[i] >= MIN_STEPS
        for t, p in reversed(self._track):        # still (or creeping) long enough?
            if abs(p[i] - p_now[i] - v * (t - t_now)) > STILL_TOL_STEPS:
                return False
            if t_now - t >= STILL_SPAN_S:
                return True
        return False
