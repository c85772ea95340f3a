"""A link's options and its shared state: the one-slot command mailbox, the
connection status, acknowledgement counters and the figures ``health()``
reports.  The caller's thread and the link's worker meet here, under one
condition variable (``LinkState.cv``)."""
from __future__ import annotations

import collections
import math
import os
import threading
import time
from dataclasses import dataclass
from typing import NamedTuple, Protocol

from hil.link_dialects import LINK_DEFAULTS, MAX_STEPS_PER_S, _StrEnum, check_protocol
from hil.link_transport import has_descriptor


class LinkStatus(_StrEnum):
    CONNECTING = "connecting"
    CONNECTED = "connected"
    LOST = "lost"
    CLOSED = "closed"


LINK_STATUSES = tuple(s.value for s in LinkStatus)


class IoMode(_StrEnum):
    HUB = "hub"              # the shared I/O thread (hil.link_hub)
    THREAD = "thread"        # the link's own worker thread
    INLINE = "inline"        # no worker: the caller's thread (lockstep loopback)


class ConfirmMode(_StrEnum):
    STATE = "state"          # WiFi: the stream shows the command applied (hil.link_evidence)
    PACKET = "packet"        # WiFi: the first packet after the write (lockstep robots)


class JobKind(_StrEnum):
    DRIVE = "drive"
    STOP = "stop"
    POLL = "poll"            # keep-alive


class LinkJob(NamedTuple):
    kind: JobKind
    seq: int
    left: int
    right: int
    t_enqueued: float


_new_job = tuple.__new__        # LinkJob(...) without the namedtuple's Python-level __new__ (per command)
_UNSET = object()


@dataclass(frozen=True)
class LinkOptions:
    """A link's timing and behaviour (see ``hil.epuck_link`` for what each does)."""
    timeout_s: float
    keepalive_s: float | None
    confirm_timeout_s: float
    io: IoMode
    max_steps_per_s: int
    confirm: ConfirmMode = ConfirmMode.STATE
    backoff_initial_s: float = 0.05
    backoff_max_s: float = 1.0
    max_retries: int = 3
    history: int = 1000
    inline: bool = False
    command_ttl_s: float | None = 0.5
    battery_poll_s: float = 5.0

    @classmethod
    def resolve(cls, protocol: str, url: str = "", *, timeout_s: float | None = None,
                keepalive_s=_UNSET, confirm_timeout_s: float | None = None, io: str | None = None,
                max_steps_per_s: int | None = None, confirm: str = ConfirmMode.STATE,
                inline: bool = False, **rest) -> "LinkOptions":
        """Options from keyword arguments, the protocol's defaults filling the rest."""
        protocol = check_protocol(protocol)
        defaults = LINK_DEFAULTS[protocol]
        timeout_s = defaults["timeout_s"] if timeout_s is None else timeout_s
        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be positive, got {timeout_s}")
        if confirm not in tuple(ConfirmMode):
            raise ValueError(f"confirm must be 'state' or 'packet', got {confirm!r}")
        if io is None:      # the shared I/O hub where the port has a descriptor to select on:
            # device paths and socket://; other pyserial URLs (rfc2217://, loop://, ...) have
            # none, and their blocking writes would hold every other link on the hub
            io = IoMode.HUB if has_descriptor(url) else IoMode.THREAD
        if io not in (IoMode.HUB, IoMode.THREAD):
            raise ValueError(f"io must be 'hub' or 'thread', got {io!r}")
        return cls(timeout_s=float(timeout_s),
                   keepalive_s=defaults["keepalive_s"] if keepalive_s is _UNSET else keepalive_s,
                   confirm_timeout_s=float(confirm_timeout_s or defaults.get("confirm_timeout_s", timeout_s)),
                   io=IoMode.INLINE if inline else IoMode(io), inline=bool(inline),
                   max_steps_per_s=int(max_steps_per_s or MAX_STEPS_PER_S[protocol]),
                   confirm=ConfirmMode(confirm), **rest)


class Ring:
    """Fixed-size ring of floats (latency samples)."""

    def __init__(self, n: int) -> None:
        self._v: list[float] = []
        self._n = n
        self._i = 0

    def add(self, x: float) -> None:
        if len(self._v) < self._n:
            self._v.append(x)
        else:
            self._v[self._i] = x
            self._i = (self._i + 1) % self._n

    def values(self) -> list[float]:
        return list(self._v)


def percentile_ms(values, q: float) -> float | None:
    if not values:
        return None
    s = sorted(values)
    k = min(len(s) - 1, max(0, int(round(q * (len(s) - 1)))))
    return s[k] * 1000.0


COUNTERS = ("exchanges", "acked", "timeouts", "errors", "reconnects", "retries", "refused_commands",
            "banners", "not_found", "stray", "discarded_bytes", "stops_acked", "pipelined")


class LinkState:
    """Mailbox, status and figures of one link (``cv`` guards them all)."""

    def __init__(self, options: LinkOptions) -> None:
        self.options = options
        # cv's lock, held as ``with st.lock`` on the per-command paths: the
        # same lock as ``with st.cv`` without Condition's Python-level enter/exit
        self.lock = threading.RLock()
        self.cv = threading.Condition(self.lock)
        self.status = LinkStatus.CONNECTING
        self.pending: LinkJob | None = None
        self.seq = self.acked_seq = self.failed_seq = 0
        self.ack_waiters = 0                  # threads waiting in EpuckLink.wait_acked
        self.closing = self.estopped = self.ever_connected = False
        self.speeds = (0, 0)                  # last acknowledged
        self.last_req = (0, 0)                # WiFi: the speeds last written
        self.last_write_t = self.last_io = self.last_cmd_t = time.monotonic()
        self.rtt, self.handoff = Ring(options.history), Ring(options.history)
        self.writes: collections.deque = collections.deque(maxlen=options.history)
        self.count = dict.fromkeys(COUNTERS, 0)
        self.battery_raw: int | None = None
        self.battery_t: float | None = None
        self.last_error = ""
        self.wake = None                      # set by a link with a worker: end its wait

    # ------------------------------------------------ caller side (cv held)
    def hand_over(self, kind: JobKind, left: int = 0, right: int = 0) -> int:
        """Put a command in the mailbox (latest wins); its sequence number."""
        self.seq += 1
        now = time.monotonic()
        if kind is JobKind.DRIVE:
            self.last_cmd_t = now
        self.pending = _new_job(LinkJob, (kind, self.seq, left, right, now))
        # no cv.notify_all(): nothing waits on cv for the mailbox (cv's
        # waiters wait for acknowledgements and status); a worker is woken
        # by wake() (its pipe, or the hub)
        if self.wake is not None:
            self.wake()
        return self.seq

    def accepts_commands(self) -> bool:
        return self.status == LinkStatus.CONNECTED and not self.closing

    def set_status(self, status: LinkStatus) -> None:
        if self.status != LinkStatus.CLOSED:
            self.status = status
        self.cv.notify_all()

    # ------------------------------------------------ worker side
    def next_seq(self) -> int:
        with self.cv:
            self.seq += 1
            return self.seq

    def record_write(self, t_enqueued: float | None, t_written: float) -> None:
        if t_enqueued is not None:
            self.handoff.add(t_written - t_enqueued)
            self.writes.append((t_enqueued, t_written))

    def acked(self, kind: JobKind, seq: int, left: int, right: int) -> None:
        """A drive/stop (or poll) acknowledged."""
        with self.lock:
            if kind is not JobKind.POLL:
                self.speeds = (left, right)
                self.acked_seq = max(self.acked_seq, seq)
            if kind is JobKind.STOP:
                self.count["stops_acked"] += 1
            if self.ack_waiters:            # threads in EpuckLink.wait_acked (counted under this lock)
                self.cv.notify_all()

    def connected(self) -> None:
        with self.cv:
            if self.ever_connected:
                self.count["reconnects"] += 1
            self.ever_connected = True
            self.speeds = (0, 0)
            self.failed_seq = self.seq
            self.set_status(LinkStatus.CONNECTED)

    def lost(self, counter: str, error: str) -> None:
        with self.cv:
            self.count[counter] += 1
            self.last_error = error
            self.pending = None
            self.failed_seq = self.seq
            self.set_status(LinkStatus.LOST)

    def take_pipelined(self) -> LinkJob | None:
        """A pending drive/stop to write now, while earlier replies are awaited."""
        with self.cv:
            job = self.pending
            if job is None or job.kind is JobKind.POLL or self.closing:
                return None
            self.pending = None
            return job

    def due_job(self, now: float, streaming: bool):
        """(job, seconds until one may be due); caller holds cv."""
        if self.pending is not None:
            job, self.pending = self.pending, None
            return job, 0.0
        o = self.options
        waits = []
        if o.command_ttl_s is not None and (self.last_req if streaming else self.speeds) != (0, 0):
            stale_in = self.last_cmd_t + o.command_ttl_s - now
            if stale_in <= 0:           # deadman: the loop stopped commanding
                self.count["deadman_stops"] = self.count.get("deadman_stops", 0) + 1
                self.last_error = f"no command for {o.command_ttl_s:.2f} s: stopped the robot"
                self.seq += 1
                self.last_cmd_t = now
                return LinkJob(JobKind.STOP, self.seq, 0, 0, now), 0.0
            waits.append(stale_in)
        if o.keepalive_s is not None:
            if streaming:               # WiFi: re-send the current speeds when idle
                left = self.last_write_t + o.keepalive_s - now
            else:
                # poll when idle for keepalive_s, or when a battery reading is due
                battery_due = -math.inf if self.battery_t is None else self.battery_t + o.battery_poll_s
                left = min(self.last_io + o.keepalive_s, battery_due) - now
            if left <= 0:
                return LinkJob(JobKind.POLL, 0, *self.speeds, now), 0.0
            waits.append(left)
        return None, (min(waits) if waits else None)

    def figures(self, now: float) -> dict:
        """health()'s common part (caller holds cv)."""
        rtt, handoff = self.rtt.values(), self.handoff.values()
        return dict(state=self.status.value, estopped=self.estopped,
                    latency_ms_median=percentile_ms(rtt, 0.5), latency_ms_p99=percentile_ms(rtt, 0.99),
                    handoff_ms_median=percentile_ms(handoff, 0.5),
                    handoff_ms_p99=percentile_ms(handoff, 0.99),
                    battery_raw=self.battery_raw,
                    battery_age_s=None if self.battery_t is None else now - self.battery_t,
                    last_speeds=self.speeds, last_error=self.last_error,
                    timeout_s=self.options.timeout_s)


class ConversationHost(Protocol):
    """What a conversation (``hil.link_exchange.RequestReply``,
    ``hil.link_wifi.WifiStream``) uses of its link (``hil.epuck_link.EpuckLink``)."""
    name: str
    options: LinkOptions
    st: LinkState
    dialect: object
    tr: object                  # the open Transport, or None

    def open(self): ...         # generator: opens the port (True) or marks the link lost (False)

    def lose(self, err: Exception) -> None: ...   # lost: last stop written, port closed

    def release(self) -> None: ...                # worker exit: port closed, link closed

    def _read(self, timeout_s: float) -> bytes: ...   # what arrived within timeout_s (inline: the port's read)


class WakePipe:
    """io="thread" links: the worker's reads return early when a command
    arrives (a byte on this pipe), so a new command is written at once."""

    def __init__(self) -> None:
        self.r, self.w = os.pipe()
        os.set_blocking(self.r, False)
        os.set_blocking(self.w, False)

    def signal(self) -> None:
        try:
            os.write(self.w, b"x")
        except (BlockingIOError, OSError):
            pass

    def close(self) -> None:
        for fd in (self.r, self.w):
            try:
                os.close(fd)
            except OSError:
                pass
