"""Robot links: e-puck protocols over pyserial transports, one worker per robot
(all on one shared I/O thread by default).

Public API (what the trial runner uses)::

    link = open_link(url, protocol, name, **opts)        # url: /dev/rfcomm0, COM5,
                                                          #   socket://host:port, a pty path
    link = open_loopback_link(virtual_robot, protocol, name, **opts)   # in-process
    # (open_link(LOOPBACK_URL, protocol, name, robot=virtual_robot) is the same)
    link = EpuckLink(name, protocol, connect, **opts)    # connect() -> a Transport:
                                                          #   the seam for tests (MockTransport)

    link.command_speeds(left_steps_per_s, right_steps_per_s) -> int   # non-blocking; 0 = refused
    link.wait_acked(seq, timeout_s) -> bool
    link.stop(wait_ack=True, timeout_s=0.5) -> bool
    link.estop() / link.release_estop()                  # latched stop, any thread
    link.state          # "connecting" | "connected" | "lost" | "closed"
    link.wait_connected(timeout_s) -> bool
    link.health() -> dict
    link.close(timeout_s=1.0)                             # sends stop first

    group = LinkGroup(links)                              # iterable of links, keyed by name
    group.send_all({name: (l, r)}, wait=False, timeout_s=None) -> dict[str, bool] | None
    group.stop_all(wait_ack=True, timeout_s=0.5) -> dict[str, bool]
    group.estop(); group.release_estop()
    group.lost() -> list[str]; group.states(); group.health()
    group.close()

The layers, one module each (this module is the entry and keeps the API):

* transport (:mod:`hil.link_transport`): pyserial ports, the in-process
  loopback, :class:`~hil.link_transport.MockTransport`; ``connect`` is the seam;
* dialect (:mod:`hil.link_dialects`): the bytes of a drive, stop and
  keep-alive per :class:`~hil.link_dialects.EpuckProtocol`, and which reply
  acknowledges each;
* conversation: request/reply with pipelining and retries
  (:mod:`hil.link_exchange`) or the e-puck2 WiFi stream (:mod:`hil.link_wifi`,
  with :mod:`hil.link_evidence` judging "applied");
* shared state and options (:mod:`hil.link_state`): the one-slot mailbox,
  status, deadman and keep-alive timing, health figures;
* drivers (:mod:`hil.link_hub`): the shared I/O thread, a thread per link, or
  the caller's thread (inline).

``protocol`` is one of :data:`PROTOCOLS` (:class:`~hil.link_dialects.EpuckProtocol`):

* ``"epuck1-text"``: SerCom text; drive = ``D,l,r`` acknowledged by ``d``,
  stop = ``S`` / ``s``, keep-alive = ``b`` (battery).
* ``"epuck1-binary"``: chain ``-D l r -E 00``; the acknowledgement is the
  robot echoing the commanded speeds (a mismatch means desync: flush and send
  again); stop = ``-D 0 0 -E``; keep-alive = ``-b``.
* ``"epuck2"`` (Bluetooth): the GCtronic cycle ``F7 + 19 B + F8 + 00`` answered
  by the 103-byte sensor packet (the acknowledgement); keep-alive = ``-b``.
* ``"epuck2-wifi"``: ``0x80, 0x02, 19 B``; the robot then streams tagged 0x02
  sensor packets (tag and body in separate sends) until the connection
  closes.  The worker parses the stream continuously (never flushes), keeps
  the latest state with its arrival time (``latest_state()``), judges a
  command applied only on evidence bursts and repeated buffers cannot fake
  (``confirm="state"``, :mod:`hil.link_evidence`: counters that advanced as
  commanded, or stood still over packets received at distinct times;
  ``"packet"`` = the first packet after the write, for lockstep robots that
  answer each request once), re-sends a
  command not shown applied within ``confirm_timeout_s``, and marks the link
  lost when no packet came for ``timeout_s``.  Keep-alive repeats the speeds.

Semantics:

* Every link has a worker: its conversation with the robot, written as a
  generator (:mod:`hil.link_hub`).  ``io="hub"`` (the default for ports with
  a file descriptor: ptys, ``/dev/rfcomm*``, ``socket://``) runs every link's
  worker on one shared I/O thread that waits on all ports with ``selectors``
  and never blocks on one port (non-blocking writes with a per-link outgoing
  buffer; opening a port runs in a helper thread); ``io="thread"`` gives the
  link its own thread (the default for in-process loopback and ports without
  a descriptor).  ``command_speeds`` only puts the command in a one-slot
  mailbox (latest command wins) and wakes the worker, so a slow or dead link
  never delays the caller or the other links; ``LinkGroup.send_all`` wakes
  the hub once per tick.
* A command is refused (returns 0) unless the link is ``connected`` and not
  e-stopped: nothing queued while a link is down is ever sent later.
* A newer command handed over while an earlier reply is awaited is written
  at once (at most 3 outstanding): the robot answers in order, so the older
  replies are counted off and the newest one acknowledges.
* An exchange without its acknowledgement within ``timeout_s`` (per-protocol
  default in :data:`LINK_DEFAULTS`, 0.5 s; counted from the oldest unanswered
  request), or any transport error, marks the link ``lost``; the worker then
  stops writing, closes the port and reopens it in the background with
  exponential back-off (``backoff_initial_s`` .. ``backoff_max_s``).  A
  reconnection is complete (``connected``) only once a STOP has been sent and
  acknowledged; only then are drive commands accepted again.
* A reply that proves the request was garbled or answered out of step (text:
  ``z,Command not found``; e-puck1 binary: a speed echo that differs) makes
  the worker drain the input and send the request again, at most
  ``max_retries`` (3) times, each with a fresh timeout.
* When idle for ``keepalive_s`` the worker polls the battery, so a dead link
  is noticed even without commands, and ``health()["battery_raw"]`` stays fresh.
* Deadman: a robot driving on a command older than ``command_ttl_s``
  (default 0.5 s, five ticks) gets a stop from its worker, so a stalled
  control loop never leaves it driving (``None`` turns it off; lockstep
  simulations do).
* ``close()`` sends a stop first (reconnecting once if needed); links still
  open at interpreter exit are closed by an ``atexit`` hook.
"""
from __future__ import annotations

import atexit
import select
import threading
import time
import weakref
from typing import Callable, Iterable, Mapping

from hil import epuck_codec as C
from hil.link_dialects import (LINK_DEFAULTS, MAX_STEPS_PER_S, PROTOCOLS, EpuckProtocol,  # noqa: F401 (API)
                               check_protocol, dialect_for)
from hil.link_exchange import RequestReply
from hil.link_hub import CALL, IDLE, LinkHub, LinkTask, deferred_wakes, run_here
from hil.link_state import (LINK_STATUSES, ConfirmMode, IoMode, JobKind, LinkOptions, LinkState,  # noqa: F401
                            LinkStatus, WakePipe, percentile_ms)
from hil.link_transport import (LOOPBACK_URL, PYSERIAL_SCHEMES, LinkError, LinkTimeout,  # noqa: F401
                                MockTransport, SerialTransport, Transport, TransportKind, check_url,
                                close_quietly, connector, drain_pipe)
from hil.link_wifi import WifiStream

__all__ = ["EpuckLink", "LinkGroup", "open_link", "open_loopback_link", "check_url", "check_protocol",
           "LinkError", "LinkTimeout", "Transport", "SerialTransport", "MockTransport", "TransportKind",
           "EpuckProtocol", "IoMode", "ConfirmMode", "LinkStatus", "LinkOptions", "LOOPBACK_URL",
           "PROTOCOLS", "LINK_STATUSES", "MAX_STEPS_PER_S", "LINK_DEFAULTS", "PYSERIAL_SCHEMES"]
_percentile_ms = percentile_ms          # the old private name (kept for callers)
_OPEN_LINKS: "weakref.WeakSet[EpuckLink]" = weakref.WeakSet()
_WIFI_FRAMING = "wifi"                  # a virtual robot's framing attribute for WiFi


def _option(name: str) -> property:
    return property(lambda self: getattr(self.options, name), doc=f"LinkOptions.{name}")


# ===================================================================== link
class EpuckLink:
    """One robot's link: a worker owning the transport (see module doc).

    ``connect`` is a zero-argument callable returning a fresh
    :class:`Transport`; it is called again on every reconnection.  Options
    (``timeout_s``, ``keepalive_s``, ``command_ttl_s``, ``io``, ...) are
    keyword arguments, resolved with the protocol's defaults into
    :class:`~hil.link_state.LinkOptions`.

    The conversation objects (:mod:`hil.link_exchange`, :mod:`hil.link_wifi`)
    use the link as their host: ``tr`` (the open port or None), ``st`` (the
    shared :class:`~hil.link_state.LinkState`), ``open()``, ``lose(err)``,
    ``release()``."""

    timeout_s = _option("timeout_s")
    keepalive_s = _option("keepalive_s")
    confirm_timeout_s = _option("confirm_timeout_s")
    confirm = _option("confirm")
    backoff_initial_s = _option("backoff_initial_s")
    backoff_max_s = _option("backoff_max_s")
    battery_poll_s = _option("battery_poll_s")
    max_retries = _option("max_retries")
    max_steps_per_s = _option("max_steps_per_s")
    command_ttl_s = _option("command_ttl_s")
    inline = _option("inline")
    io = _option("io")

    def __init__(self, name: str, protocol: str, connect: Callable[[], Transport], *,
                 url: str = "", **options) -> None:
        kind = check_protocol(protocol)
        self.protocol = kind.value              # plain strings in the public figures
        self.options = LinkOptions.resolve(kind, url, **options)
        self.name, self.url = name, url
        self._connect = connect
        self.dialect = dialect_for(kind)
        self.st = LinkState(self.options)
        if not self.inline:                     # an inline link's caller is its worker
            self.st.wake = self._wake
        self.tr: Transport | None = None
        # e-puck2 WiFi (threaded worker): the sensor stream is read continuously
        self.streaming = kind is EpuckProtocol.EPUCK2_WIFI and not self.inline
        self.conversation = WifiStream(self) if self.streaming else RequestReply(self)
        self._task: LinkTask | None = None
        self._thread = None
        self._done = threading.Event()
        self._inline_lock = threading.RLock()   # one exchange at a time (e-stop from another thread)
        self._next_connect_t = 0.0
        self._wake_pipe = WakePipe() if self.io is IoMode.THREAD else None
        _OPEN_LINKS.add(self)
        if self.inline:
            # No worker: every command is one exchange in the caller's thread.
            # For in-process loopback in simulated time (lockstep): the same
            # bytes and codecs, without a thread hand-off per robot per tick.
            self._sync(self.conversation.connect())
        elif self.io is IoMode.HUB:
            # the conversation runs on the shared I/O thread (hil.link_hub)
            self._task = LinkHub.start(LinkTask(self._run_g(), self._current_transport, self._task_ended))
        else:
            self._thread = threading.Thread(target=self._run, name=f"epuck-link-{name}", daemon=True)
            self._thread.start()

    # ------------------------------------------------------------ caller API
    @property
    def state(self) -> str:
        return self.st.status.value

    @property
    def estopped(self) -> bool:
        return self.st.estopped

    def check_speeds(self, left_steps_per_s, right_steps_per_s) -> tuple[int, int]:
        """The codec's choke point with this link's firmware limit (raises on
        a non-finite or out-of-range value; see ``epuck_codec.check_wheel_steps``)."""
        return C.check_wheel_steps(left_steps_per_s, right_steps_per_s, self.options.max_steps_per_s)

    def command_speeds(self, left_steps_per_s, right_steps_per_s) -> int:
        """Hand wheel speeds to the worker (latest wins); never blocks.

        Returns a sequence number for :meth:`wait_acked`, or 0 when the
        command is refused (link not connected, e-stopped or closing)."""
        # the only door a drive command has into the link: the worker encodes
        # exactly the two ints this check returned, nothing else
        left, right = self.check_speeds(left_steps_per_s, right_steps_per_s)
        return self._hand_over_checked(left, right)

    def _hand_over_checked(self, left: int, right: int) -> int:
        """:meth:`command_speeds` after its check (``left``, ``right``: what
        :meth:`check_speeds` returned); :meth:`LinkGroup.send_all` checks every
        robot first and hands over through here, so each value is checked once."""
        inline = self.options.inline
        if inline and self.tr is None:
            self._inline_reconnect()
        st = self.st
        with st.lock:
            if not st.accepts_commands() or st.estopped:
                st.count["refused_commands"] += 1
                return 0
            seq = st.hand_over(JobKind.DRIVE, left, right)
        if inline:
            self._pump()
        return seq

    def _wake(self) -> None:
        # caller holds the state's cv (the pipe is closed under it)
        if self._task is not None:
            self._task.wake()
        elif self._wake_pipe is not None:
            self._wake_pipe.signal()

    def _pump(self) -> None:
        """Inline links: run the pending job now, in the caller's thread."""
        if not self.options.inline:
            return
        with self._inline_lock:
            with self.st.lock:
                job, self.st.pending = self.st.pending, None
            if job is not None and self.tr is not None:
                self.conversation.run_inline(job)

    def _inline_reconnect(self) -> None:
        """Inline links: reopen a lost port, at most once per back-off period."""
        if self.tr is None and not self.st.closing and time.monotonic() >= self._next_connect_t:
            if not self._sync(self.conversation.connect()):
                self._next_connect_t = time.monotonic() + self.backoff_initial_s

    def _request_stop(self) -> int:
        # caller holds the state's cv
        return self.st.hand_over(JobKind.STOP) if self.st.accepts_commands() else 0

    def request_stop(self) -> int:
        """Hand a stop to the worker (latest wins); sequence number or 0."""
        with self.st.cv:
            seq = self._request_stop()
        self._pump()
        return seq

    def stop(self, wait_ack: bool = True, timeout_s: float = 0.5) -> bool:
        """Stop the robot.  With ``wait_ack`` wait for the acknowledgement.

        Returns True once acknowledged (False when not waiting, on timeout, or
        when the link is down -- its reconnection sends a stop first anyway)."""
        seq = self.request_stop()
        if not seq or not wait_ack:
            return False
        return self.wait_acked(seq, timeout_s)

    def estop(self) -> int:
        """Latched stop from any thread: stop now, refuse drives until released.
        Returns the stop's sequence number (0: not handed over, the link is down;
        its reconnection sends a stop first)."""
        with self.st.cv:
            self.st.estopped = True
            seq = self._request_stop()
        self._pump()
        return seq

    def release_estop(self) -> None:
        with self.st.cv:
            self.st.estopped = False

    def wait_acked(self, seq: int, timeout_s: float) -> bool:
        """Wait until command ``seq`` (or a later one) is acknowledged, the
        link is marked lost, or ``timeout_s`` passes; True if acknowledged."""
        st = self.st
        if not seq:
            return False
        if st.acked_seq >= seq:             # already acknowledged (inline links): no lock needed,
            return True                     # the counter only grows
        with st.cv:
            st.ack_waiters += 1             # acked() notifies only while someone waits here
            try:
                st.cv.wait_for(lambda: st.acked_seq >= seq or st.failed_seq >= seq
                               or st.status == LinkStatus.CLOSED, timeout_s)
            finally:
                st.ack_waiters -= 1
            return st.acked_seq >= seq

    def wait_connected(self, timeout_s: float) -> bool:
        st = self.st
        with st.cv:
            return st.cv.wait_for(lambda: st.status in (LinkStatus.CONNECTED, LinkStatus.CLOSED),
                                  timeout_s) and st.status == LinkStatus.CONNECTED

    def health(self) -> dict:
        """Figures for the status page (latencies in ms)."""
        with self.st.cv:
            now = time.monotonic()
            stream = self.conversation.health(now) if self.streaming else {}
            return dict(name=self.name, protocol=self.protocol, url=self.url, io=self.io.value,
                        **self.st.figures(now), **stream, **self.st.count)

    def latest_state(self) -> tuple[float, C.SensorPacket] | None:
        """e-puck2 WiFi: (arrival ``time.monotonic``, latest sensor packet) or None."""
        if not self.streaming:
            return None
        with self.st.cv:
            c = self.conversation
            return None if c.latest is None else (c.latest_t, c.latest)

    def recent_writes(self) -> list[tuple[float, float]]:
        """(command handed over, bytes written) ``time.monotonic`` pairs of the
        last drive/stop commands -- for benches and status pages."""
        return list(self.st.writes)

    def close(self, timeout_s: float = 1.0, wait: bool = True) -> None:
        """Stop the robot, close the port, end the worker."""
        st = self.st
        with st.cv:
            if self.inline and st.status == LinkStatus.CLOSED:
                return
            st.closing = True
            st.pending = None
            st.cv.notify_all()
            self._wake()
        if self.inline:
            self._sync(self.conversation.shutdown())
        elif wait:
            self.join(timeout_s)

    def join(self, timeout_s: float = 1.0) -> None:
        if self._thread is not None and threading.current_thread() is not self._thread:
            self._thread.join(timeout_s)
        elif self._task is not None and not self._task.in_hub():
            self._done.wait(timeout_s)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self) -> str:
        return f"<EpuckLink {self.name} {self.protocol} {self.url or ''} {self.st.status}>"

    # --------------------------------------------------------------- worker
    # The conversation with the robot is written as generators that yield what
    # they wait for (hil.link_hub: READ, IDLE, CALL).  A driver runs them: the
    # link's own thread (io="thread"), the caller's thread (inline links), or
    # the shared I/O hub (io="hub"), which waits on every link's port at once.
    def _sync(self, gen):
        """Run a worker generator to its end in this thread."""
        return run_here(gen, self._read, self._idle)

    def _run(self) -> None:                 # io="thread": the link's own worker thread
        self._sync(self._run_g())

    def _current_transport(self):
        return self.tr

    def _task_ended(self, err: BaseException | None) -> None:
        """io="hub": the conversation finished (or crashed, after its stop)."""
        if err is not None:
            import traceback
            self.st.last_error = f"worker crashed: {err!r}"
            traceback.print_exception(type(err), err, err.__traceback__)
        if self.st.status != LinkStatus.CLOSED:   # crashed before its own release
            self.release()
        self._done.set()

    def _run_g(self):
        """The worker: (re)connect with back-off, then one step after another
        until closed; stop the robot on the way out, whatever happened."""
        conv = self.conversation
        backoff = self.backoff_initial_s
        try:
            while not self.st.closing:
                if self.tr is None:
                    if (yield from conv.connect()):
                        backoff = self.backoff_initial_s
                        continue
                    yield from self._sleep(backoff)
                    backoff = min(backoff * 2, self.backoff_max_s)
                    continue
                yield from conv.step()
        except BaseException as e:          # a bug must not leave a robot driving
            self.st.last_error = f"worker crashed: {e!r}"
            raise
        finally:
            yield from conv.shutdown()

    def _sleep(self, seconds: float):
        deadline = time.monotonic() + seconds
        while not self.st.closing:
            left = deadline - time.monotonic()
            if left <= 0:
                return
            yield (IDLE, left)

    def _idle(self, timeout_s: float | None) -> None:
        """io="thread": wait for a wake-up (the pipe is written on every
        command and on close) or ``timeout_s``."""
        pipe = self._wake_pipe
        if pipe is None:                     # inline: nobody else to wait for
            return
        try:
            select.select([pipe.r], [], [], timeout_s)
            drain_pipe(pipe.r)
        except (OSError, ValueError):
            pass

    def _read(self, timeout_s: float) -> bytes:
        """Thread and inline links: what arrived within ``timeout_s``; returns
        early (maybe b"") when woken by a new command."""
        tr, pipe = self.tr, self._wake_pipe
        rw = getattr(tr, "read_wake", None)
        if rw is not None and pipe is not None:
            return rw(timeout_s, pipe.r)
        if pipe is not None:                   # no wake-up on this transport: short slices
            return tr.read(min(timeout_s, 0.003))
        return tr.read(timeout_s)

    def open(self):
        """Open the port (blocking: on the hub this runs in a helper thread);
        False when it failed (the link is then lost)."""
        try:
            tr = yield (CALL, self._connect)
        except Exception as e:
            self.st.lost("errors", f"open failed: {e}")
            return False
        self.tr = tr
        if self.io is IoMode.HUB and hasattr(tr, "buffer_writes"):
            tr.buffer_writes = True          # the hub never waits for one port's writes
        return True

    def _close_transport(self, tr) -> None:
        """Close a port.  On the hub in a helper thread: closing a tty with
        unsent output can wait for it (up to the tty's closing_wait, 30 s), and
        the hub must not stop serving the other links meanwhile."""
        if tr is None:
            return
        if self.io is IoMode.HUB:
            threading.Thread(target=close_quietly, args=(tr,), name="epuck-link-close",
                             daemon=True).start()
        else:
            close_quietly(tr)

    def release(self) -> None:
        """Worker exit (after the final stop): close the port and the wake-up
        pipe, mark the link closed."""
        tr, self.tr = self.tr, None
        self._close_transport(tr)
        st = self.st
        with st.cv:                     # _wake() writes under the same lock
            if self._wake_pipe is not None:
                self._wake_pipe.close()
                self._wake_pipe = None
            st.status = LinkStatus.CLOSED
            st.cv.notify_all()
        _OPEN_LINKS.discard(self)
        self._done.set()

    def lose(self, err: Exception) -> None:
        """Mark the link lost, write a last stop on the old port, close it
        (the worker reopens it with back-off)."""
        self.st.lost("timeouts" if isinstance(err, LinkTimeout) else "errors", str(err))
        tr, self.tr = self.tr, None         # stop writing: close, reopen later
        if tr is not None:
            try:                            # no reply is awaited, but the robot may still hear a stop
                tr.write(self.dialect.stop().request)   # (lost replies; a port that cannot reopen);
            except Exception:                           # non-blocking on the hub
                pass
        self._close_transport(tr)


# ================================================================= factories
_TRANSPORT_OPTS = ("baudrate", "write_timeout_s", "require_exists")


def open_link(url: str, protocol: str, name: str, *, robot=None, **opts) -> EpuckLink:
    """Open a link to a robot at ``url`` (device path, ``socket://host:port``,
    pty path; or :data:`LOOPBACK_URL` with ``robot=`` a virtual robot).

    Transport options: ``baudrate`` (115200), ``write_timeout_s`` (0.1),
    ``require_exists`` (True: a missing device path is an error now).  Link
    options: see :class:`EpuckLink` (``timeout_s``, ``backoff_initial_s``,
    ``backoff_max_s``, ``keepalive_s``, ``max_steps_per_s``, ``io``).  Returns at once;
    the worker connects in the background (see ``state`` / ``wait_connected``)."""
    check_protocol(protocol)
    if url == LOOPBACK_URL:
        if robot is None:
            raise ValueError(f"open_link({LOOPBACK_URL!r}, ...) needs robot=<VirtualEpuck>")
        return open_loopback_link(robot, protocol, name, **opts)
    t_opts = {k: opts.pop(k) for k in _TRANSPORT_OPTS if k in opts}
    check_url(url, t_opts.pop("require_exists", True))
    return EpuckLink(name, protocol, connector(url, **t_opts), url=url, **opts)


def open_loopback_link(robot, protocol: str, name: str, **opts) -> EpuckLink:
    """Link to an in-process virtual robot (``robot.open_loopback()`` gives the
    port); the bytes still go through both sides' codecs."""
    protocol = check_protocol(protocol)
    if not callable(getattr(robot, "open_loopback", None)):
        raise TypeError(f"a loopback link needs an object with open_loopback(), got {robot!r}")
    framing = getattr(robot, "framing", None)
    if framing is not None and (framing == _WIFI_FRAMING) != (protocol is EpuckProtocol.EPUCK2_WIFI):
        raise ValueError(f"protocol {protocol!r} does not match the virtual robot's "
                         f"{getattr(robot, 'protocol', framing)!r}")
    return EpuckLink(name, protocol, robot.open_loopback, url=LOOPBACK_URL, **opts)


# ===================================================================== group
class LinkGroup:
    """All robots' links of a trial, addressed by name."""

    def __init__(self, links: Iterable[EpuckLink] | Mapping[str, EpuckLink]) -> None:
        items = links.values() if isinstance(links, Mapping) else links
        self._closing = False           # set by close(): closed links are then not "lost"
        self.links: dict[str, EpuckLink] = {}
        for link in items:
            if link.name in self.links:
                raise ValueError(f"two links are named {link.name!r}")
            self.links[link.name] = link
        # a link's driver is fixed when it is made: only hub links need the
        # one deferred wake-up per tick
        self._hub = any(link.io is IoMode.HUB for link in self.links.values())

    def __getitem__(self, name: str) -> EpuckLink:
        return self.links[name]

    def __iter__(self):
        return iter(self.links.values())

    def __len__(self) -> int:
        return len(self.links)

    def _default_wait(self) -> float:
        return 2 * max((l.timeout_s for l in self), default=0.05) + 0.05

    def send_all(self, commands: Mapping[str, tuple], wait: bool = False,
                 timeout_s: float | None = None) -> dict[str, bool] | None:
        """Hand every robot its (left, right) steps/s.

        ``wait=False``: returns at once (None).  ``wait=True`` (lockstep):
        returns when each command is acknowledged or its link is lost/refused,
        as {name: acknowledged}."""
        links = self.links
        unknown = [n for n in commands if n not in links]
        if unknown:
            raise KeyError(f"no link named {unknown} (known: {sorted(links)})")
        # every command is checked before any is sent: a refused value
        # (UnsafeWheelCommand) leaves no robot with half a tick's commands
        checked = []
        for n, (l, r) in commands.items():
            link = links[n]
            try:
                checked.append((n, link, *link.check_speeds(l, r)))
            except (TypeError, ValueError) as e:
                raise type(e)(f"robot {n}: {e}") from None
        if self._hub:
            with deferred_wakes():      # hub links: one wake-up for the whole tick
                seqs = [(n, link, link._hand_over_checked(l, r)) for n, link, l, r in checked]
        else:
            seqs = [(n, link, link._hand_over_checked(l, r)) for n, link, l, r in checked]
        if not wait:
            return None
        deadline = time.monotonic() + (self._default_wait() if timeout_s is None else timeout_s)
        return {n: link.wait_acked(s, max(0.0, deadline - time.monotonic())) for n, link, s in seqs}

    def stop_all(self, wait_ack: bool = True, timeout_s: float = 0.5) -> dict[str, bool]:
        """Stop every robot; {name: acknowledged}."""
        with deferred_wakes():
            seqs = {link.name: link.request_stop() for link in self}
        if not wait_ack:
            return {n: False for n in seqs}
        deadline = time.monotonic() + timeout_s
        return {n: self.links[n].wait_acked(s, max(0.0, deadline - time.monotonic()))
                for n, s in seqs.items()}

    def estop(self) -> None:
        """Latched stop of every robot, from any thread; returns at once."""
        with deferred_wakes():
            for link in self:
                link.estop()

    def release_estop(self) -> None:
        for link in self:
            link.release_estop()

    def lost(self) -> list[str]:
        """Links that cannot carry commands: lost, or closed under a running
        trial (a crashed worker stopped its robot and ended)."""
        lost, closed = LinkStatus.LOST, (LinkStatus.CLOSED if not self._closing else None)
        return [n for n, l in self.links.items() if l.st.status is lost or l.st.status is closed]

    def states(self) -> dict[str, str]:
        return {n: l.state for n, l in self.links.items()}

    def health(self) -> dict[str, dict]:
        return {n: l.health() for n, l in self.links.items()}

    def wait_connected(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        return all(l.wait_connected(max(0.0, deadline - time.monotonic())) for l in self)

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop and close every link (in parallel)."""
        self._closing = True
        for link in self:
            link.close(wait=False)
        deadline = time.monotonic() + timeout_s
        for link in self:
            link.join(max(0.0, deadline - time.monotonic()))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@atexit.register
def _close_open_links() -> None:
    links = list(_OPEN_LINKS)
    for link in links:
        link.close(wait=False)
    for link in links:
        link.join(1.0)
