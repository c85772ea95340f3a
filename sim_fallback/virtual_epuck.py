"""The robot side of the e-puck wire protocols, for the fallback and for tests.

:class:`VirtualEpuck` behaves as the firmware does, read from its sources
(DESIGN.md decision 14; the conformance table ``tests/firmware_conformance.py``
is the test): SerCom text + binary chains on the e-puck1 and the e-puck2
(:mod:`sim_fallback.sercom_firmware`, from ``Asercom.c`` / ``Asercom2.c``), or
the e-puck2 WiFi socket task (:mod:`sim_fallback.wifi_firmware`, from the
ESP32's ``socket_e-puck2.c``), on top of any *wheel port*::

    class WheelPort(Protocol):
        def set_wheel_speeds(self, left_steps_per_s: float, right_steps_per_s: float) -> None: ...
        def wheel_steps(self) -> tuple[float, float]: ...   # cumulative steps per wheel

(the pymunk plant implements it; :class:`IdealWheels` is a tiny kinematic one).
It is reachable the same ways a lab robot is:

* ``serve_pty(robot)`` -> :class:`PtyServer`; ``server.path`` (also
  ``str(server)``/``os.fspath``) is a pty slave the stack opens exactly as it
  would ``/dev/rfcomm0``;
* ``serve_tcp(robot, port=0, host="127.0.0.1")`` -> :class:`TcpServer` on a
  loopback address (WiFi robots: each its own 127.0.0.x, port 1000);
  ``server.url`` is ``socket://HOST:PORT``.  A WiFi robot serves one client
  at a time (the next waits in the listen backlog), sends nothing before the
  first valid command and sets no TCP_NODELAY, as the firmware; SerCom over
  TCP (a test convenience) answers every write, a new client replaces the old;
* ``robot.open_loopback()`` -> :class:`LoopbackPort`, an in-process "cable"
  whose ``write`` runs the firmware synchronously, so a lockstep trial in
  simulated time is deterministic (``hil.epuck_link.open_loopback_link``;
  WiFi over it: whole requests, one packet each with ``wifi_stream=False``).

Servers share a :class:`ServerLoop` (one daemon ``select`` thread; pass
``loop=`` to host many robots on one thread) and stop with ``close()``.

Fault injection (on the robot, applied by whatever endpoint serves it):
``drop_link()`` / ``restore_link()`` (pty and loopback: the robot stops
hearing and answering, as out of radio range -- it keeps its last speed, as a
real e-puck does; TCP: the connection is closed and new ones are refused by
accept-and-close until restored), ``reply_delay_s``, ``inject_garbage(data)``,
``inject_banner()`` (both either now or glued in front of the next reply),
``battery_raw`` (set it low for a low-battery fault).

``robot.history`` records every command received with its ``clock()`` time.

Radio timing: ``radio=`` a :class:`~sim_fallback.radio.RadioModel` (default
``ideal``), applied by the pty and TCP servers in both directions (latency,
stalls, fragments; WiFi socket-task period, tag and body as two sends).  The
power-up banner goes only to a PC connected at boot (``power_cycle()``), not
to one that opens the port later; after an e-puck1 ``R`` it comes when the
robot has rebooted (``reboot_s``), as its own burst.
"""
from __future__ import annotations

import collections
import errno
import heapq
import itertools
import os
import selectors
import socket
import threading
import time
import tty
from typing import Callable, Protocol

from hil import epuck_codec as C
from hil.model import EPUCK1, EPUCK2, RobotSpec
from sim_fallback.radio import IDEAL, RadioModel
from sim_fallback.sercom_firmware import REBOOT_S, SercomFirmware, quantise_epuck1
from sim_fallback.wifi_firmware import WifiSocketTask

# ------------------------------------------------------------------ constants
FIRMWARE_OF = {"epuck1": ("epuck1", "sercom"), "epuck1-text": ("epuck1", "sercom"),
               "epuck1-binary": ("epuck1", "sercom"), "epuck2": ("epuck2", "sercom"),
               "epuck2-wifi": ("epuck2", "wifi")}
BATTERY_FULL_RAW = 3400     # ~4.15 V at raw / 819.2 (UNVERIFIED scale)
LOW_BATTERY_READING_RAW = 2700      # ~3.3 V: below hil.limits.BATTERY_LOW_RAW


def run_as_hardware(whole_process: bool = False) -> bool:
    """Put the calling thread (``whole_process``: every thread the process has),
    and every thread and process started from it afterwards, in the real-time
    round-robin class (SCHED_RR, lowest priority 1): a process
    that plays robots (and their radios) then runs as robots do, on their own
    processors, whatever else loads the machine.  On a shared machine a twin at
    normal priority got no CPU at all for 0.5-1.8 s at a time (measured by
    bench/bench_twin_radio.py --probe), and every robot fell silent at once,
    which no real robot does.  The PC side (``hil serve``) must not be started
    this way (see :func:`run_as_pc`): its stalls are real ones.  False (and
    nothing changed) where the system refuses it."""
    try:
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(1))
    except (AttributeError, OSError):
        return False
    if whole_process:               # threads started before (numpy's BLAS workers, ...)
        for tid in os.listdir("/proc/self/task"):
            try:
                os.sched_setscheduler(int(tid), os.SCHED_RR, os.sched_param(1))
            except OSError:
                pass
    return True


def run_as_pc() -> None:
    """The normal time-sharing class again (a ``preexec_fn`` for the server a
    :func:`run_as_hardware` process starts)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass


def is_hardware_thread(native_id: int | None = None) -> bool:
    """Whether a thread (default: the calling one) runs in the class :func:`run_as_hardware` sets."""
    try:
        return os.sched_getscheduler(native_id or 0) == os.SCHED_RR
    except (AttributeError, OSError):
        return False


class WheelPort(Protocol):
    def set_wheel_speeds(self, left_steps_per_s: float, right_steps_per_s: float) -> None: ...

    def wheel_steps(self) -> tuple[float, float]: ...


class IdealWheels:
    """A kinematic wheel port: wheels turn exactly at the commanded speed.

    ``clock`` is any callable returning seconds (wall or simulated)."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._t = clock()
        self._speeds = (0.0, 0.0)
        self._steps = [0.0, 0.0]
        self._lock = threading.Lock()

    def _advance(self) -> None:
        t = self._clock()
        dt = t - self._t
        self._t = t
        self._steps[0] += self._speeds[0] * dt
        self._steps[1] += self._speeds[1] * dt

    def set_wheel_speeds(self, left_steps_per_s: float, right_steps_per_s: float) -> None:
        with self._lock:
            self._advance()
            self._speeds = (float(left_steps_per_s), float(right_steps_per_s))

    def wheel_steps(self) -> tuple[float, float]:
        with self._lock:
            self._advance()
            return (self._steps[0], self._steps[1])


# ============================================================ the firmware
class VirtualEpuck:
    """Firmware behaviour of one e-puck over a byte stream.

    ``protocol``: "epuck1" (SerCom text + binary; also accepts "epuck1-text",
    "epuck1-binary"), "epuck2" (text + binary + F7/F8/F6) or "epuck2-wifi"
    (the WiFi TCP framing).  Speeds are clamped to ``robot_spec.max_steps_per_s``
    (default 1000 for e-puck1, 1100 for e-puck2).
    """

    def __init__(self, wheels: WheelPort, protocol: str = "epuck1",
                 robot_spec: RobotSpec | None = None, name: str = "epuck",
                 clock: Callable[[], float] = time.monotonic,
                 banner_at_boot: bool | None = None, history_len: int = 100_000,
                 radio: RadioModel | None = None, wifi_stream: bool = True,
                 motor_quantisation: bool | None = None) -> None:
        if protocol not in FIRMWARE_OF:
            raise ValueError(f"unknown e-puck protocol {protocol!r}; "
                             f"expected one of {sorted(FIRMWARE_OF)}")
        self.firmware, self.framing = FIRMWARE_OF[protocol]
        self.protocol = protocol
        self.name = name
        self.wheels = wheels
        spec = robot_spec or (EPUCK2 if self.firmware == "epuck2" else EPUCK1)
        self.max_steps_per_s = int(spec.max_steps_per_s)
        self.clock = clock
        self.banner_at_boot = (self.firmware == "epuck1" if banner_at_boot is None
                               else banner_at_boot)
        self.history: collections.deque = collections.deque(maxlen=history_len)
        self.radio = radio or IDEAL        # applied by the pty / TCP endpoints
        # e-puck1 stepper timer: 10000 / floor(10000 / v) steps/s (False: exact speeds)
        self.motor_quantisation = (self.firmware == "epuck1" if motor_quantisation is None
                                   else bool(motor_quantisation))
        # e-puck2 WiFi: stream sensor packets after the first request (the
        # firmware); False answers each request with exactly one packet (for
        # lockstep simulations, whose plant does not move while the loop waits)
        self.wifi_stream = bool(wifi_stream)
        self.wifi_streaming = False        # a 0x80 request has come on this connection
        self.wifi_request_bits = 0
        # socket_e-puck2.c: a peer that closes before any valid command leaves the
        # socket task on a dead connection (False: the old twin's accept-again)
        self.wifi_wedge_on_silent_close = True
        self.selector = 15 if self.framing == "wifi" else 3
        self.battery_raw = BATTERY_FULL_RAW
        self.proximity = [0] * 8
        self.ambient = [0] * 8
        # fault state (applied by endpoints)
        self.link_up = True
        self.reply_delay_s = 0.0
        self._prefix_next_reply = b""
        self._endpoints: list = []
        self._lock = threading.RLock()
        self._step_offset = (0, 0)
        self._rebooting = False
        self._paused = False
        self.reboot_s = REBOOT_S
        self._reset_state()
        self._step_offset = (0, 0)

    # -------------------------------------------------------------- state
    def _reset_state(self) -> None:
        self.speeds = (0, 0)               # clamped command (steps/s)
        self.wheel_speeds = (0.0, 0.0)     # what the motors run at (e-puck1: quantised)
        self.ring_leds = [False] * 8
        self.body_led = False
        self.front_led = False
        self.rgb = (0,) * 12
        self.wheels.set_wheel_speeds(0.0, 0.0)
        self._firmware = SercomFirmware(self, epuck2=self.firmware == "epuck2")
        self._wifi = C.WifiRequestParser()
        self._wifi_speeds = (0, 0)

    @property
    def raw_speeds(self) -> tuple[int, int]:
        """What ``E`` prints: the firmware's static speedl/speedr (Asercom.c:58)."""
        if self.framing == "wifi":
            return self._wifi_speeds
        return tuple(self._firmware.speed)

    def step_counters(self) -> tuple[int, int]:
        """int16 step counters: int(cumulative steps) + offset set by P, wrapped."""
        sl, sr = self.wheels.wheel_steps()
        return (C.wrap_int16(int(sl) + self._step_offset[0]),
                C.wrap_int16(int(sr) + self._step_offset[1]))

    def _set_counters(self, left: int, right: int) -> None:
        sl, sr = self.wheels.wheel_steps()
        self._step_offset = (int(left) - int(sl), int(right) - int(sr))

    def _clamp(self, v: int) -> int:
        m = self.max_steps_per_s
        return max(-m, min(m, int(v)))

    def _motors(self, left: int, right: int) -> None:
        """e_set_speed_left/right: the e-puck1 clamps the int16 value to +-1000
        (e_motors.c); the e-puck2 wrapper casts to int16_t (epuck1x e_motors.c)."""
        m = self.max_steps_per_s
        left, right = C.wrap_int16(int(left)), C.wrap_int16(int(right))
        self.speeds = (max(-m, min(m, left)), max(-m, min(m, right)))   # _clamp, inlined
        if self.motor_quantisation:
            self.wheel_speeds = (quantise_epuck1(self.speeds[0]), quantise_epuck1(self.speeds[1]))
        else:
            self.wheel_speeds = (float(self.speeds[0]), float(self.speeds[1]))
        self.wheels.set_wheel_speeds(*self.wheel_speeds)

    def _set_speeds(self, left: int, right: int) -> None:   # the WiFi path
        self._wifi_speeds = (int(left), int(right))
        self._motors(left, right)

    def e_set_led(self, number: int, value: int) -> None:
        """e_set_led(unsigned led_number, unsigned value): 0-7 one LED (value
        > 1 toggles).  Any other number: the e-puck1 (e_led.c) writes ``value``
        into all eight one-bit latches (so 2 turns them off); the e-puck2's
        epuck1x wrapper (e_led.c) calls e_set_led(i, value) for each, so 2
        toggles them (odd ones are the RGB LEDs' red)."""
        n, v = int(number) & 0xFFFF, int(value) & 0xFFFF
        if n <= 7:
            self.ring_leds[n] = (not self.ring_leds[n]) if v > 1 else bool(v)
        elif self.firmware == "epuck2":
            for i in range(8):
                self.e_set_led(i, v)
        else:
            self.ring_leds = [bool(v & 1)] * 8

    def actuator_leds(self, bits: int) -> None:
        """0xF7 / WiFi LED byte: LED1/3/5/7 (ring 0, 2, 4, 6), body, front (Asercom2.c case 0x9)."""
        for bit, idx in enumerate((0, 2, 4, 6)):
            self.ring_leds[idx] = bool(bits >> bit & 1)
        self.body_led = bool(bits & 0x10)
        self.front_led = bool(bits & 0x20)

    def _reboot(self) -> None:
        self._reset_state()
        self._set_counters(0, 0)

    @property
    def rebooting(self) -> bool:
        return self._rebooting

    def begin_reboot(self) -> None:
        """e-puck1 ``R`` (Asercom.c:943-950): RESET() after ``r``; input is lost
        while the robot boots; the banner comes when it is up, as its own burst."""
        self._reboot()
        self._rebooting = True
        self._after(self.reboot_s, self._booted)

    def _booted(self) -> None:
        with self._lock:
            self._rebooting = False
        self._unsolicited(C.BANNER)

    def _after(self, delay_s: float, fn: Callable[[], None]) -> None:
        t = threading.Timer(delay_s, fn)
        t.daemon = True
        t.start()

    def _schedule_pause(self, fw) -> None:
        """The firmware is busy (``K``): its input waits; the rest comes later."""
        if fw.pause is not None and not self._paused:
            self._paused = True
            self._after(fw.pause[0], lambda: self._resume(fw))

    def _resume(self, fw) -> None:
        with self._lock:
            self._paused = False
            if fw is not self._firmware or fw.pause is None:
                return
            tail, fw.pause = fw.pause[1], None
            fw.calibrated()
            held, fw.held = bytes(fw.held), bytearray()
            out = tail + fw.feed(held)
            self._schedule_pause(fw)
        self._unsolicited(out)

    def boot_output(self) -> bytes:
        """What the robot prints at power-up (to a PC connected at that moment)."""
        return C.BANNER if self.banner_at_boot else b""

    def power_cycle(self) -> None:
        """Switch the robot off and on: state reset, the banner goes to whoever
        is connected now (nobody hears it later)."""
        with self._lock:
            self._reboot()
            self.wifi_streaming = False
        self._unsolicited(self.boot_output())

    # ------------------------------------------------------- byte handling
    def receive(self, data: bytes) -> bytes:
        """Run the firmware on incoming bytes; return the bytes it answers."""
        with self._lock:
            out = bytearray()
            if self.framing == "wifi":
                for req in self._wifi.feed(data):
                    out += self._wifi_request(req)
            elif self._rebooting:
                return b""                         # the UART is not read while it boots
            else:
                fw = self._firmware
                out += fw.feed(data)
                self._schedule_pause(fw)
            if out and self._prefix_next_reply:
                out[:0] = self._prefix_next_reply
                self._prefix_next_reply = b""
            return bytes(out)

    def _log(self, cmd) -> None:
        self.history.append((self.clock(), cmd))

    def _actuators(self, a: C.Actuators) -> None:
        """uart_set_actuators_state() -> the main processor's 0xF7 handling
        (Asercom2.c case 0x9): bit 2 calls e_set_steps_*, empty on the e-puck2
        (epuck1x e_motors.c), so the counters stay; the speeds are not set."""
        if a.settings & 0x04:
            self._wifi_speeds = (a.left, a.right)
        else:
            self._set_speeds(a.left, a.right)
        self.actuator_leds(a.leds)
        self.rgb = tuple(a.rgb)

    def sensor_packet(self) -> C.SensorPacket:
        return C.SensorPacket(proximity=tuple(self.proximity), ambient=tuple(self.ambient),
                              steps=self.step_counters(), battery_raw=int(self.battery_raw),
                              selector=self.selector)

    def _wifi_apply(self, req: C.WifiRequest, log: bool) -> None:
        """The WiFi socket task hands a command to the main processor."""
        with self._lock:
            if log:
                self._log(req)
            self._actuators(req.actuators)
            self.wifi_request_bits = req.request
            self.wifi_streaming = True

    def _wifi_request(self, req: C.WifiRequest) -> bytes:
        self._log(req)
        self._actuators(req.actuators)
        self.wifi_request_bits = req.request
        if self.wifi_stream:               # the socket task now streams (endpoints send)
            self.wifi_streaming = True
            return b""
        return self.wifi_packet()

    def wifi_packets(self) -> list[bytes]:
        """One loop of the WiFi socket task: the packets it sends, each as
        [tag, body] (two send() calls on the robot)."""
        with self._lock:
            bits = self.wifi_request_bits
            out = []
            if bits & C.WIFI_REQ_IMAGE:
                out.append(C.encode_wifi_reply(C.Image(bytes(C.WIFI_IMAGE_SIZE))))
            if bits & C.WIFI_REQ_SENSORS:
                out.append(C.encode_wifi_reply(self.sensor_packet()))
            return out or [C.encode_wifi_reply(C.Empty())]

    def wifi_packet(self) -> bytes:
        return b"".join(self.wifi_packets())

    # ---------------------------------------------------------- inspection
    def commands(self, since: float = float("-inf")) -> list:
        """Commands received at or after clock time ``since``."""
        with self._lock:
            return [c for t, c in self.history if t >= since]

    # ------------------------------------------------------ fault injection
    def _attach(self, endpoint) -> None:
        with self._lock:
            self._endpoints.append(endpoint)

    def _detach(self, endpoint) -> None:
        with self._lock:
            if endpoint in self._endpoints:
                self._endpoints.remove(endpoint)

    def _unsolicited(self, data: bytes) -> None:
        with self._lock:
            eps = list(self._endpoints)
        for ep in eps:
            ep.send_unsolicited(data)

    def drop_link(self) -> None:
        """The link dies: the robot stops hearing and answering (TCP: closed)."""
        self._link(False)

    def restore_link(self) -> None:
        self._link(True)

    def _link(self, up: bool) -> None:
        self.link_up = up
        with self._lock:
            eps = list(self._endpoints)
        for ep in eps:
            ep.link_changed(up)

    def inject_garbage(self, data: bytes, before_next_reply: bool = False) -> None:
        """Garbage towards the PC: now, or glued in front of the next reply."""
        if before_next_reply:
            with self._lock:
                self._prefix_next_reply += bytes(data)
        else:
            self._unsolicited(bytes(data))

    def inject_banner(self, before_next_reply: bool = False) -> None:
        """The banner mid-stream (as after a brown-out reset; state is kept)."""
        self.inject_garbage(C.BANNER, before_next_reply)

    def set_low_battery(self, raw: int = LOW_BATTERY_READING_RAW) -> None:
        self.battery_raw = int(raw)

    # ------------------------------------------------------------ loopback
    def open_loopback(self) -> "LoopbackPort":
        """A new in-process cable to this robot (see :class:`LoopbackPort`)."""
        return LoopbackPort(self)


# ====================================================== in-process loopback
class LoopbackPort:
    """In-process transport to a :class:`VirtualEpuck` (the PC side's port).

    ``write`` runs the firmware synchronously and queues its answer, so in a
    lockstep trial everything a command does has happened when ``write``
    returns.  Implements the link's transport interface: ``write(data)``,
    ``read(timeout_s) -> bytes``, ``discard_input()``, ``close()``.
    """

    def __init__(self, robot: VirtualEpuck) -> None:
        self._robot = robot
        self._cv = threading.Condition()
        self._rx = bytearray()
        self._delayed: list[tuple[float, bytes]] = []
        self._readers = 0                # threads waiting in read(): only they need a notify
        self._closed = False
        self._next_stream_t = None       # e-puck2 WiFi: when the next streamed packet is due
        robot._attach(self)
        robot.wifi_streaming = False     # a new connection: the socket task waits for a request
        # no banner: the robot booted before this cable was plugged in

    # robot -> PC
    def send_unsolicited(self, data: bytes) -> None:
        if not data or not self._robot.link_up:
            return
        with self._cv:
            d = self._robot.reply_delay_s
            if d > 0:
                self._delayed.append((time.monotonic() + d, bytes(data)))
            else:
                self._rx += data
            if self._readers:
                self._cv.notify_all()

    def link_changed(self, up: bool) -> None:
        if not up:
            with self._cv:
                self._delayed.clear()

    # PC side
    def write(self, data: bytes) -> None:
        if self._closed:
            raise OSError(errno.EBADF, "loopback port is closed")
        if not self._robot.link_up:
            return                       # out of range: bytes vanish
        self.send_unsolicited(self._robot.receive(bytes(data)))
        if self._robot.wifi_streaming and self._next_stream_t is None:
            self._next_stream_t = time.monotonic()

    def _stream(self) -> None:
        # WiFi streaming without a thread: packets "sent" up to now are made
        # when the PC side looks (caller holds self._cv)
        t = self._next_stream_t
        if t is None or not self._robot.link_up:
            return
        now = time.monotonic()
        period = self._robot.radio.wifi_period_s
        if t <= now:
            self._rx += self._robot.wifi_packet()
            self._next_stream_t = max(t + period, now - period)

    def _release(self) -> None:
        if not self._delayed:
            return
        now = time.monotonic()
        keep = []
        for t, d in self._delayed:
            if t <= now:
                self._rx += d
            else:
                keep.append((t, d))
        self._delayed = keep

    def read(self, timeout_s: float) -> bytes:
        deadline = time.monotonic() + max(0.0, timeout_s)
        with self._cv:
            while True:
                if self._closed:
                    raise OSError(errno.EBADF, "loopback port is closed")
                self._release()
                self._stream()
                if self._rx:
                    out = bytes(self._rx)
                    self._rx.clear()
                    return out
                left = deadline - time.monotonic()
                if left <= 0:
                    return b""
                if self._delayed:
                    left = min(left, max(0.0, min(t for t, _ in self._delayed) - time.monotonic()))
                if self._next_stream_t is not None:
                    left = min(left, max(0.0, self._next_stream_t - time.monotonic()))
                self._readers += 1
                try:
                    self._cv.wait(left)
                finally:
                    self._readers -= 1

    def discard_input(self) -> int:
        with self._cv:
            self._release()
            self._stream()
            n = len(self._rx)
            self._rx.clear()
            return n

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        self._robot._detach(self)


# ============================================================ select loop
class ServerLoop:
    """One daemon thread running a ``selectors`` (epoll) loop over any number
    of endpoints.  Registration changes from other threads are queued to the
    loop thread, so the selector is only ever touched by its own thread."""

    def __init__(self, name: str = "virtual-epuck-server") -> None:
        self._lock = threading.Lock()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._wake_r, selectors.EVENT_READ, None)
        self._handlers: dict[int, list] = {}     # fd -> [reader, writer]
        self._calls: collections.deque = collections.deque()
        self._timers: list = []
        self._seq = itertools.count()
        self._closed = False
        self.errors: list[BaseException] = []
        # how late timers ran: the worst, and (monotonic time, seconds late) of each
        # run more than LATE_S late -- a twin that stalls shows here, not as a radio fault
        self.max_lateness_s = 0.0
        self.late: collections.deque = collections.deque(maxlen=1000)
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    LATE_S = 0.1

    def timer_count(self) -> int:
        return len(self._timers)

    def in_loop(self) -> bool:
        return threading.current_thread() is self._thread

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    def call_soon(self, fn: Callable[[], None]) -> None:
        self._calls.append(fn)
        if not self.in_loop():
            self._wake()

    def call_at(self, t: float, fn: Callable[[], None]) -> None:
        with self._lock:
            heapq.heappush(self._timers, (t, next(self._seq), fn))
        if not self.in_loop():
            self._wake()

    def set_reader(self, fd: int, cb: Callable[[], None] | None) -> None:
        self._set(fd, 0, cb)

    def set_writer(self, fd: int, cb: Callable[[], None] | None) -> None:
        self._set(fd, 1, cb)

    def _set(self, fd: int, which: int, cb) -> None:
        if not self.in_loop():
            self.call_soon(lambda: self._set(fd, which, cb))
            return
        h = self._handlers.setdefault(fd, [None, None])
        h[which] = cb
        mask = (selectors.EVENT_READ if h[0] else 0) | (selectors.EVENT_WRITE if h[1] else 0)
        registered = fd in self._sel.get_map()
        try:
            if not mask:
                self._handlers.pop(fd, None)
                if registered:
                    self._sel.unregister(fd)
            elif registered:
                self._sel.modify(fd, mask, h)
            else:
                self._sel.register(fd, mask, h)
        except (OSError, ValueError, KeyError) as e:
            self.errors.append(e)

    def _run(self) -> None:
        while not self._closed:
            with self._lock:
                timeout = (max(0.0, self._timers[0][0] - time.monotonic())
                           if self._timers else None)
            try:
                events = self._sel.select(timeout)
            except OSError:
                events = []
                time.sleep(0.001)
            for key, mask in events:
                if key.data is None:
                    try:
                        while os.read(self._wake_r, 4096):
                            pass
                    except OSError:
                        pass
            while self._calls:
                self._guard(self._calls.popleft())
            if self._timers:
                now = time.monotonic()
                due = []
                with self._lock:
                    while self._timers and self._timers[0][0] <= now:
                        due.append(heapq.heappop(self._timers))
                if due:
                    late = now - due[0][0]
                    if late > self.max_lateness_s:
                        self.max_lateness_s = late
                    if late > self.LATE_S:
                        self.late.append((now, late))
                for _, _, fn in due:
                    self._guard(fn)
            for key, mask in events:
                h = key.data
                if h is None:
                    continue
                if mask & selectors.EVENT_READ and h[0] is not None:
                    self._guard(h[0])
                if mask & selectors.EVENT_WRITE and h[1] is not None:
                    self._guard(h[1])

    def _guard(self, fn) -> None:
        try:
            fn()
        except Exception as e:  # keep serving the other robots
            self.errors.append(e)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._wake()
        if not self.in_loop():
            self._thread.join(2.0)
        self._sel.close()
        os.close(self._wake_r)
        os.close(self._wake_w)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class _StreamEndpoint:
    """Common output path of the pty and TCP servers: radio timing, buffering,
    the e-puck2 WiFi sensor stream."""

    def __init__(self, robot: VirtualEpuck, loop: ServerLoop | None) -> None:
        self.robot = robot
        self._own_loop = loop is None
        self.loop = loop or ServerLoop(f"virtual-epuck-{robot.name}")
        self._out = bytearray()
        self._out_fd: int | None = None
        self._writer_on = False
        self.closed = False
        radio = robot.radio
        self._up, self._down = radio.link(robot.name)        # PC -> robot, robot -> PC
        self._gen = 0                  # bumped when the link drops: in-flight bytes vanish
        self._streaming = False
        self.write_sizes: collections.deque = collections.deque(maxlen=10_000)   # robot-side send() sizes

    def send_unsolicited(self, data: bytes) -> None:
        self._send(data)

    def _send(self, data: bytes, at: float | None = None) -> None:
        if not data or not self.robot.link_up:
            return
        d = self.robot.reply_delay_s
        radio = self.robot.radio
        if radio.ideal and d <= 0 and at is None:
            if self.loop.in_loop():
                self._enqueue(data)
            else:
                self.loop.call_soon(lambda: self._enqueue(data))
            return
        now = time.monotonic() if at is None else at
        gen = self._gen
        for t, piece in self._down.schedule(now + max(0.0, d), data):
            self.loop.call_at(t, lambda p=piece: self._enqueue(p, gen))

    def _enqueue(self, data: bytes, gen: int | None = None) -> None:
        # loop thread only
        if self.closed or self._out_fd is None or not self.robot.link_up:
            return
        if gen is not None and gen != self._gen:
            return
        self.write_sizes.append(len(data))
        self._out += data
        self._flush()

    def _flush(self) -> None:
        fd = self._out_fd
        if fd is None:
            self._out.clear()
            return
        try:
            while self._out:
                n = self._write(fd, bytes(self._out))
                del self._out[:n]
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            self._out.clear()
            self._on_write_error()
        want = bool(self._out) and self._out_fd == fd
        if want != self._writer_on:
            self._writer_on = want
            self.loop.set_writer(fd, self._flush if want else None)

    def _handle_input(self, data: bytes) -> None:
        if not self.robot.link_up:
            return
        if self.robot.radio.ideal:
            self._receive(data)
            return
        gen = self._gen
        for t, piece in self._up.schedule(time.monotonic(), data):
            self.loop.call_at(t, lambda p=piece: self._receive(p, gen))

    def _receive(self, data: bytes, gen: int | None = None) -> None:
        if not self.robot.link_up or self.closed or (gen is not None and gen != self._gen):
            return
        self._send(self.robot.receive(data))
        if self.robot.wifi_streaming and not self._streaming:
            self._streaming = True
            self.loop.call_at(time.monotonic() + self._down.wifi_period(), self._stream_tick)

    def _stream_tick(self) -> None:
        """One loop of the WiFi socket task: each packet as two send() calls
        (tag, then body), then sleep one period."""
        if self.closed or self._out_fd is None or not self.robot.wifi_streaming:
            self._streaming = False
            return
        if self.robot.link_up:
            now = time.monotonic()
            gap = self.robot.radio.wifi_tag_gap_s
            for pkt in self.robot.wifi_packets():
                if self.robot.radio.ideal and gap <= 0:
                    self._enqueue(pkt[:1])
                    self._enqueue(pkt[1:])
                else:
                    self._send(pkt[:1], now)
                    self._send(pkt[1:], now + gap)
                    now += gap
        self.loop.call_at(time.monotonic() + self._down.wifi_period(), self._stream_tick)

    def _link_down(self) -> None:   # loop thread
        self._gen += 1
        self._out.clear()

    def _on_write_error(self) -> None:
        pass

    def close(self) -> None:
        if self.closed:
            return
        done = threading.Event()

        def shut():
            self.closed = True
            self._shutdown()
            done.set()
        self.loop.call_soon(shut)
        done.wait(2.0)
        self.robot._detach(self)
        if self._own_loop:
            self.loop.close()

    def _shutdown(self) -> None:  # loop thread
        raise NotImplementedError

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class PtyServer(_StreamEndpoint):
    """Serve a robot on a pseudo-terminal; open ``path`` like ``/dev/rfcomm0``.

    The slave end is set raw and kept open by the server, so clients may
    close and reopen the path freely (as a reconnecting link does)."""

    def __init__(self, robot: VirtualEpuck, loop: ServerLoop | None = None) -> None:
        super().__init__(robot, loop)
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)
        self._out_fd = self._master
        robot._attach(self)
        self.loop.set_reader(self._master, self._on_readable)
        # no banner: the robot booted long before anyone opens the port

    def __fspath__(self) -> str:
        return self.path

    def __str__(self) -> str:
        return self.path

    @staticmethod
    def _write(fd: int, data: bytes) -> int:
        return os.write(fd, data)

    def _on_readable(self) -> None:
        try:
            data = os.read(self._master, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return
        if data:
            self._handle_input(data)

    def link_changed(self, up: bool) -> None:
        if not up:
            self.loop.call_soon(self._link_down)

    def _shutdown(self) -> None:
        self.loop.set_reader(self._master, None)
        self.loop.set_writer(self._master, None)
        self._writer_on = False
        self._out_fd = None
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass


class TcpServer(_StreamEndpoint):
    """Serve a robot over TCP on a loopback address (``url`` =
    ``socket://HOST:PORT``).  Several WiFi robots can each listen on port 1000
    of their own address (127.0.0.2, 127.0.0.3, ...), as robots on a WiFi
    network each have their own IP.

    An e-puck2 WiFi robot runs :class:`~sim_fallback.wifi_firmware.WifiSocketTask`
    as its firmware does: one client at a time (the next waits in the listen
    backlog), packets only after a valid command, no TCP_NODELAY (``nodelay=True``
    sets it, as the old twin did).  Other protocols over TCP (a test
    convenience, no firmware has it) answer each write, with TCP_NODELAY."""

    def __init__(self, robot: VirtualEpuck, port: int = 0,
                 loop: ServerLoop | None = None, host: str = "127.0.0.1",
                 nodelay: bool | None = None) -> None:
        if not str(host).startswith("127."):
            raise ValueError(f"virtual robots listen on loopback only (127.0.0.0/8), got {host!r}")
        super().__init__(robot, loop)
        self._wifi = robot.framing == "wifi"
        self.nodelay = (not self._wifi) if nodelay is None else bool(nodelay)
        self._listen = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listen.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._listen.bind((host, port))
        except OSError:
            self._listen.close()
            if self._own_loop:
                self.loop.close()
            raise
        self._listen.listen(1 if self._wifi else 4)       # socket_e-puck2.c:110
        self._listen.setblocking(False)
        self.host = host
        self.port = self._listen.getsockname()[1]
        self.url = f"socket://{host}:{self.port}"
        self._conn: socket.socket | None = None
        self.task: WifiSocketTask | None = None
        self.accepted = 0
        self.tasks: list[WifiSocketTask] = []            # every connection's task (inspection)
        robot._attach(self)
        self.loop.set_reader(self._listen.fileno(), self._on_accept)

    @staticmethod
    def _write(fd: int, data: bytes) -> int:
        return os.write(fd, data)

    def _on_accept(self) -> None:
        if self._wifi and self._conn is not None and self.robot.link_up:
            return                     # the socket task is serving a client: the next waits
        try:
            conn, _ = self._listen.accept()
        except (BlockingIOError, OSError):
            return
        if not self.robot.link_up:
            conn.close()
            return
        self._drop_conn()
        conn.setblocking(False)
        if self.nodelay:
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._conn = conn
        self._out_fd = conn.fileno()
        self.accepted += 1
        self.robot.wifi_streaming = False    # the socket task waits for this client's first request
        self.loop.set_reader(conn.fileno(), self._on_readable)
        if self._wifi:
            self.loop.set_reader(self._listen.fileno(), None)      # accept() only in state 2
            self.task = WifiSocketTask(self.robot, self.robot.wifi_wedge_on_silent_close)
            self.tasks.append(self.task)
            self._schedule_loop(self.task, self._gen)

    # ------------------------------------------------ the WiFi socket task
    def _schedule_loop(self, task, gen) -> None:
        half = self._down.wifi_period() / 2          # a packet every second loop
        self.loop.call_at(time.monotonic() + half, lambda: self._task_loop(task, gen))

    def _task_loop(self, task, gen) -> None:
        if self.closed or task is not self.task or gen != self._gen:
            return
        if not self.robot.link_up:
            self._schedule_loop(task, gen)
            return
        sends = task.loop()
        if sends is None:                             # send() failed: back to accept()
            self._drop_conn()
            return
        now = time.monotonic()
        gap = self.robot.radio.wifi_tag_gap_s
        for k, piece in enumerate(sends):
            if self.robot.radio.ideal and gap <= 0:
                self._enqueue(piece)
            else:
                self._send(piece, now + gap * k)
        self._schedule_loop(task, gen)

    def _on_readable(self) -> None:
        conn = self._conn
        if conn is None:
            return
        try:
            data = conn.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            if self.task is None:
                self._drop_conn()
                return
            self.task.peer_closed()
            self.loop.set_reader(conn.fileno(), None)   # the task finds out by itself
            return
        if self.task is not None:
            self._task_input(data)
        else:
            self._handle_input(data)

    def _task_input(self, data: bytes) -> None:
        if not self.robot.link_up:
            return
        task, gen = self.task, self._gen
        if self.robot.radio.ideal:
            task.feed(data)
            return
        for t, piece in self._up.schedule(time.monotonic(), data):
            self.loop.call_at(t, lambda p=piece: self.task is task and self._gen == gen and task.feed(p))

    def _on_write_error(self) -> None:
        self._drop_conn()

    def _drop_conn(self) -> None:  # loop thread
        conn, self._conn = self._conn, None
        self._gen += 1
        self.task = None
        if conn is not None:
            self.robot.wifi_streaming = False
            self.loop.set_reader(conn.fileno(), None)
            self.loop.set_writer(conn.fileno(), None)
            self._writer_on = False
            self._out_fd = None
            self._out.clear()
            try:
                conn.close()
            except OSError:
                pass
        if self._wifi and not self.closed:
            self.loop.set_reader(self._listen.fileno(), self._on_accept)   # state 2: accept()

    def link_changed(self, up: bool) -> None:
        if not up:
            self.loop.call_soon(self._drop_conn)

    def _shutdown(self) -> None:
        if self.task is not None and self._conn is not None and self.robot.link_up:
            self._drain_task(self.task)
        self._drop_conn()
        self.loop.set_reader(self._listen.fileno(), None)
        self._listen.close()

    def _drain_task(self, task) -> None:
        """The server stops watching, the robot runs on: the commands it has
        received are applied by its next reading loops."""
        try:
            while True:
                data = self._conn.recv(65536)
                if not data:
                    break
                task.feed(data)
        except OSError:
            pass
        for _ in range(8):
            if not task.rx or task.blocked:
                break
            task.state = 3
            task.loop()


def serve_pty(robot: VirtualEpuck, loop: ServerLoop | None = None) -> PtyServer:
    """Serve ``robot`` on a new pty; ``server.path`` is the device to open."""
    return PtyServer(robot, loop)


def serve_tcp(robot: VirtualEpuck, port: int = 0, loop: ServerLoop | None = None,
              host: str = "127.0.0.1", nodelay: bool | None = None) -> TcpServer:
    """Serve ``robot`` on ``host``:``port`` (0: pick a free port; host: a
    127.x.y.z address; ``nodelay``: see :class:`TcpServer`)."""
    return TcpServer(robot, port, loop, host, nodelay)
