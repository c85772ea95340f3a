"""The e-puck "advanced SerCom" main loop, byte by byte, as the firmware runs it.

Read from GCtronic's public firmware (e-puck1 ``DemoGCtronic-complete/Asercom.c``,
e-puck2 ``src/epuck1x/Asercom2.c``) and ``../shared/reference/epuck_protocol.md``,
section "How the real firmware behaves".  What a PC client can notice:

* **Binary commands act as their bytes arrive.**  A byte with the high bit
  set opens a chain; each command runs as soon as its argument bytes are in
  (``-D`` sets the speed then), reading commands fill the answer buffer, and
  the buffer goes out at the closing 0x00.  Until that 0x00 every byte belongs
  to the chain: text sent after a lost 0x00 is swallowed (ASCII bytes are
  "silently ignored" opcodes).  A chain with no reading command gets no answer.
* Binary reading commands and their answer sizes: ``-a`` 6, ``-A`` 12, ``-b`` 2,
  ``-E`` 4, ``-g`` 6, ``-I`` 3 + image (40 x 40 RGB565 = 3200), ``-M`` 6,
  ``-N`` 16, ``-O`` 16, ``-Q`` 4, ``-t`` 1, ``-u`` 6; ``-W`` takes 3 argument
  bytes (I2C write) and answers nothing; e-puck2 adds 0xF7 (19 B), 0xF8 (103 B
  answer), 0xF6 (12 B).
* **Text lines are parsed with sscanf**: only the first letter selects the
  command, ``D``, ``D,100``, ``D,1,2,3`` are all accepted, missing values read
  as 0, numbers are 16-bit ``int`` (they wrap).  ``E`` echoes the raw ``D``
  values, unclamped.  ``V`` answers two lines.  ``L,n,v`` with n > 7 sets all
  ring LEDs.  After leading CR/LF the next byte starts a text line whatever
  it is.
* **Speed quantisation (e-puck1)**: the motor timer runs at
  10000 / floor(10000 / v) steps/s (800 commanded runs at 833).
* **0xF7 settings bit 2** sets the step counters to the given values; the
  speeds are left as they are.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from hil import epuck_codec as C

VERSION_LINES = (b"v,Version 1.2.2 August 2008 GCtronic\r\n", b"HW version: 1FFF\r\n")
IMAGE_MODE, IMAGE_W, IMAGE_H, IMAGE_ZOOM = 1, 40, 40, 8       # RGB565, 40 x 40
IMAGE_SIZE = IMAGE_W * IMAGE_H * 2


@dataclass(frozen=True)
class Other:
    """A command the codec has no type for (kept in the robot's history)."""

    what: str
    args: bytes = b""


def _neg(letter: str) -> int:
    return (0x100 - ord(letter)) & 0xFF


# opcode -> (letter, argument bytes); reading commands are answered by _answer()
_OPS = {_neg(c): (c, n) for c, n in (("D", 4), ("P", 4), ("L", 2), ("W", 3), ("w", 35),
                                      ("a", 0), ("A", 0), ("b", 0), ("E", 0), ("g", 0),
                                      ("I", 0), ("M", 0), ("N", 0), ("O", 0), ("Q", 0),
                                      ("t", 0), ("u", 0))}
_EPUCK2_OPS = {C.OP_SET_ACTUATORS: ("F7", C.Actuators.SIZE), C.OP_GET_SENSORS: ("F8", 0),
               C.OP_SET_RGB: ("F6", 12)}
_I16x2 = struct.Struct("<hh")


def quantise_epuck1(v: float) -> float:
    """The speed an e-puck1's stepper timer really runs at for command ``v``."""
    v = int(v)
    if v == 0:
        return 0.0
    return math.copysign(10000.0 / math.floor(10000.0 / abs(v)), v)


def scan_ints(line: bytes, n: int) -> list[int]:
    """``sscanf(line, "X,%d,%d...")`` as the firmware does it: stop at the first
    mismatch, missing values are 0, values are 16-bit ints."""
    out: list[int] = []
    i, size = 1, len(line)
    while len(out) < n:
        if i >= size or line[i] != 0x2C:           # literal ','
            break
        i += 1
        while i < size and line[i] in b" \t\r\n\v\f":
            i += 1
        j = i
        if j < size and line[j] in b"+-":
            j += 1
        k = j
        while k < size and 0x30 <= line[k] <= 0x39:
            k += 1
        if k == j:
            break
        out.append(C.wrap_int16(int(line[i:k])))
        i = k
    return out + [0] * (n - len(out))


def _set_body_led(r, v: int) -> None:
    r.body_led = r._led(r.body_led, v)


def _set_front_led(r, v: int) -> None:
    r.front_led = r._led(r.front_led, v)


# command letter -> (history record, what it does to the robot); D and P are also binary
_SETTERS = {"D": (C.SetSpeed, lambda r, left, right: r._set_speeds(left, right)),
            "P": (C.SetSteps, lambda r, left, right: r._set_counters(left, right)),
            "L": (C.SetLed, lambda r, n, v: r._ring_led(n, v)),
            "B": (C.SetBodyLed, _set_body_led),
            "F": (C.SetFrontLed, _set_front_led)}
# text setters: how many %d the firmware's sscanf reads, the acknowledgement line
_TEXT_SETTERS = {"D": (2, b"d\r\n"), "P": (2, b"p\r\n"), "L": (2, b"l\r\n"),
                 "B": (1, b"b\r\n"), "F": (1, b"f\r\n")}
# text readers: history record, the answer
_TEXT_READERS = {
    "E": (C.GetSpeed, lambda r: f"e,{r.raw_speeds[0]},{r.raw_speeds[1]}\r\n".encode()),  # raw, unclamped
    "Q": (C.GetSteps, lambda r: C.encode_text_reply(C.Steps(*r.step_counters()))),
    "N": (C.GetProximity, lambda r: C.encode_text_reply(C.Proximity(tuple(r.proximity)))),
    "O": (C.GetAmbient, lambda r: C.encode_text_reply(C.Ambient(tuple(r.ambient)))),
    "b": (C.GetBattery, lambda r: C.encode_text_reply(C.Battery(int(r.battery_raw)))),
    "V": (C.GetVersion, lambda r: b"".join(VERSION_LINES)),
}


class SercomFirmware:
    """One robot's SerCom loop.  ``robot`` is the :class:`VirtualEpuck` it drives."""

    def __init__(self, robot, epuck2: bool) -> None:
        self.robot = robot
        self.ops = dict(_OPS)
        if epuck2:
            self.ops.update(_EPUCK2_OPS)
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

    def feed(self, data: bytes) -> bytes:
        """Run the loop on ``data``; return what the robot sends back."""
        out = bytearray()
        for b in data:
            m = self._mode
            if m == "args":
                self._args.append(b)
                if len(self._args) == self._op[1]:
                    self._binary(self._op[0], bytes(self._args))
                    self._mode = "chain"
                continue
            if m == "chain":
                if b == 0:
                    out += self._answer
                    self._answer = bytearray()
                    self._mode = "top"
                else:
                    self._opcode(b)
                continue
            if m == "text":
                if b in (0x0D, 0x0A):
                    line, self._line = bytes(self._line), bytearray()
                    self._mode = "top"
                    out += self._text(line)
                else:
                    self._line.append(b)
                    if len(self._line) > C.TEXT_LINE_MAX:   # the firmware's buffer is 3300 B
                        self._line.clear()
                continue
            if m == "skip_crlf":
                if b in (0x0D, 0x0A):
                    continue
                self._line = bytearray([b])
                self._mode = "text"
                continue
            # top level
            if b >= 0x80:
                self._answer = bytearray()
                self._opcode(b)
                if self._mode == "top":
                    self._mode = "chain"
            elif b == 0:
                continue
            elif b in (0x0D, 0x0A):
                self._mode = "skip_crlf"
            else:
                self._line = bytearray([b])
                self._mode = "text"
        return bytes(out)

    # --------------------------------------------------------------- binary
    def _opcode(self, b: int) -> None:
        op = self.ops.get(b)
        if op is None:                # ASCII inside a chain, unknown opcodes: ignored
            self._mode = "chain"
            return
        if op[1]:
            self._op, self._args, self._mode = op, bytearray(), "args"
        else:
            self._mode = "chain"
            self._binary(op[0], b"")

    def _binary(self, what: str, args: bytes) -> None:
        r, a = self.robot, self._answer
        if what in ("D", "P"):                   # the same setters as the text commands
            record, apply = _SETTERS[what]
            values = _I16x2.unpack(args)
            r._log(record(*values))
            apply(r, *values)
        elif what == "L":
            r._log(C.SetLed(args[0], args[1]))
            if args[0] == 8:
                r.body_led = r._led(r.body_led, args[1])
            elif args[0] == 9:
                r.front_led = r._led(r.front_led, args[1])
            else:
                r._ring_led(args[0], args[1])
        elif what == "F7":
            acts = C.Actuators.decode(args)
            r._log(C.SetActuators(acts))
            r._actuators(acts)
        elif what == "F6":
            r._log(C.SetRgb(tuple(args)))
            r.rgb = tuple(args)
        elif what == "F8":
            r._log(C.GetSensors())
            a += r.sensor_packet().encode()
        elif what == "E":
            r._log(C.GetSpeed())
            a += _I16x2.pack(*(C.wrap_int16(v) for v in r.raw_speeds))
        elif what == "Q":
            r._log(C.GetSteps())
            a += _I16x2.pack(*r.step_counters())
        elif what == "N":
            r._log(C.GetProximity())
            a += struct.pack("<8H", *[int(v) & 0xFFFF for v in r.proximity])
        elif what == "O":
            r._log(Other("O"))
            a += struct.pack("<8H", *[int(v) & 0xFFFF for v in r.ambient])
        elif what == "b":
            r._log(C.GetBattery())
            a += struct.pack("<H", int(r.battery_raw) & 0xFFFF)
        elif what == "I":
            r._log(Other("I"))
            a += bytes([IMAGE_MODE, IMAGE_W, IMAGE_H]) + bytes(IMAGE_SIZE)
        else:                          # a A g M t u (sensor readings the twin does not model), W w
            r._log(Other(what, args))
            a += bytes({"a": 6, "A": 12, "g": 6, "M": 6, "t": 1, "u": 6}.get(what, 0))

    # ----------------------------------------------------------------- text
    def _text(self, line: bytes) -> bytes:
        r = self.robot
        letter = line[:1].decode("latin-1")
        if letter not in ("b", "g"):
            letter = letter.upper()
        if letter in _TEXT_SETTERS:
            n, ack = _TEXT_SETTERS[letter]
            record, apply = _SETTERS[letter]
            values = scan_ints(line, n)
            r._log(record(*values))
            apply(r, *values)
            return ack
        if letter in _TEXT_READERS:
            record, reply = _TEXT_READERS[letter]
            r._log(record())
            return reply(r)
        if letter == "S":
            r._log(C.Stop())
            r._set_speeds(0, 0)
            r._ring_led(8, 0)
            return b"s\r\n"
        if letter == "R":
            r._log(C.Reset())
            r._reboot()
            return b"r\r\n" + C.BANNER
        fixed = {"A": b"a,0,0,0\r\n", "C": f"c,{r.selector}\r\n".encode(), "g": b"g,0,0,0\r\n",
                 "I": f"i,{IMAGE_MODE},{IMAGE_W},{IMAGE_H},{IMAGE_ZOOM},{IMAGE_SIZE}\r\n".encode(),
                 "M": b"m,0,0,0\r\n", "T": b"t\r\n", "t": b"t,0\r\n", "U": b"u,0,0,0\r\n",
                 "W": b"w\r\n"}
        if letter in fixed:
            r._log(Other(letter, line))
            return fixed[letter]
        r._log(C.UnknownCommand(line))
        return C.NOT_FOUND_LINE
