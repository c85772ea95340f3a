"""The e-puck "advanced SerCom" main loop, byte by byte, as the firmware runs it.

Written from GCtronic's public firmware (our own code; the citations say where
each behaviour comes from):

* e-puck1: ``e-puck-library`` ``program/DemoGCtronic-complete/Asercom.c``
  @4b2b492 (cited ``Asercom.c:LINE``), with ``library/motor_led/
  advance_one_timer/e_led.c`` and ``e_motors.c``;
* e-puck2: ``e-puck2_main-processor`` ``src/epuck1x/Asercom2.c`` (the version
  with opcodes 0xEF-0xF8 and binary ``-Y``; upstream line numbers, see
  tests/firmware_conformance.py) and its ``epuck1x`` wrapper ``e_motors.c`` @26ac90e.

What a PC client can notice, and this module reproduces:

* **One static variable per sscanf target.**  ``D``, ``P``, ``L``, ``B``/``F``
  (one shared ``LED_action``), ``T``, ``W``, ``Y``, ``J`` parse with
  ``sscanf``; a value that is missing or does not parse leaves the variable
  as it was (Asercom.c:58, 644, 662, 680, 842, 926), so ``D,500,-400`` then ``D`` keeps
  (500, -400) and ``B,1`` then ``F`` turns the front LED on.  ``E`` prints
  those variables: after ``S`` (which stops the motors but not the variables,
  Asercom.c:951-954) it still prints the old speeds.  ``int`` is 16 bits on
  the e-puck1's dsPIC (values wrap) and 32 bits on the e-puck2's STM32.
* **Binary chains act as their bytes arrive** and the answer buffer goes out at
  the closing 0x00 (Asercom.c:257-592); e-puck1 ``-U`` sends its 600-byte
  microphone buffer at once, before the chain's answer (Asercom.c:523-531).
* **LED latches are one bit** on the e-puck1: ``e_set_led(n > 7, v)`` writes
  ``v`` into all eight (``L,8,2`` turns them off), ``v > 1`` toggles one LED
  (e_led.c); the e-puck2 wrapper sets each LED in turn, so there 2 toggles all.
* **e-puck2**: ``R`` is commented out (no reply, nothing reset); ``P`` and 0xF7
  settings bit 2 call ``e_set_steps_*``, which the epuck1x wrapper leaves
  empty (e_motors.c): the counters do not change, but ``E`` echoes the values.
"""
from __future__ import annotations

import math
import struct

from hil import epuck_codec as C
from hil.epuck_codec import BANNER                  # Asercom.c:117-119
from hil.plain_values import plain_maker

# ------------------------------------------------------------------ constants
VERSION = {False: b"v,Version 1.2.2 August 2008 GCtronic\r\n",   # Asercom.c:1013
           True: b"v,Version 2.0 January 2018 GCtronic\r\n"}     # Asercom2.c:1546
HW_VERSION = {False: 0x1FFF, True: 0xFFF7}          # EEPROM word; e-puck2: epuck1x DataEEPROM.c:6 ReadEE
RGB_565_MODE, GREY_SCALE_MODE = 1, 0
BUFFER_SIZE = 48 * 36 * 2                           # memory.h: DEFAULT_WIDTH * DEFAULT_HEIGHT * 2
REBOOT_S = 0.3       # e-puck1 R: reset, bootloader wait, e_acc_calibr(), banner (UNVERIFIED duration)
CALIBRATE_S = {False: 0.35, True: 0.85}   # K: busy loops (+ 400 + 100 ms sleeps on the e-puck2)
# the I2C devices a scan finds (register 0 read as a signed char >= 0): e-puck1.3 LSM330
# accelerometer 0x3C and gyro 0xD4; e-puck2 ToF 0x52 and IMU 0xD0 (plausible values)
I2C_DEVICES = {False: {0x3C: {0: 0}, 0xD4: {0: 0}}, True: {0x52: {0: 0}, 0xD0: {0: 0}}}
BATTERY_EMPTY_RAW, BATTERY_FULL_RAW = 2600, 3400

HELP_EPUCK = (   # Asercom.c:709-751 (Bluetooth, e-puck 1.3); Asercom2.c:1194 (use_bt)
    ('"A"', "Accelerometer"), ('"B,#"', "Body led 0=off 1=on 2=inverse"), ('"b"', "Battery value"),
    ('"C"', "Selector position"), ('"D,#,#"', "Set motor speed left,right"),
    ('"E"', "Get motor speed left,right"), ('"F,#"', "Front led 0=off 1=on 2=inverse"),
    ('"G"', "IR receiver"), ('"g"', "Gyro"), ('"H"', "Help"), ('"I"', "Get camera parameter"),
    ('"J,#,#,#,#,#,#"', "Set camera parameter mode,width,heigth,zoom(1,4 or 8),x1,y1"),
    ('"K"', "Calibrate proximity sensors"), ('"L,#,#"', "Led number,0=off 1=on 2=inverse"),
    ('"M"', "Floor sensors"), ('"N"', "Proximity"), ('"O"', "Light sensors"),
    ('"P,#,#"', "Set motor position left,right"), ('"Q"', "Get motor position left,right"),
    ('"R"', "Reset e-puck"), ('"S"', "Stop e-puck and turn off leds"),
    ('"T,#"', "Play sound 1-5 else stop sound"), ('"t"', "Temperature"),
    ('"U"', "Get microphone amplitude"), ('"V"', "Version of SerCom"),
    ('"W"', "Write I2C (mod,reg,val)"), ('"Y"', "Read I2C val=(mod,reg)"))
HELP_TEXT = b"\n" + b"".join(f"{k:<18}{v}\r\n".encode() for k, v in HELP_EPUCK)


def _neg(letter: str) -> int:
    return (0x100 - ord(letter)) & 0xFF


def wrap(v: int, bits: int) -> int:
    m = 1 << bits
    v &= m - 1
    return v - m if v >= m >> 1 else v


def quantise_epuck1(v: float) -> float:
    """The speed an e-puck1's stepper timer really runs at for command ``v``
    (e_motors.c: agenda cycle ``10000 / v`` in integer 0.1 ms ticks)."""
    v = int(v)
    if v == 0:
        return 0.0
    return math.copysign(10000.0 / math.floor(10000.0 / abs(v)), v)


def sscanf_ints(line: bytes, n: int, current: list[int], bits: int = 16) -> list[int]:
    """``sscanf(line, "X,%d,%d...", ...)``: values assigned up to the first
    mismatch; the rest keep ``current`` (the firmware's static variables)."""
    out = list(current)
    i, size = 1, len(line)
    for k in range(n):
        if i >= size or line[i] != 0x2C:            # literal ','
            break
        i += 1
        while i < size and line[i] in b" \t\r\n\v\f":
            i += 1
        j = i + 1 if i < size and line[i] in b"+-" else i
        e = j
        while e < size and 0x30 <= line[e] <= 0x39:
            e += 1
        if e == j:
            break
        out[k] = wrap(int(line[i:e]), bits)
        i = e
    return out


# binary opcodes: letter -> argument bytes (Asercom.c:260-569; Asercom2.c:296-1030)
_E1_OPS = {"a": 0, "A": 0, "b": 0, "D": 4, "E": 0, "g": 0, "I": 0, "L": 2, "M": 0, "N": 0,
           "O": 0, "P": 4, "Q": 0, "t": 0, "u": 0, "U": 0, "W": 3, "w": 35}
_E2_OPS = dict(_E1_OPS, Y=2)
_E2_EXTRA = {0xF8: ("F8", 0), 0xF7: ("F7", C.Actuators.SIZE), 0xF6: ("F6", 12), 0xF5: ("F5", 0),
             0xF4: ("F4", 0), 0xF3: ("F3", 0), 0xF2: ("F2", 0), 0xF1: ("F1", 1), 0xF0: ("F0", 1),
             0xEF: ("EF", 1)}     # Asercom2.c:296-727 (a fork's case 0x12 / 0xEE is not upstream)
# fixed-size binary answers of sensors the twin does not model (zeros)
_ZERO_ANSWERS = {False: {"a": 6, "A": 12, "g": 6, "t": 1, "u": 6, "M": 10},
                 True: {"a": 6, "A": 12, "g": 6, "t": 1, "u": 6, "M": 8, "F5": 1, "F4": 8,
                        "F3": 2, "F2": 1, "F1": 1, "F0": 1, "EF": 1}}
_U16x2 = struct.Struct("<HH")
_I16x2 = struct.Struct("<hh")
_MIC_BUFFER = 600                                 # Asercom.c:526: e_send_uart1_char(ptr, 600)


_set_speed = plain_maker(C.SetSpeed)   # C.SetSpeed(left, right), for the history
_GET_SPEED = C.GetSpeed()                                  # a frozen, field-less value: one serves every entry


class SercomFirmware:
    """One robot's SerCom loop.  ``robot`` is the :class:`VirtualEpuck` it drives."""

    def __init__(self, robot, epuck2: bool) -> None:
        self.robot = robot
        self.epuck2 = bool(epuck2)
        self.bits = 32 if epuck2 else 16              # sizeof(int) on the STM32 / dsPIC
        self.ops = {_neg(k): (k, n) for k, n in (_E2_OPS if epuck2 else _E1_OPS).items()}
        if epuck2:
            self.ops.update(_E2_EXTRA)
        # opcode -> (name, argument bytes, handler or None: _binary's generic answer)
        self._ops = {b: (k, n, _BINARY.get(k)) for b, (k, n) in self.ops.items()}
        # the static variables of run_asercom() (Asercom.c:57-62)
        self.speed = [0, 0]                 # speedl, speedr
        self.position = [0, 0]              # positionl, positionr
        self.led = [0, 0]                   # LED_nbr, LED_action (B and F share LED_action)
        self.sound = 0
        self.i2c = [0, 0, 0]                # mod, reg, val
        self.cam = [RGB_565_MODE, 40, 40, 8, -1, -1]   # mode, width, height, zoom, x1, y1
        self.cam_size = 40 * 40 * 2
        self.bus = {a: dict(regs) for a, regs in I2C_DEVICES[self.epuck2].items()}
        self.pause: tuple[float, bytes] | None = None  # (seconds busy, what it prints after)
        self.held = bytearray()                         # input that waits while busy
        self.reset()

    def reset(self) -> None:
        self._mode = "top"           # top | skip_crlf | text | chain | args
        self._line = bytearray()
        self._answer = bytearray()
        self._op: tuple[str, int] | None = None
        self._args = bytearray()

    @property
    def in_chain(self) -> bool:
        return self._mode in ("chain", "args")

    # ------------------------------------------------------------ the loop
    def feed(self, data: bytes) -> bytes:
        """Run the loop on ``data``; return what the robot sends back now.  A
        command that keeps the firmware busy (``K``) sets :attr:`pause`; the
        rest of ``data`` waits in :attr:`held`."""
        out = bytearray()
        if type(data) is not bytes:
            data = bytes(data)
        robot, ops = self.robot, self._ops
        k, n = 0, len(data)
        while k < n:
            if self.pause is not None or robot._rebooting:
                if self.pause is not None:
                    self.held += data[k:]
                break
            m = self._mode
            if m == "top" and data[k] >= 0x80:   # if (c < 0): binary mode (as _byte does)
                self._answer = bytearray()
                self._mode = m = "chain"
            if m == "chain":                 # the chain's opcodes and their arguments (Asercom.c:257-592)
                answer = self._answer
                while k < n:
                    b = data[k]
                    k += 1
                    if b == 0:               # } while (c); then send the answer
                        self._mode = "top"   # (the next chain starts a new answer)
                        if k == n and not out:
                            return bytes(answer)     # the usual write: one whole chain
                        out += answer
                        break
                    op = ops.get(b)
                    if op is None:           # default: silently ignored
                        continue
                    what, size, handler = op
                    if size:
                        if n - k < size:     # the arguments end in a later write
                            self._op, self._args, self._mode = op, bytearray(data[k:]), "args"
                            k = n
                            break
                        args = data[k:k + size]
                        k += size
                    else:
                        args = b""
                    sent = (handler(self, robot, answer, args) if handler is not None
                            else self._binary(what, args))
                    if sent:
                        out += sent
                    # no binary command makes the firmware busy or reboots it
                    # (only text K and R do), so the test above need not run here
                continue
            if m == "args":
                # a binary command's argument bytes at once: byte by byte they
                # only collect (no answer, no state change) until the last one
                size = self._op[1]
                take = min(size - len(self._args), n - k)
                self._args += data[k:k + take]
                k += take
                if len(self._args) == size:
                    self._mode = "chain"
                    out += self._binary(self._op[0], bytes(self._args))
                continue
            out += self._byte(data[k])
            k += 1
        return bytes(out)

    def _byte(self, b: int) -> bytes:
        # a text byte (top, skip_crlf, text); a binary chain's bytes are taken by feed itself
        m = self._mode
        if m == "text":
            if b in (0x0D, 0x0A):                      # the line ends at CR or LF
                line, self._line = bytes(self._line), bytearray()
                self._mode = "top"
                return self._text(line)
            self._line.append(b)
            if len(self._line) > BUFFER_SIZE:
                self._line.clear()
            return b""
        if m == "skip_crlf":                           # Asercom.c:594-600: any next byte
            if b not in (0x0D, 0x0A):
                self._line = bytearray([b])
                self._mode = "text"
            return b""
        # (top: a byte >= 0x80 starts a binary chain, Asercom.c "if (c < 0)": feed takes it)
        if b in (0x0D, 0x0A):
            self._mode = "skip_crlf"
        elif b != 0:
            self._line = bytearray([b])
            self._mode = "text"
        return b""

    # -------------------------------------------------------------- binary
    def _arg16(self, args: bytes, k: int) -> int:
        # (unsigned char) c1 + ((unsigned int) c2 << 8): int16 on the dsPIC, 0..65535 on the STM32
        v = args[2 * k] | args[2 * k + 1] << 8
        return v if self.epuck2 else wrap(v, 16)

    def _binary(self, what: str, args: bytes) -> bytes:
        """One binary command; returns bytes sent at once (only e-puck1 ``-U``)."""
        r, a = self.robot, self._answer
        handler = _BINARY.get(what)
        if handler is not None:
            return handler(self, r, a, args) or b""
        n = _ZERO_ANSWERS[self.epuck2].get(what)
        r._log(_Other(what, args))
        if n is not None:
            a += bytes(n)
        return b""

    def _b_speed(self, r, a, args):                    # Asercom.c:339-358
        # _arg16 of both: int16 on the dsPIC, 0..65535 on the STM32
        s16 = _I16x2.unpack(args)
        speed = _U16x2.unpack(args) if self.epuck2 else s16
        self.speed = list(speed)
        r.history.append((r.clock(), _set_speed(s16[0], s16[1])))     # r._log, inlined
        r._motors(speed[0], speed[1])

    def _b_steps(self, r, a, args):                    # Asercom.c:473-492
        self.position = [self._arg16(args, 0), self._arg16(args, 1)]
        r._log(C.SetSteps(*(wrap(v, 16) for v in self.position)))
        self._set_steps(r, *self.position)

    def _set_steps(self, r, left, right):
        if not self.epuck2:                            # e-puck2 e_set_steps_*: empty (e_motors.c)
            r._set_counters(wrap(left, 16), wrap(right, 16))

    def _b_led(self, r, a, args):                      # Asercom.c:395-418 (c1, c2 are chars)
        n, v = wrap(args[0], 8), wrap(args[1], 8)
        r._log(C.SetLed(args[0], args[1]))
        if n == 8:
            r.body_led = _set1(r.body_led, v)
        elif n == 9:
            r.front_led = _set1(r.front_led, v)
        else:
            r.e_set_led(n, v)

    def _b_get_speed(self, r, a, args):                # Asercom.c:359-364
        r.history.append((r.clock(), _GET_SPEED))                     # r._log, inlined
        speed = self.speed
        a += _U16x2.pack(speed[0] & 0xFFFF, speed[1] & 0xFFFF)

    def _b_get_steps(self, r, a, args):
        r._log(C.GetSteps())
        a += _I16x2.pack(*r.step_counters())

    def _b_prox(self, r, a, args):
        r._log(C.GetProximity())
        a += struct.pack("<8H", *[int(v) & 0xFFFF for v in r.proximity])

    def _b_ambient(self, r, a, args):
        r._log(C.GetAmbient())
        a += struct.pack("<8H", *[int(v) & 0xFFFF for v in r.ambient])

    def _b_battery(self, r, a, args):                  # Asercom.c:327-337 (e-puck 1.3: raw)
        r._log(C.GetBattery())
        a += struct.pack("<H", int(r.battery_raw) & 0xFFFF)

    def _b_image(self, r, a, args):                    # Asercom.c:385-394
        r._log(_Other("I"))
        mode, w, h = self.cam[:3]
        a += bytes([mode & 0xFF, w & 0xFF, h & 0xFF]) + bytes(self.cam_size)

    def _b_mic_buffer(self, r, a, args):               # Asercom.c:523-531 / Asercom2.c:964: commented out
        r._log(_Other("U"))
        if self.epuck2:
            return b""
        a.append(0)                                    # e_last_mic_scan_id
        return bytes(_MIC_BUFFER)                      # sent at once, before the answer

    def _b_i2c_write(self, r, a, args):                # Asercom.c:533-542
        r._log(_Other("W", args))
        self.i2c = [args[0], args[1], args[2]]
        self._i2c_write(*args)

    def _b_i2c_read(self, r, a, args):                 # Asercom2.c:1017 (binary 'Y')
        r._log(_Other("Y", args))
        self.i2c[:2] = [args[0], args[1]]
        a.append(self._i2c_read(args[0], args[1]) & 0xFF)

    def _b_rgb_panel(self, r, a, args):                # Asercom.c:543-567: 35 bytes to I2C 176
        r._log(_Other("w", args))

    def _b_actuators(self, r, a, args):                # Asercom2.c:470 (0xF7: speedl/speedr :503, bit 2 :506)
        acts = C.Actuators.decode(args)
        r._log(C.SetActuators(acts))
        self.speed = [args[1] | args[2] << 8, args[3] | args[4] << 8]   # unsigned on the STM32
        if acts.settings & 0x04:
            self._set_steps(r, *self.speed)
        else:
            r._motors(*self.speed)
        r.actuator_leds(acts.leds)
        r.rgb = tuple(acts.rgb)

    def _b_rgb(self, r, a, args):                      # Asercom2.c:574 (0xF6)
        r._log(C.SetRgb(tuple(args)))
        r.rgb = tuple(args)

    def _b_sensors(self, r, a, args):                  # Asercom2.c:296 (0xF8): 103 bytes
        r._log(C.GetSensors())
        a += r.sensor_packet().encode()

    # ------------------------------------------------------------------ I2C
    def _i2c_read(self, mod: int, reg: int) -> int:
        regs = self.bus.get(mod & 0xFF)
        return -1 if regs is None else wrap(regs.get(reg & 0xFF, 0), 8)

    def _i2c_write(self, mod: int, reg: int, val: int) -> None:
        regs = self.bus.get(mod & 0xFF)
        if regs is not None:
            regs[reg & 0xFF] = val & 0xFF

    # ----------------------------------------------------------------- text
    def _text(self, line: bytes) -> bytes:
        r = self.robot
        letter = line[:1].decode("latin-1")
        if letter not in ("b", "g"):                   # Asercom.c:611-613
            letter = letter.upper() if letter.isascii() else letter
        handler = _TEXT.get(letter)
        if handler is None:
            r._log(C.UnknownCommand(line))
            return C.NOT_FOUND_LINE                    # Asercom.c:1063-1069
        return handler(self, r, line)

    def _scan(self, line, n, current):
        return sscanf_ints(line, n, current, self.bits)

    def _t_speed(self, r, line):                       # Asercom.c:661-670
        self.speed = self._scan(line, 2, self.speed)
        r._log(C.SetSpeed(*(wrap(v, 16) for v in self.speed)))
        r._motors(*self.speed)
        return b"d\r\n"

    def _t_get_speed(self, r, line):                   # Asercom.c:671-678
        r._log(C.GetSpeed())
        return f"e,{self.speed[0]},{self.speed[1]}\r\n".encode()

    def _t_steps(self, r, line):                       # Asercom.c:925-934
        self.position = self._scan(line, 2, self.position)
        r._log(C.SetSteps(*(wrap(v, 16) for v in self.position)))
        self._set_steps(r, *self.position)
        return b"p\r\n"

    def _t_get_steps(self, r, line):
        r._log(C.GetSteps())
        return C.encode_text_reply(C.Steps(*r.step_counters()))

    def _t_led(self, r, line):                         # Asercom.c:841-849
        self.led = self._scan(line, 2, self.led)
        r._log(C.SetLed(*self.led))
        r.e_set_led(*self.led)
        return b"l\r\n"

    def _t_body(self, r, line):                        # Asercom.c:643-651: LED_action
        self.led[1] = self._scan(line, 1, self.led[1:])[0]
        r._log(C.SetBodyLed(self.led[1]))
        r.body_led = _set1(r.body_led, self.led[1])
        return b"b\r\n"

    def _t_front(self, r, line):                       # Asercom.c:679-687: the same LED_action
        self.led[1] = self._scan(line, 1, self.led[1:])[0]
        r._log(C.SetFrontLed(self.led[1]))
        r.front_led = _set1(r.front_led, self.led[1])
        return b"f\r\n"

    def _t_stop(self, r, line):                        # Asercom.c:951-960: speedl/speedr kept
        r._log(C.Stop())
        r._motors(0, 0)
        r.e_set_led(8, 0)
        return b"s\r\n"

    def _t_reset(self, r, line):                       # Asercom.c:943-950; Asercom2.c:1465-1472: commented out
        r._log(C.ResetRobot())
        if self.epuck2:
            return b""
        r.begin_reboot()
        return b"r\r\n"

    def _t_battery(self, r, line):                     # Asercom.c:631-642 (e-puck 1.3)
        r._log(C.GetBattery())
        raw = int(r.battery_raw)
        pct = round(100 * (raw - BATTERY_EMPTY_RAW) / (BATTERY_FULL_RAW - BATTERY_EMPTY_RAW))
        return f"b,{raw} ({max(0, min(100, pct))}%)\r\n".encode()

    def _t_version(self, r, line):                     # Asercom.c:1011-1023
        r._log(C.GetVersion())
        return VERSION[self.epuck2] + f"HW version: {HW_VERSION[self.epuck2]:X}\r\n".encode()

    def _t_prox(self, r, line):
        r._log(C.GetProximity())
        return C.encode_text_reply(C.Proximity(tuple(r.proximity)))

    def _t_ambient(self, r, line):
        r._log(C.GetAmbient())
        return C.encode_text_reply(C.Ambient(tuple(r.ambient)))

    def _t_fixed(self, r, line):
        letter = line[:1].decode("latin-1")
        letter = letter if letter in ("b", "g") else letter.upper()
        r._log(_Other(letter, line))
        return _FIXED[letter](self, r)

    def _t_sound(self, r, line):                       # Asercom.c:961-988
        self.sound = self._scan(line, 1, [self.sound])[0]
        r._log(_Other("T", line))
        return b"t\r\n"

    def _t_camera(self, r, line):                      # Asercom.c:796-822
        r._log(_Other("J", line))
        cam = self._scan(line, 6, self.cam[:4] + [-1, -1])
        mode, w, h = cam[:3]
        size = w * h if mode == GREY_SCALE_MODE else w * h * 2
        limit = BUFFER_SIZE - 3 if self.epuck2 else BUFFER_SIZE     # Asercom2.c:9, 1331: IMAGE_MAX_SIZE
        if size > limit:
            cam[:3], size = [RGB_565_MODE, 40, 40], 40 * 40 * 2
        self.cam, self.cam_size = cam, size
        return b"j\r\n"

    def _t_calibrate(self, r, line):                   # Asercom.c:823-840: two lines, busy between
        r._log(_Other("K", line))
        r.e_set_led(8, 1)
        self.pause = (CALIBRATE_S[self.epuck2], b"k, Calibration finished\r\n")
        return b"k, Starting calibration - Remove any object in sensors range\r\n"

    def calibrated(self) -> None:
        self.robot.e_set_led(8, 0)                     # e_led_clear()

    def _t_i2c_write(self, r, line):                   # Asercom.c:1024-1032
        self.i2c = self._scan(line, 3, self.i2c)
        r._log(_Other("W", line))
        self._i2c_write(*self.i2c)
        return b"w\r\n"

    def _t_i2c_read(self, r, line):                    # Asercom.c:1033-1049
        self.i2c[:2] = self._scan(line, 2, self.i2c[:2])
        r._log(_Other("Y", line))
        mod, reg = self.i2c[:2]
        self.i2c[2] = self._i2c_read(mod, reg)
        return f"y,{mod},{reg}\r\ny,{self.i2c[2]}\r\n".encode()

    def _t_i2c_scan(self, r, line):                    # Asercom.c:1050-1062
        r._log(_Other("Z", line))
        out = []
        for j in range(2, 255, 2):
            val = self._i2c_read(j, 0)
            if val >= 0:
                out.append(f"{j}: {val}\r\n")
        return "".join(out).encode()


def _set1(current: bool, value: int) -> bool:
    """e_set_body_led / e_set_front_led (e_led.c): ``unsigned value > 1`` toggles."""
    return (not current) if (value & 0xFFFF) > 1 else bool(value)


class _Other:
    """A command the codec has no type for (kept in the robot's history)."""

    __slots__ = ("what", "args")

    def __init__(self, what: str, args: bytes = b"") -> None:
        self.what, self.args = what, bytes(args)

    def __eq__(self, other):
        return isinstance(other, _Other) and (self.what, self.args) == (other.what, other.args)

    def __repr__(self) -> str:
        return f"Other({self.what!r}, {self.args!r})"


Other = _Other


# text answers of sensors the twin does not model: plausible zeros, the firmware's format
_FIXED = {
    "A": lambda f, r: b"a,0,0,0\r\n",                                     # Asercom.c:615-630
    "C": lambda f, r: f"c,{r.selector}\r\n".encode(),                     # Asercom.c:652-660
    "G": lambda f, r: b"g IR check : 0x0, address : 0x0, data : 0x0\r\n",  # Asercom.c:689-694
    "g": lambda f, r: b"g,0,0,0\r\n",                                     # Asercom.c:696-707
    "H": lambda f, r: HELP_TEXT,                                          # Asercom.c:709-789
    "I": lambda f, r: ("i,{},{},{},{},{}\r\n".format(*f.cam[:4], f.cam_size)).encode(),  # :790-795
    "M": lambda f, r: b"m,0,0,0,0,0\r\n",                                 # Asercom.c:850-896
    "t": lambda f, r: b"t,0\r\n",                                         # Asercom.c:990-1002
    "U": lambda f, r: b"u,0,0,0\r\n",                                     # Asercom.c:1003-1010
}

_TEXT = {"D": SercomFirmware._t_speed, "E": SercomFirmware._t_get_speed,
         "P": SercomFirmware._t_steps, "Q": SercomFirmware._t_get_steps,
         "L": SercomFirmware._t_led, "B": SercomFirmware._t_body, "F": SercomFirmware._t_front,
         "S": SercomFirmware._t_stop, "R": SercomFirmware._t_reset,
         "b": SercomFirmware._t_battery, "V": SercomFirmware._t_version,
         "N": SercomFirmware._t_prox, "O": SercomFirmware._t_ambient,
         "T": SercomFirmware._t_sound, "J": SercomFirmware._t_camera,
         "K": SercomFirmware._t_calibrate, "W": SercomFirmware._t_i2c_write,
         "Y": SercomFirmware._t_i2c_read, "Z": SercomFirmware._t_i2c_scan,
         **{k: SercomFirmware._t_fixed for k in _FIXED}}

_BINARY = {"D": SercomFirmware._b_speed, "P": SercomFirmware._b_steps, "L": SercomFirmware._b_led,
           "E": SercomFirmware._b_get_speed, "Q": SercomFirmware._b_get_steps,
           "N": SercomFirmware._b_prox, "O": SercomFirmware._b_ambient,
           "b": SercomFirmware._b_battery, "I": SercomFirmware._b_image,
           "U": SercomFirmware._b_mic_buffer, "W": SercomFirmware._b_i2c_write,
           "Y": SercomFirmware._b_i2c_read, "w": SercomFirmware._b_rgb_panel,
           "F7": SercomFirmware._b_actuators, "F6": SercomFirmware._b_rgb,
           "F8": SercomFirmware._b_sensors}
