"""Robot links: e-puck protocols over pyserial transports, one worker per robot
(all on one shared I/O thread by default).

Public API (what the trial runner uses)::

    link = open_link(url, protocol, name, **opts)        # url: /dev/rfcomm0, COM5,
                                                          #   socket://host:port, a pty path
    link = open_loopback_link(virtual_robot, protocol, name, **opts)   # in-process
    # (open_link("loopback", protocol, name, robot=virtual_robot) is the same)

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

``protocol`` is one of :data:`PROTOCOLS`:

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
  command applied when the step counters of two later packets move as the
  command says (``confirm="state"``; ``"packet"`` = the first packet after
  the write, for lockstep robots that answer each request once), re-sends a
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
import collections
import math
import os
import select
import threading
import time
import weakref
from dataclasses import dataclass
from typing import Callable, Iterable, Mapping, Protocol

import serial

from hil import epuck_codec as C
from hil.device_policy import check_port_at_open
from hil.link_hub import CALL, IDLE, READ, Hub, Task, deferred_wakes, run_here

PROTOCOLS = ("epuck1-text", "epuck1-binary", "epuck2", "epuck2-wifi")
STATES = ("connecting", "connected", "lost", "closed")
MAX_STEPS_PER_S = {"epuck1-text": 1000, "epuck1-binary": 1000, "epuck2": 1100,
                   "epuck2-wifi": 1100}
PYSERIAL_SCHEMES = ("socket", "rfc2217", "loop", "spy", "alt", "hwgrep")

# Per-protocol timing defaults (a robot's lab configuration may override them,
# see hil.lab_config.LinkTimingModel).  Reasoning:
# * Bluetooth (e-puck1 SPP, e-puck2 through its ESP32): round trips of 30-70 ms
#   are ordinary and stalls of a few hundred ms happen (GCtronic's own ROS
#   driver reads with a 10 s timeout "because of Bluetooth delays"); measured
#   against a double with a 66 ms sensor period, 50 ms gave 5 reconnects in
#   8 s, 0.2 s none.  0.5 s is 7x the ordinary p99 and still notices a dead
#   robot within five 10 Hz ticks (and the deadman, command_ttl_s, is 0.5 s).
#   The transport is reliable (RFCOMM): a late reply is waited for, never
#   re-requested, so waiting longer cannot desynchronise.
# * WiFi (e-puck2): the robot streams a sensor packet every 15-66 ms; the
#   link is lost when no packet came for 0.5 s (8-30 missed packets); a
#   command whose effect the stream has not shown within 0.3 s is re-sent.
# * keep-alive: with no command for 0.5 s the worker polls (battery; WiFi:
#   the last speeds), so a silent drop is noticed without commands.
LINK_DEFAULTS = {
    "epuck1-text": dict(timeout_s=0.5, keepalive_s=0.5),
    "epuck1-binary": dict(timeout_s=0.5, keepalive_s=0.5),
    "epuck2": dict(timeout_s=0.5, keepalive_s=0.5),
    "epuck2-wifi": dict(timeout_s=0.5, keepalive_s=0.5, confirm_timeout_s=0.3),
}
_UNSET = object()


class LinkError(Exception):
    """A transport failed or the robot did not answer."""


class LinkTimeout(LinkError):
    """No acknowledgement within the link's timeout."""


# ================================================================ transports
class Transport(Protocol):
    """What a link needs from a byte pipe (pyserial port, in-process loopback)."""

    def write(self, data: bytes) -> None: ...

    def read(self, timeout_s: float) -> bytes: ...   # what arrived within timeout_s (maybe b"")

    def discard_input(self) -> int: ...

    def close(self) -> None: ...


def check_url(url: str, require_exists: bool = True) -> str:
    """Validate a link URL; return it.  Raises ValueError with the reason."""
    if not isinstance(url, str) or not url.strip():
        raise ValueError(f"link URL must be a non-empty string, got {url!r}")
    if url == "loopback":
        raise ValueError("url 'loopback' needs a virtual robot: use "
                         "open_loopback_link(robot, protocol, name) or "
                         "open_link('loopback', protocol, name, robot=robot)")
    if "://" in url:
        scheme, rest = url.split("://", 1)
        if scheme not in PYSERIAL_SCHEMES:
            raise ValueError(f"unsupported URL scheme {scheme!r} in {url!r}; use a device "
                             f"path, a pty path or one of {[s + '://' for s in PYSERIAL_SCHEMES]}")
        if scheme == "socket":
            hostport = rest.split("?", 1)[0].rstrip("/")
            host, _, port = hostport.rpartition(":")
            if not host or not port.isdigit() or not 0 < int(port) < 65536:
                raise ValueError(f"bad socket URL {url!r}: expected socket://HOST:PORT "
                                 "(e.g. socket://192.168.1.20:1000)")
        return url
    if require_exists and url.startswith("/") and not os.path.exists(url):
        raise ValueError(f"no such device {url!r} (for Bluetooth run `rfcomm bind` first)")
    return url


class SerialTransport:
    """A pyserial port (``serial.serial_for_url``) as a link transport.

    pyserial opens and configures the port (device path, pty, ``socket://``,
    ...).  Where the port has a non-blocking file descriptor (POSIX ports and
    ``socket://``) the byte I/O then goes straight to it with ``select`` /
    ``os.read`` / ``os.write`` (fewer system calls per exchange than pyserial's
    own ``read``/``write``); elsewhere (Windows COM ports) pyserial's
    ``write`` and ``in_waiting``/``read`` are used."""

    def __init__(self, url: str, *, baudrate: int = 115200, write_timeout_s: float = 0.1,
                 **serial_kwargs) -> None:
        self.url = url
        self.write_timeout_s = write_timeout_s
        try:
            self._port = serial.serial_for_url(check_port_at_open(url), baudrate=baudrate, timeout=0,
                                               write_timeout=write_timeout_s, **serial_kwargs)
        except (serial.SerialException, ValueError, OSError) as e:
            raise LinkError(f"cannot open {url!r}: {e}") from e
        self._fd = None
        # io="hub" links: writes never wait; what the OS does not take now is
        # kept here and flushed by the hub when the port is writable
        self.buffer_writes = False
        self._out = bytearray()
        self._out_t = 0.0
        try:
            fd = self._port.fileno()
            if isinstance(fd, int) and not os.get_blocking(fd):
                self._fd = fd
                self._is_tty = os.isatty(fd)   # raw tty: read() -> b"" means "no data"
        except Exception:
            self._fd = None

    def _err(self, what: str, e: Exception) -> LinkError:
        return LinkError(f"{what} {self.url!r} failed: {e}")

    def write(self, data: bytes) -> None:
        if self._fd is None:
            try:
                self._port.write(data)
            except (serial.SerialException, OSError, ValueError) as e:
                raise self._err("write to", e) from e
            return
        if self.buffer_writes:
            self._write_buffered(data)
            return
        view = memoryview(data)
        deadline = time.monotonic() + self.write_timeout_s
        try:
            while view:
                try:
                    n = os.write(self._fd, view)
                    view = view[n:]
                    continue
                except BlockingIOError:
                    pass
                left = deadline - time.monotonic()
                if left <= 0:
                    raise LinkTimeout(f"write to {self.url!r} timed out")
                select.select([], [self._fd], [], left)
        except OSError as e:
            raise self._err("write to", e) from e

    def _write_buffered(self, data: bytes) -> None:
        if self._out:
            self._out += data
            self.flush()
            return
        try:
            n = os.write(self._fd, data)
        except BlockingIOError:
            n = 0
        except OSError as e:
            raise self._err("write to", e) from e
        if n < len(data):
            self._out += data[n:]
            self._out_t = time.monotonic()

    def fileno(self) -> int | None:
        """The non-blocking descriptor (None: pyserial does the I/O)."""
        return self._fd

    def out_deadline(self) -> float | None:
        """Buffered writes: when the oldest unwritten byte times out (None: nothing buffered)."""
        return self._out_t + self.write_timeout_s if self._out else None

    def flush(self) -> None:
        """Buffered writes: hand the OS what it takes; LinkTimeout when bytes
        have waited longer than the write timeout."""
        if not self._out:
            return
        try:
            n = os.write(self._fd, self._out)
        except BlockingIOError:
            n = 0
        except OSError as e:
            raise self._err("write to", e) from e
        del self._out[:n]
        if self._out and time.monotonic() - self._out_t > self.write_timeout_s:
            raise LinkTimeout(f"write to {self.url!r} timed out")

    def read(self, timeout_s: float) -> bytes:
        try:
            if self._fd is not None:
                r, _, _ = select.select([self._fd], [], [], max(0.0, timeout_s))
                if not r:
                    return b""
                try:
                    data = os.read(self._fd, 65536)
                except BlockingIOError:
                    return b""
                if not data:
                    raise LinkError(f"{self.url!r} disconnected")
                return data
            deadline = time.monotonic() + max(0.0, timeout_s)
            while True:
                n = self._port.in_waiting
                if n:
                    return self._port.read(n)
                if time.monotonic() >= deadline:
                    return b""
                time.sleep(0.0005)
        except LinkError:
            raise
        except (serial.SerialException, OSError, ValueError, TypeError) as e:
            raise self._err("read from", e) from e

    def read_wake(self, timeout_s: float, wake_fd: int) -> bytes:
        """Like :meth:`read`, but return early (maybe with b"") when ``wake_fd``
        becomes readable (a new command for the worker)."""
        if self._fd is None:
            return self.read(min(timeout_s, 0.002))
        try:
            r, _, _ = select.select([self._fd, wake_fd], [], [], max(0.0, timeout_s))
        except OSError as e:
            raise self._err("read from", e) from e
        if wake_fd in r:
            try:
                while os.read(wake_fd, 4096):
                    pass
            except (BlockingIOError, OSError):
                pass
        if self._fd in r:
            return self.read(0.0)
        return b""

    def discard_input(self) -> int:
        """Drop whatever has arrived (stale replies, banners); bytes dropped."""
        try:
            if self._fd is not None:
                n = 0
                while True:
                    try:
                        data = os.read(self._fd, 65536)
                    except BlockingIOError:
                        return n
                    if not data:
                        if self._is_tty:
                            return n
                        raise LinkError(f"{self.url!r} disconnected")
                    n += len(data)
            n = self._port.in_waiting
            self._port.reset_input_buffer()
            return n
        except LinkError:
            raise
        except (serial.SerialException, OSError, ValueError, TypeError) as e:
            raise self._err("flush of", e) from e

    def close(self) -> None:
        try:
            self._port.close()
        except Exception:
            pass


# ================================================================== dialects
@dataclass
class _Exchange:
    request: bytes
    chain: list | None                      # binary chain (decoder expectation)
    accept: Callable[[object], str | None]  # reply -> "ack" | "retry" | None


class _TextDialect:
    # the decoder tolerates stale bytes (noise lines), so input is drained right
    # after each acknowledgement, off the send path; binary e-puck1 detects stale
    # bytes by the speed echo.  e-puck2 packets cannot tell: drain before writing.
    drain_before_write = False

    def new_decoder(self):
        return C.TextReplyDecoder()

    def begin(self, decoder, ex: _Exchange) -> None:
        decoder.reset()

    def more(self, decoder, ex: _Exchange) -> None:
        """A request written while earlier ones still await their replies."""

    @staticmethod
    def answers(rep) -> bool:
        """Whether ``rep`` is some request's reply (not a banner or stray bytes)."""
        return not isinstance(rep, (C.Banner, C.Stray))

    @staticmethod
    def _ack(letter):
        def accept(rep):
            if isinstance(rep, C.Ack) and rep.letter == letter:
                return "ack"
            return "retry" if isinstance(rep, C.NotFound) else None
        return accept

    def drive(self, left: int, right: int) -> _Exchange:
        return _Exchange(C.encode_text_command(C.SetSpeed(left, right)), None, self._ack("d"))

    def stop(self) -> _Exchange:
        return _Exchange(C.encode_text_command(C.Stop()), None, self._ack("s"))

    def poll(self, speeds) -> _Exchange:
        return _Exchange(C.encode_text_command(C.GetBattery()), None,
                         lambda rep: "ack" if isinstance(rep, C.Battery) else
                         ("retry" if isinstance(rep, C.NotFound) else None))


_GET_SPEED = C.GetSpeed()                   # immutable: one instance serves every chain


class _BinaryDialect:
    drain_before_write = False

    def new_decoder(self):
        return C.BinaryReplyDecoder()

    def begin(self, decoder, ex: _Exchange) -> None:
        decoder.reset()
        decoder.expect(ex.chain)

    def more(self, decoder, ex: _Exchange) -> None:
        decoder.expect(ex.chain)

    @staticmethod
    def answers(rep) -> bool:
        return True

    @staticmethod
    def _chain_ex(chain, accept) -> _Exchange:
        return _Exchange(C.encode_binary_chain(chain), chain, accept)

    def drive(self, left: int, right: int) -> _Exchange:
        def accept(rep):                    # the speed echo must be exactly the command
            return "ack" if type(rep) is C.Speeds and rep.left == left and rep.right == right else "retry"
        return self._chain_ex([C.SetSpeed(left, right), _GET_SPEED], accept)

    def stop(self) -> _Exchange:
        return self.drive(0, 0)

    def poll(self, speeds) -> _Exchange:
        return self._chain_ex([C.GetBattery()],
                              lambda rep: "ack" if isinstance(rep, C.Battery) else None)


class _Epuck2Dialect(_BinaryDialect):
    drain_before_write = True

    def drive(self, left: int, right: int) -> _Exchange:
        chain = [C.SetActuators(C.Actuators(left=left, right=right)), C.GetSensors()]
        return self._chain_ex(chain, lambda rep: "ack" if isinstance(rep, C.SensorPacket) else None)


class _WifiDialect:
    drain_before_write = True

    def new_decoder(self):
        return C.WifiReplyDecoder()

    def begin(self, decoder, ex: _Exchange) -> None:
        decoder.reset()

    def drive(self, left: int, right: int) -> _Exchange:
        req = C.WifiRequest(C.WIFI_REQ_SENSORS, C.Actuators(left=left, right=right))
        return _Exchange(C.encode_wifi_request(req), None,
                         lambda rep: "ack" if isinstance(rep, C.SensorPacket) else None)

    def stop(self) -> _Exchange:
        return self.drive(0, 0)

    def poll(self, speeds) -> _Exchange:
        return self.drive(*speeds)       # every WiFi request carries the actuators


_DIALECTS = {"epuck1-text": _TextDialect, "epuck1-binary": _BinaryDialect,
             "epuck2": _Epuck2Dialect, "epuck2-wifi": _WifiDialect}


def check_protocol(protocol: str) -> str:
    if protocol not in _DIALECTS:
        raise ValueError(f"unknown e-puck protocol {protocol!r}; expected one of {list(PROTOCOLS)}")
    return protocol


def _percentile_ms(values, q: float) -> float | None:
    if not values:
        return None
    s = sorted(values)
    k = min(len(s) - 1, max(0, int(round(q * (len(s) - 1)))))
    return s[k] * 1000.0


_OPEN_LINKS: "weakref.WeakSet[EpuckLink]" = weakref.WeakSet()


# ===================================================================== link
class EpuckLink:
    """One robot's link: a worker thread owning the transport (see module doc).

    ``connect`` is a zero-argument callable returning a fresh
    :class:`Transport`; it is called again on every reconnection."""

    def __init__(self, name: str, protocol: str, connect: Callable[[], Transport], *,
                 url: str = "", timeout_s: float | None = None, backoff_initial_s: float = 0.05,
                 backoff_max_s: float = 1.0, keepalive_s=_UNSET,
                 max_steps_per_s: int | None = None, max_retries: int = 3,
                 history: int = 1000, inline: bool = False,
                 command_ttl_s: float | None = 0.5, battery_poll_s: float = 5.0,
                 confirm_timeout_s: float | None = None, confirm: str = "state",
                 io: str | None = None) -> None:
        check_protocol(protocol)
        defaults = LINK_DEFAULTS[protocol]
        if timeout_s is None:
            timeout_s = defaults["timeout_s"]
        if keepalive_s is _UNSET:
            keepalive_s = defaults["keepalive_s"]
        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be positive, got {timeout_s}")
        if confirm not in ("state", "packet"):
            raise ValueError(f"confirm must be 'state' or 'packet', got {confirm!r}")
        if io is None:      # the shared I/O hub where the port has a descriptor to select on:
            # device paths and socket://; other pyserial URLs (rfc2217://, loop://, ...) have
            # none, and their blocking writes would hold every other link on the hub
            io = "hub" if os.name == "posix" and (url.startswith("socket://") or "://" not in url) \
                and url != "loopback" else "thread"
        if io not in ("hub", "thread"):
            raise ValueError(f"io must be 'hub' or 'thread', got {io!r}")
        # e-puck2 WiFi (threaded worker): the sensor stream is read continuously
        self.streaming = protocol == "epuck2-wifi" and not inline
        self.confirm = confirm
        self.confirm_timeout_s = float(confirm_timeout_s or defaults.get("confirm_timeout_s", timeout_s))
        self.name = name
        self.protocol = protocol
        self.url = url
        self.timeout_s = float(timeout_s)
        self.backoff_initial_s = float(backoff_initial_s)
        self.backoff_max_s = float(backoff_max_s)
        self.keepalive_s = keepalive_s
        # With keep-alives on, the battery is also read at least this often while
        # commands flow (in the gap between two ticks), so health() stays fresh.
        self.battery_poll_s = float(battery_poll_s)
        self.max_retries = int(max_retries)
        self.max_steps_per_s = int(max_steps_per_s or MAX_STEPS_PER_S[protocol])
        self._connect = connect
        self._dialect = _DIALECTS[protocol]()
        self._decoder = self._dialect.new_decoder()
        self._cv = threading.Condition()
        self._state = "connecting"
        self._tr: Transport | None = None
        self._pending = None           # (kind, seq, left, right, t_enqueued)
        self._seq = 0
        self._acked_seq = 0
        self._failed_seq = 0
        self._closing = False
        self._estopped = False
        self._speeds = (0, 0)          # last acknowledged
        self._last_io = time.monotonic()
        self._rtt = _Ring(history)
        self._handoff = _Ring(history)
        self._writes: collections.deque = collections.deque(maxlen=history)
        self._dirty = True
        self._count = dict(exchanges=0, acked=0, timeouts=0, errors=0, reconnects=0,
                           retries=0, refused_commands=0, banners=0, not_found=0, stray=0,
                           discarded_bytes=0, stops_acked=0)
        self._battery_raw: int | None = None
        self._battery_t: float | None = None
        self._last_error = ""
        self._ever_connected = False
        # Deadman: a robot driving on a command older than this gets a stop
        # (a stalled control loop must not leave it driving).  None = off.
        self.command_ttl_s = command_ttl_s
        self._last_cmd_t = time.monotonic()
        self.inline = bool(inline)
        self.io = "inline" if self.inline else io
        self._task: Task | None = None
        self._thread = None
        self._done = threading.Event()
        self._inline_lock = threading.RLock()   # one exchange at a time (e-stop from another thread)
        self._next_connect_t = 0.0
        self._stream_t0 = time.monotonic()
        # stream state (e-puck2 WiFi): latest sensor packet and its arrival time
        self._latest: C.SensorPacket | None = None
        self._latest_t: float | None = None
        self._prev_pkt: tuple[float, tuple[int, int]] | None = None
        self._pkt_times: collections.deque = collections.deque(maxlen=64)
        self._outstanding: dict | None = None
        self._last_write_t = time.monotonic()
        self._last_req = (0, 0)
        self._wake_r = self._wake_w = None
        self._ex_job = None
        self._count["pipelined"] = 0
        if self.streaming:
            self._count.update(packets=0, confirmed=0, resent=0, superseded=0, skipped_bytes=0)
        if self.io == "thread":
            # the worker's reads return early when a command arrives, so a new
            # command is written at once, even while an earlier reply is awaited
            self._wake_r, self._wake_w = os.pipe()
            os.set_blocking(self._wake_r, False)
            os.set_blocking(self._wake_w, False)
        _OPEN_LINKS.add(self)
        if self.inline:
            # No worker: every command is one exchange in the caller's thread.
            # For in-process loopback in simulated time (lockstep): the same
            # bytes and codecs, without a thread hand-off per robot per tick.
            self._sync(self._connect_once())
        elif self.io == "hub":
            # the conversation runs on the shared I/O thread (hil.link_hub)
            self._task = Hub.start(Task(self._run_g(), self._current_transport, self._task_ended))
        else:
            self._thread = threading.Thread(target=self._run, name=f"epuck-link-{name}", daemon=True)
            self._thread.start()

    # ------------------------------------------------------------ caller API
    @property
    def state(self) -> str:
        return self._state

    def check_speeds(self, left_steps_per_s, right_steps_per_s) -> tuple[int, int]:
        """The codec's choke point with this link's firmware limit (raises on
        a non-finite or out-of-range value; see ``epuck_codec.check_wheel_steps``)."""
        return C.check_wheel_steps(left_steps_per_s, right_steps_per_s, self.max_steps_per_s)

    def command_speeds(self, left_steps_per_s, right_steps_per_s) -> int:
        """Hand wheel speeds to the worker (latest wins); never blocks.

        Returns a sequence number for :meth:`wait_acked`, or 0 when the
        command is refused (link not connected, e-stopped or closing)."""
        # the only door a drive command has into the link: the worker encodes
        # exactly the two ints this check returned, nothing else
        left, right = self.check_speeds(left_steps_per_s, right_steps_per_s)
        if self.inline:
            self._inline_reconnect()
        with self._cv:
            if self._state != "connected" or self._estopped or self._closing:
                self._count["refused_commands"] += 1
                return 0
            self._seq += 1
            self._last_cmd_t = time.monotonic()
            self._pending = ("drive", self._seq, left, right, self._last_cmd_t)
            self._cv.notify_all()
            self._wake()
            seq = self._seq
        self._pump()
        return seq

    def _wake(self) -> None:
        # caller holds self._cv (the pipe is closed under it)
        if self._task is not None:
            self._task.wake()
        elif self._wake_w is not None:
            try:
                os.write(self._wake_w, b"x")
            except (BlockingIOError, OSError):
                pass

    def _pump(self) -> None:
        """Inline links: run the pending job now, in the caller's thread."""
        if not self.inline:
            return
        with self._inline_lock:
            with self._cv:
                job, self._pending = self._pending, None
            if job is not None and self._tr is not None:
                self._sync(self._run_job(job))

    def _inline_reconnect(self) -> None:
        """Inline links: reopen a lost port, at most once per back-off period."""
        if self._tr is None and not self._closing and time.monotonic() >= self._next_connect_t:
            if not self._sync(self._connect_once()):
                self._next_connect_t = time.monotonic() + self.backoff_initial_s

    def _request_stop(self) -> int:
        # caller holds self._cv
        if self._state != "connected" or self._closing:
            return 0
        self._seq += 1
        self._pending = ("stop", self._seq, 0, 0, time.monotonic())
        self._cv.notify_all()
        self._wake()
        return self._seq

    def request_stop(self) -> int:
        """Hand a stop to the worker (latest wins); sequence number or 0."""
        with self._cv:
            seq = self._request_stop()
        self._pump()
        return seq

    def stop(self, wait_ack: bool = True, timeout_s: float = 0.5) -> bool:
        """Stop the robot.  With ``wait_ack`` wait for the acknowledgement.

        Returns True once acknowledged (False when not waiting, on timeout, or
        when the link is down -- its reconnection sends a stop first anyway)."""
        with self._cv:
            seq = self._request_stop()
        self._pump()
        if not seq or not wait_ack:
            return False
        return self.wait_acked(seq, timeout_s)

    def estop(self) -> None:
        """Latched stop from any thread: stop now, refuse drives until released."""
        with self._cv:
            self._estopped = True
            self._request_stop()
        self._pump()

    def release_estop(self) -> None:
        with self._cv:
            self._estopped = False

    @property
    def estopped(self) -> bool:
        return self._estopped

    def wait_acked(self, seq: int, timeout_s: float) -> bool:
        """Wait until command ``seq`` (or a later one) is acknowledged, the
        link is marked lost, or ``timeout_s`` passes; True if acknowledged."""
        if not seq:
            return False
        if self._acked_seq >= seq:          # already acknowledged (inline links): no lock needed,
            return True                     # the counter only grows
        with self._cv:
            self._cv.wait_for(lambda: self._acked_seq >= seq or self._failed_seq >= seq
                              or self._state == "closed", timeout_s)
            return self._acked_seq >= seq

    def wait_connected(self, timeout_s: float) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: self._state in ("connected", "closed"),
                                     timeout_s) and self._state == "connected"

    def health(self) -> dict:
        """Figures for the status page (latencies in ms)."""
        with self._cv:
            now = time.monotonic()
            return dict(name=self.name, protocol=self.protocol, url=self.url, io=self.io,
                        state=self._state, estopped=self._estopped,
                        latency_ms_median=_percentile_ms(self._rtt.values(), 0.5),
                        latency_ms_p99=_percentile_ms(self._rtt.values(), 0.99),
                        handoff_ms_median=_percentile_ms(self._handoff.values(), 0.5),
                        handoff_ms_p99=_percentile_ms(self._handoff.values(), 0.99),
                        battery_raw=self._battery_raw,
                        battery_age_s=None if self._battery_t is None else now - self._battery_t,
                        last_speeds=self._speeds, last_error=self._last_error,
                        timeout_s=self.timeout_s, **self._stream_health(now),
                        **self._count)

    def _stream_health(self, now: float) -> dict:
        # caller holds self._cv
        if not self.streaming:
            return {}
        ts = list(self._pkt_times)
        rate = (len(ts) - 1) / (ts[-1] - ts[0]) if len(ts) >= 2 and ts[-1] > ts[0] else None
        pkt = self._latest
        return dict(packet_rate_hz=rate,
                    state_age_s=None if self._latest_t is None else now - self._latest_t,
                    latest_steps=None if pkt is None else pkt.steps,
                    confirm_timeout_s=self.confirm_timeout_s)

    def latest_state(self) -> tuple[float, C.SensorPacket] | None:
        """e-puck2 WiFi: (arrival ``time.monotonic``, latest sensor packet) or None."""
        with self._cv:
            return None if self._latest is None else (self._latest_t, self._latest)

    def recent_writes(self) -> list[tuple[float, float]]:
        """(command handed over, bytes written) ``time.monotonic`` pairs of the
        last drive/stop commands -- for benches and status pages."""
        return list(self._writes)

    def close(self, timeout_s: float = 1.0, wait: bool = True) -> None:
        """Stop the robot, close the port, end the worker."""
        with self._cv:
            if self.inline and self._state == "closed":
                return
            self._closing = True
            self._pending = None
            self._cv.notify_all()
            self._wake()
        if self.inline:
            self._sync(self._shutdown())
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
        return f"<EpuckLink {self.name} {self.protocol} {self.url or ''} {self._state}>"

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
        return self._tr

    def _task_ended(self, err: BaseException | None) -> None:
        """io="hub": the conversation finished (or crashed, after its stop)."""
        if err is not None:
            import traceback
            self._last_error = f"worker crashed: {err!r}"
            traceback.print_exception(type(err), err, err.__traceback__)
        if self._state != "closed":          # crashed before its own release
            self._release()
        self._done.set()

    def _run_g(self):
        """The worker: (re)connect with back-off, then one step after another
        until closed; stop the robot on the way out, whatever happened."""
        if self.streaming:
            connect, step, shutdown = self._stream_connect, self._stream_step, self._stream_shutdown
        else:
            connect, step, shutdown = self._connect_once, self._job_step, self._shutdown
        backoff = self.backoff_initial_s
        try:
            while not self._closing:
                if self._tr is None:
                    if (yield from connect()):
                        backoff = self.backoff_initial_s
                        continue
                    yield from self._sleep(backoff)
                    backoff = min(backoff * 2, self.backoff_max_s)
                    continue
                yield from step()
        except BaseException as e:          # a bug must not leave a robot driving
            self._last_error = f"worker crashed: {e!r}"
            raise
        finally:
            yield from shutdown()

    def _sleep(self, seconds: float):
        deadline = time.monotonic() + seconds
        while not self._closing:
            left = deadline - time.monotonic()
            if left <= 0:
                return
            yield (IDLE, left)

    def _idle(self, timeout_s: float | None) -> None:
        """io="thread": wait for a wake-up (the pipe is written on every
        command and on close) or ``timeout_s``."""
        fd = self._wake_r
        if fd is None:                       # inline: nobody else to wait for
            return
        try:
            select.select([fd], [], [], timeout_s)
            while os.read(fd, 4096):
                pass
        except (BlockingIOError, OSError, ValueError):
            pass

    def _read(self, timeout_s: float) -> bytes:
        """Thread and inline links: what arrived within ``timeout_s``; returns
        early (maybe b"") when woken by a new command."""
        tr = self._tr
        rw = getattr(tr, "read_wake", None)
        if rw is not None and self._wake_r is not None:
            return rw(timeout_s, self._wake_r)
        if self._wake_r is not None:           # no wake-up on this transport: short slices
            return tr.read(min(timeout_s, 0.003))
        return tr.read(timeout_s)

    def _attach(self, tr) -> None:
        self._tr = tr
        if self.io == "hub" and hasattr(tr, "buffer_writes"):
            tr.buffer_writes = True          # the hub never waits for one port's writes

    def _open(self):
        """Open the port (blocking: on the hub this runs in a helper thread);
        False when it failed (the link is then lost)."""
        try:
            tr = yield (CALL, self._connect)
        except Exception as e:
            with self._cv:
                self._count["errors"] += 1
                self._last_error = f"open failed: {e}"
                self._set_state("lost")
            return False
        self._attach(tr)
        return True

    def _connected(self) -> None:
        with self._cv:
            if self._ever_connected:
                self._count["reconnects"] += 1
            self._ever_connected = True
            self._speeds = (0, 0)
            self._failed_seq = self._seq
            self._set_state("connected")

    def _close_transport(self, tr) -> None:
        """Close a port.  On the hub in a helper thread: closing a tty with
        unsent output can wait for it (up to the tty's closing_wait, 30 s), and
        the hub must not stop serving the other links meanwhile."""
        if tr is None:
            return
        if self.io == "hub":
            threading.Thread(target=_close_quietly, args=(tr,), name="epuck-link-close",
                             daemon=True).start()
        else:
            _close_quietly(tr)

    def _release(self) -> None:
        """Worker exit (after the final stop): close the port and the wake-up
        pipe, mark the link closed."""
        tr, self._tr = self._tr, None
        self._close_transport(tr)
        with self._cv:                  # _wake() writes under the same lock
            for fd in (self._wake_r, self._wake_w):
                if fd is not None:
                    try:
                        os.close(fd)
                    except OSError:
                        pass
            self._wake_r = self._wake_w = None
            self._state = "closed"
            self._cv.notify_all()
        _OPEN_LINKS.discard(self)
        self._done.set()

    # ------------------------------------------------- e-puck2 WiFi stream
    # The robot streams a sensor packet every loop of its socket task after the
    # first request (tag and body in two send() calls).  The worker parses the
    # stream continuously (the decoder is never reset or flushed while the
    # port is open), keeps the latest state with its arrival time, judges a
    # command applied from the step counters the stream reports, and marks the
    # link lost when no packet came for timeout_s.
    def _stream_step(self):
        try:
            now = time.monotonic()
            with self._cv:
                job, wait = self._due_job(now)
            if job is not None:
                kind, seq, left, right, t_enq = job
                if kind == "poll":
                    left, right = self._last_req
                self._stream_write(kind, seq, left, right, None if kind == "poll" else t_enq)
                wait = 0.0
            deadlines = [self._stream_loss_deadline()]
            o = self._outstanding
            if o is not None:
                deadlines.append(o["t_write"] + self.confirm_timeout_s)
            if wait is not None:
                deadlines.append(now + wait)
            timeout = max(0.0, min(deadlines) - time.monotonic())
            yield from self._stream_read(timeout)
            self._stream_watch(time.monotonic())
        except LinkError as e:
            self._lose(e)

    def _stream_watch(self, now: float) -> None:
        """After a read of the stream: LinkTimeout when no sensor packet came
        for the loss time; the outstanding command sent again when no packet
        has shown it applied in time (every request carries the actuators)."""
        if now >= self._stream_loss_deadline():
            raise LinkTimeout(f"{self.name}: no sensor packet for {self.timeout_s * 1000:.0f} ms")
        o = self._outstanding
        if o is not None and now >= o["t_write"] + self.confirm_timeout_s:
            self._count["resent"] += 1
            self._stream_write(o["kind"], o["seq"], o["left"], o["right"], None, resend=True)

    def _stream_loss_deadline(self) -> float:
        return max(self._latest_t or 0.0, self._stream_t0) + self.timeout_s

    def _stream_write(self, kind, seq, left, right, t_enq, resend=False) -> None:
        req = C.WifiRequest(C.WIFI_REQ_SENSORS, C.Actuators(left=left, right=right))
        data = C.encode_wifi_request(req)
        t0 = time.monotonic()
        self._tr.write(data)
        self._count["exchanges"] += 1
        self._last_write_t = t0
        self._last_req = (left, right)
        if t_enq is not None:
            self._handoff.add(t0 - t_enq)
            self._writes.append((t_enq, t0))
        o = self._outstanding
        if kind == "poll":
            return
        if o is not None and not resend and o["seq"] != seq:
            self._count["superseded"] += 1
        if resend and o is not None:
            o["t_write"] = t0
            return
        self._outstanding = dict(kind=kind, seq=seq, left=left, right=right, t_write=t0, t_first=t0)

    def _stream_read(self, timeout_s: float):
        data = yield (READ, timeout_s)
        if not data:
            return
        before = self._decoder.skipped_bytes
        for rep in self._decoder.feed(data):
            if isinstance(rep, C.SensorPacket):
                self._on_packet(rep, time.monotonic())
        self._count["skipped_bytes"] += self._decoder.skipped_bytes - before

    @staticmethod
    def _wheel_consistent(d: int, v: int, dt: float) -> bool:
        if v == 0:
            return abs(d) <= 1
        if abs(v) * dt < 3:                   # too slow to show within one packet
            return True
        return d != 0 and (d > 0) == (v > 0)

    def _on_packet(self, pkt: C.SensorPacket, t: float) -> None:
        prev = self._prev_pkt
        self._prev_pkt = (t, pkt.steps)
        with self._cv:
            self._latest, self._latest_t = pkt, t
            self._pkt_times.append(t)
            self._count["packets"] += 1
            self._battery_raw, self._battery_t = pkt.battery_raw, t
            self._last_io = t
            o = self._outstanding
            if o is None or t <= o["t_first"]:
                return
            if self.confirm == "state":
                # two packets after the write: the step counters between them
                # must move as the command says
                if prev is None or prev[0] <= o["t_first"]:
                    return
                dt = t - prev[0]
                dl = C.wrap_int16(pkt.steps[0] - prev[1][0])
                dr = C.wrap_int16(pkt.steps[1] - prev[1][1])
                if not (self._wheel_consistent(dl, o["left"], dt)
                        and self._wheel_consistent(dr, o["right"], dt)):
                    return
            self._outstanding = None
            self._rtt.add(t - o["t_first"])
            self._count["acked"] += 1
            self._count["confirmed"] += 1
            self._speeds = (o["left"], o["right"])
            self._acked_seq = max(self._acked_seq, o["seq"])
            if o["kind"] == "stop":
                self._count["stops_acked"] += 1
            self._cv.notify_all()

    def _stream_open(self):
        if not (yield from self._open()):
            return False
        self._decoder = self._dialect.new_decoder()     # fresh port: fresh parser
        self._prev_pkt = None
        self._outstanding = None
        self._stream_t0 = time.monotonic()
        with self._cv:
            self._latest = self._latest_t = None
            self._pkt_times.clear()
        return True

    def _stream_until_confirmed(self, seq: int, deadline: float):
        while time.monotonic() < deadline:
            yield from self._stream_read(max(0.0, min(deadline, self._stream_loss_deadline())
                                             - time.monotonic()))
            if self._acked_seq >= seq:
                return True
            self._stream_watch(time.monotonic())
        return False

    def _stream_connect(self):
        """Open, send a stop, wait until the stream shows it applied."""
        if not (yield from self._stream_open()):
            return False
        try:
            with self._cv:
                self._seq += 1
                seq = self._seq
            self._stream_write("stop", seq, 0, 0, None)
            if not (yield from self._stream_until_confirmed(
                    seq, time.monotonic() + self.timeout_s + 2 * self.confirm_timeout_s)):
                raise LinkTimeout(f"{self.name}: stop not shown applied by the sensor stream")
        except LinkError as e:
            self._lose(e)
            return False
        self._connected()
        return True

    def _stream_shutdown(self):
        try:
            if self._tr is None:
                yield from self._stream_connect()      # sends a stop and waits for it
            else:
                with self._cv:
                    self._seq += 1
                    seq = self._seq
                try:
                    self._stream_write("stop", seq, 0, 0, None)
                    if not (yield from self._stream_until_confirmed(seq, time.monotonic() + self.timeout_s)):
                        self._last_error = "final stop not shown applied by the sensor stream"
                except LinkError as e:
                    self._last_error = f"final stop failed: {e}"
        except Exception as e:
            self._last_error = f"final stop failed: {e!r}"
        finally:
            self._release()

    # ------------------------------------------- request/reply (the others)
    def _connect_once(self):
        if not (yield from self._open()):
            return False
        self._dirty = True               # fresh port: drain before the first write
        try:
            yield from self._exchange(self._dialect.stop())
        except LinkError as e:
            self._lose(e)
            return False
        with self._cv:
            self._count["stops_acked"] += 1
        self._connected()
        return True

    def _set_state(self, state: str) -> None:
        # caller holds self._cv
        if self._state != "closed":
            self._state = state
        self._cv.notify_all()

    def _due_job(self, now: float):
        """(job, seconds until one may be due); caller holds self._cv."""
        if self._pending is not None:
            job, self._pending = self._pending, None
            return job, 0.0
        waits = []
        if self.command_ttl_s is not None and self._speeds_for_deadman() != (0, 0):
            stale_in = self._last_cmd_t + self.command_ttl_s - now
            if stale_in <= 0:           # deadman: the loop stopped commanding
                self._count["deadman_stops"] = self._count.get("deadman_stops", 0) + 1
                self._last_error = (f"no command for {self.command_ttl_s:.2f} s: "
                                    "stopped the robot")
                self._seq += 1
                self._last_cmd_t = now
                return ("stop", self._seq, 0, 0, now), 0.0
            waits.append(stale_in)
        if self.keepalive_s is not None:
            if self.streaming:          # WiFi: re-send the current speeds when idle
                left = self._last_write_t + self.keepalive_s - now
            else:
                # poll when idle for keepalive_s, or when a battery reading is due
                battery_due = -math.inf if self._battery_t is None else self._battery_t + self.battery_poll_s
                left = min(self._last_io + self.keepalive_s, battery_due) - now
            if left <= 0:
                return ("poll", 0, *self._speeds, now), 0.0
            waits.append(left)
        return None, (min(waits) if waits else None)

    def _speeds_for_deadman(self):
        return self._last_req if self.streaming else self._speeds

    def _job_step(self):
        """Wait for the next job (command, deadman stop, keep-alive) and run it."""
        while not self._closing:
            with self._cv:
                job, wait = self._due_job(time.monotonic())
            if job is not None:
                yield from self._run_job(job)
                return
            try:
                yield (IDLE, wait)
            except LinkError as e:          # hub: an earlier write the OS never took
                self._lose(e)
                return

    def _run_job(self, job):
        kind, seq, left, right, t_enq = job
        if kind == "drive":
            ex = self._dialect.drive(left, right)
        elif kind == "stop":
            ex = self._dialect.stop()
        else:
            ex = self._dialect.poll(self._speeds)
        try:
            # inline (lockstep) links: exactly one exchange per command, as before
            yield from self._exchange(ex, t_enq if kind != "poll" else None, job=None if self.inline else job)
        except LinkError as e:
            self._lose(e)
            return
        kind, seq, left, right, t_enq = self._ex_job or job   # a later command may have been pipelined
        with self._cv:
            if kind != "poll":
                self._speeds = (left, right)
                self._acked_seq = max(self._acked_seq, seq)
            if kind == "stop":
                self._count["stops_acked"] += 1
            self._cv.notify_all()

    def _observe(self, rep) -> None:
        if type(rep) is C.Speeds:           # a drive's acknowledgement: nothing to note
            return
        if isinstance(rep, C.Battery):
            self._battery_raw, self._battery_t = rep.raw, time.monotonic()
        elif isinstance(rep, C.SensorPacket):
            self._battery_raw, self._battery_t = rep.battery_raw, time.monotonic()
        elif isinstance(rep, C.Banner):
            self._count["banners"] += 1
        elif isinstance(rep, C.NotFound):
            self._count["not_found"] += 1
        elif isinstance(rep, C.Stray):
            self._count["stray"] += 1

    def _send(self, ex: _Exchange, drain: bool) -> float:
        tr = self._tr
        self._dialect.begin(self._decoder, ex)
        if drain:
            self._count["discarded_bytes"] += tr.discard_input() or 0
        t0 = time.monotonic()
        tr.write(ex.request)
        return t0

    def _take_pipelined(self):
        """A pending drive/stop to write now, while earlier replies are awaited."""
        with self._cv:
            job = self._pending
            if job is None or job[0] == "poll" or self._closing:
                return None
            self._pending = None
            return job

    def _exchange(self, ex: _Exchange, t_enqueued: float | None = None, job=None):
        """Write one request and read until it is acknowledged (or raise).

        With ``job`` (a worker's drive/stop/poll), a newer drive or stop handed
        over meanwhile is written at once (pipelined, at most 3 outstanding):
        the robot answers in order, so the replies of the older requests are
        counted off first and the newest request's reply is its acknowledgement.
        The loss deadline runs from the oldest unanswered request."""
        tr = self._tr
        self._count["exchanges"] += 1
        self._ex_job = job
        try:
            t0 = self._send(ex, self._dialect.drain_before_write or self._dirty)
            self._dirty = False
            if t_enqueued is not None:
                self._handoff.add(t0 - t_enqueued)
                self._writes.append((t_enqueued, t0))
            retries = 0
            outstanding = collections.deque([t0])     # write times, oldest first
            while True:
                if job is not None and len(outstanding) < 3:
                    nxt = self._take_pipelined()
                    if nxt is not None:
                        kind, _, left, right, t_enq = nxt
                        ex = self._dialect.drive(left, right) if kind == "drive" else self._dialect.stop()
                        self._dialect.more(self._decoder, ex)
                        t0 = time.monotonic()
                        tr.write(ex.request)
                        self._handoff.add(t0 - t_enq)
                        self._writes.append((t_enq, t0))
                        self._count["exchanges"] += 1
                        self._count["pipelined"] += 1
                        outstanding.append(t0)
                        job = self._ex_job = nxt
                deadline = outstanding[0] + self.timeout_s
                # read first: a preempted worker must not time out on a reply
                # that is already waiting
                data = yield (READ, max(0.0, deadline - time.monotonic()))
                if not data:
                    if time.monotonic() >= deadline:
                        raise LinkTimeout(f"{self.name}: no acknowledgement within "
                                          f"{self.timeout_s * 1000:.0f} ms")
                    continue
                for rep in self._decoder.feed(data):
                    self._observe(rep)
                    if len(outstanding) > 1:           # an older request's reply
                        if self._dialect.answers(rep):
                            outstanding.popleft()
                        continue
                    verdict = ex.accept(rep)
                    if verdict == "ack":
                        now = time.monotonic()
                        self._rtt.add(now - t0)
                        self._last_io = now
                        self._count["acked"] += 1
                        if not self._dialect.drain_before_write:
                            self._count["discarded_bytes"] += tr.discard_input() or 0
                        return rep
                    if verdict == "retry" and retries < self.max_retries:
                        retries += 1
                        self._count["retries"] += 1
                        t0 = self._send(ex, True)
                        outstanding = collections.deque([t0])
                        break
        except LinkError:
            raise
        except Exception as e:             # transport-specific errors (OSError, ...)
            raise LinkError(f"{self.name}: {e!r}") from e

    def _lose(self, err: Exception) -> None:
        with self._cv:
            self._count["timeouts" if isinstance(err, LinkTimeout) else "errors"] += 1
            self._last_error = str(err)
            self._pending = None
            self._failed_seq = self._seq
            self._set_state("lost")
        tr, self._tr = self._tr, None       # stop writing: close, reopen later
        if tr is not None:
            try:                            # no reply is awaited, but the robot may still hear a stop
                tr.write(self._dialect.stop().request)   # (lost replies; a port that cannot reopen);
            except Exception:                            # non-blocking on the hub
                pass
        self._close_transport(tr)

    def _shutdown(self):
        """Worker exit: stop the robot (reconnecting once if needed), close."""
        try:
            if self._tr is None:
                yield from self._connect_once()        # sends and awaits a stop
            else:
                try:
                    yield from self._exchange(self._dialect.stop())
                except LinkError:
                    try:                     # one more chance
                        yield from self._exchange(self._dialect.stop())
                    except LinkError as e:
                        self._last_error = f"final stop not acknowledged: {e}"
        except Exception as e:
            self._last_error = f"final stop failed: {e!r}"
        finally:
            self._release()


def _close_quietly(tr) -> None:
    try:
        tr.close()
    except Exception:
        pass


class _Ring:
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


# ================================================================= factories
_TRANSPORT_OPTS = ("baudrate", "write_timeout_s", "require_exists")


def open_link(url: str, protocol: str, name: str, *, robot=None, **opts) -> EpuckLink:
    """Open a link to a robot at ``url`` (device path, ``socket://host:port``,
    pty path; or ``"loopback"`` with ``robot=`` a virtual robot).

    Transport options: ``baudrate`` (115200), ``write_timeout_s`` (0.1),
    ``require_exists`` (True: a missing device path is an error now).  Link
    options: see :class:`EpuckLink` (``timeout_s``, ``backoff_initial_s``,
    ``backoff_max_s``, ``keepalive_s``, ``max_steps_per_s``, ``io``).  Returns at once;
    the worker connects in the background (see ``state`` / ``wait_connected``)."""
    check_protocol(protocol)
    if url == "loopback":
        if robot is None:
            raise ValueError("open_link('loopback', ...) needs robot=<VirtualEpuck>")
        return open_loopback_link(robot, protocol, name, **opts)
    t_opts = {k: opts.pop(k) for k in _TRANSPORT_OPTS if k in opts}
    check_url(url, t_opts.pop("require_exists", True))
    baudrate = t_opts.get("baudrate", 115200)
    write_timeout_s = t_opts.get("write_timeout_s", 0.1)

    def connect() -> Transport:
        return SerialTransport(url, baudrate=baudrate, write_timeout_s=write_timeout_s)
    return EpuckLink(name, protocol, connect, url=url, **opts)


def open_loopback_link(robot, protocol: str, name: str, **opts) -> EpuckLink:
    """Link to an in-process virtual robot (``robot.open_loopback()`` gives the
    port); the bytes still go through both sides' codecs."""
    check_protocol(protocol)
    if not callable(getattr(robot, "open_loopback", None)):
        raise TypeError(f"a loopback link needs an object with open_loopback(), got {robot!r}")
    framing = getattr(robot, "framing", None)
    if framing is not None and (framing == "wifi") != (protocol == "epuck2-wifi"):
        raise ValueError(f"protocol {protocol!r} does not match the virtual robot's "
                         f"{getattr(robot, 'protocol', framing)!r}")
    return EpuckLink(name, protocol, robot.open_loopback, url="loopback", **opts)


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
        unknown = [n for n in commands if n not in self.links]
        if unknown:
            raise KeyError(f"no link named {unknown} (known: {sorted(self.links)})")
        # every command is checked before any is sent: a refused value
        # (UnsafeWheelCommand) leaves no robot with half a tick's commands
        checked = {}
        for n, (l, r) in commands.items():
            try:
                checked[n] = self.links[n].check_speeds(l, r)
            except (TypeError, ValueError) as e:
                raise type(e)(f"robot {n}: {e}") from None
        with deferred_wakes():          # hub links: one wake-up for the whole tick
            seqs = {n: self.links[n].command_speeds(l, r) for n, (l, r) in checked.items()}
        if not wait:
            return None
        deadline = time.monotonic() + (self._default_wait() if timeout_s is None else timeout_s)
        return {n: self.links[n].wait_acked(s, max(0.0, deadline - time.monotonic()))
                for n, s in seqs.items()}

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
        return [n for n, l in self.links.items()
                if l.state == "lost" or (l.state == "closed" and not self._closing)]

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
