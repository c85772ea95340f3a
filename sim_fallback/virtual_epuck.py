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

* ``serve_pty(robot)`` -> :class:`~sim_fallback.robot_servers.PtyServer`;
  ``server.path`` (also ``str(server)``/``os.fspath``) is a pty slave the
  stack opens exactly as it would ``/dev/rfcomm0``;
* ``serve_tcp(robot, port=0, host="127.0.0.1")`` ->
  :class:`~sim_fallback.robot_servers.TcpServer` on a loopback address (WiFi
  robots: each its own 127.0.0.x, port 1000); ``server.url`` is
  ``socket://HOST:PORT``.  A WiFi robot serves one client at a time (the next
  waits in the listen backlog), sends nothing before the first valid command
  and sets no TCP_NODELAY, as the firmware; SerCom over TCP (a test
  convenience) answers every write, a new client replaces the old;
* ``robot.open_loopback()`` -> :class:`~sim_fallback.loopback_port.LoopbackPort`,
  an in-process "cable" whose ``write`` runs the firmware synchronously, so a
  lockstep trial in simulated time is deterministic
  (``hil.epuck_link.open_loopback_link``; WiFi over it: whole requests, one
  packet each with ``wifi_stream=False``).

Servers share a :class:`~sim_fallback.server_loop.ServerLoop` (one daemon
``select`` thread; pass ``loop=`` to host many robots on one thread) and stop
with ``close()``.  A process that plays robots runs as hardware does with
:func:`sim_fallback.realtime.run_as_hardware`.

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
import threading
import time
from typing import Callable, Protocol

from hil import epuck_codec as C
from hil.model import EPUCK1, EPUCK2, RobotSpec
from sim_fallback.loopback_port import LoopbackPort
from sim_fallback.radio import IDEAL, RadioModel
from sim_fallback.robot_servers import PtyServer, TcpServer
from sim_fallback.sercom_firmware import REBOOT_S, SercomFirmware, quantise_epuck1
from sim_fallback.server_loop import ServerLoop

# ------------------------------------------------------------------ constants
FIRMWARE_OF = {"epuck1": ("epuck1", "sercom"), "epuck1-text": ("epuck1", "sercom"),
               "epuck1-binary": ("epuck1", "sercom"), "epuck2": ("epuck2", "sercom"),
               "epuck2-wifi": ("epuck2", "wifi")}
BATTERY_FULL_RAW = 3400     # ~4.15 V at raw / 819.2 (UNVERIFIED scale)
LOW_BATTERY_READING_RAW = 2700      # ~3.3 V: below hil.limits.BATTERY_LOW_RAW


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
        left = ((int(left) + 32768) & 0xFFFF) - 32768          # C.wrap_int16, inlined
        right = ((int(right) + 32768) & 0xFFFF) - 32768
        left = -m if left < -m else m if left > m else left      # _clamp, inlined
        right = -m if right < -m else m if right > m else right
        self.speeds = (left, right)
        if self.motor_quantisation:
            ws = (quantise_epuck1(left), quantise_epuck1(right))
        else:
            ws = (float(left), float(right))
        self.wheel_speeds = ws
        self.wheels.set_wheel_speeds(ws[0], ws[1])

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
            if self.framing == "wifi":
                out = bytearray()
                for req in self._wifi.feed(data):
                    out += self._wifi_request(req)
                out = bytes(out)
            elif self._rebooting:
                return b""                         # the UART is not read while it boots
            else:
                fw = self._firmware
                out = fw.feed(data)
                if fw.pause is not None:
                    self._schedule_pause(fw)
            if out and self._prefix_next_reply:
                out = self._prefix_next_reply + out
                self._prefix_next_reply = b""
            return out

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
    def open_loopback(self) -> LoopbackPort:
        """A new in-process cable to this robot (see :class:`LoopbackPort`)."""
        return LoopbackPort(self)


# ======================================================= how it is reached
def serve_pty(robot: VirtualEpuck, loop: ServerLoop | None = None) -> PtyServer:
    """Serve ``robot`` on a new pty; ``server.path`` is the device to open."""
    return PtyServer(robot, loop)


def serve_tcp(robot: VirtualEpuck, port: int = 0, loop: ServerLoop | None = None,
              host: str = "127.0.0.1", nodelay: bool | None = None) -> TcpServer:
    """Serve ``robot`` on ``host``:``port`` (0: pick a free port; host: a
    127.x.y.z address; ``nodelay``: see :class:`~sim_fallback.robot_servers.TcpServer`)."""
    return TcpServer(robot, port, loop, host, nodelay)
