"""Pure codecs for the e-puck wire protocols (no I/O, no threads, no clocks).

Both sides of every protocol live here, so the PC link (``hil.epuck_link``) and
the fallback's virtual robot (``sim_fallback.virtual_epuck``) share one
definition of the bytes (see ``/work/shared/reference/epuck_protocol.md``):

* e-puck1 "SerCom" text mode: :func:`encode_text_command` (PC side),
  :class:`TextCommandParser` (robot side), :func:`encode_text_reply` (robot
  side) and :class:`TextReplyDecoder` (PC side).  The decoder skips the
  power-up/reset banner (wherever it appears), ``z,Command not found`` and
  stray lines, and resynchronises on a reply that follows garbage on the same
  line.
* binary mode (e-puck1 and e-puck2 "advanced sercom"):
  :func:`encode_binary_chain` / :class:`BinaryCommandParser` and
  :func:`encode_binary_replies` / :class:`BinaryReplyDecoder`.  Binary replies
  carry no framing, so the PC decoder must be told what a chain will answer
  (:meth:`BinaryReplyDecoder.expect`); bytes nobody asked for are discarded
  and counted.
* e-puck2 combined cycle: ``encode_binary_chain([SetActuators(...), GetSensors()])``
  (``F7 + 19 B + F8 + 00``) answered by the 103-byte :class:`SensorPacket`.
* e-puck2 WiFi framing: :func:`encode_wifi_request` / :class:`WifiRequestParser`
  and :func:`encode_wifi_reply` / :class:`WifiReplyDecoder` (tags 0x01 image,
  0x02 sensors (104 B), 0x03 empty).

All incremental decoders/parsers have ``feed(data: bytes) -> list`` and accept
arbitrarily split or merged reads.  Noise is reported as :class:`Banner`,
:class:`CommandNotFound` and :class:`Stray` items so a caller can count it; use
:func:`is_noise` to filter.
"""
from __future__ import annotations

import math
import numbers
import struct
from dataclasses import dataclass, field
from typing import Iterable, Sequence, Union

# ===================================================================== limits
INT16_MIN, INT16_MAX = -32768, 32767
TEXT_LINE_MAX = 512  # a longer line without terminator is garbage

BANNER = (b"\x0c\x07WELCOME to the SerCom protocol on e-Puck\r\n"
          b"the EPFL education robot type \"H\" for help\r\n")
NOT_FOUND_LINE = b"z,Command not found\r\n"


def wrap_int16(value: int) -> int:
    """Wrap an integer to the int16 range as a 16-bit counter does."""
    return ((int(value) + 32768) & 0xFFFF) - 32768


def _check_int16(name: str, value: int) -> int:
    if type(value) is int and INT16_MIN <= value <= INT16_MAX:
        return value
    if isinstance(value, bool) or not isinstance(value, int):
        try:
            iv = int(value)
        except (TypeError, ValueError):
            raise TypeError(f"{name} must be an integer, got {value!r}") from None
        if iv != value:
            raise TypeError(f"{name} must be an integer, got {value!r}")
        value = iv
    if not INT16_MIN <= value <= INT16_MAX:
        raise ValueError(f"{name}={value} does not fit in int16")
    return value


class UnsafeWheelCommand(ValueError):
    """A wheel command that must never reach a robot (non-finite, out of range)."""


def check_wheel_steps(left, right, limit: int) -> tuple[int, int]:
    """THE choke point (DESIGN.md decision 9): every wheel command passes here
    right before a link encodes it, whatever produced it.

    Each value must be a real number, finite and within ``+-limit`` steps/s
    (the firmware's limit); it becomes a Python ``int`` by rounding a float
    already known to be in range, so the conversion cannot wrap (numpy's
    ``rint(nan).astype(int)`` is INT64_MIN, which is refused here, not
    clamped).  Raises :class:`UnsafeWheelCommand` (a ``ValueError``) or
    ``TypeError``; never returns a value it did not check."""
    return _wheel_value("left", left, limit), _wheel_value("right", right, limit)


def _wheel_value(name: str, v, limit: int) -> int:
    # fast paths for the common exact types (same checks, same result)
    t = type(v)
    if t is int:
        if -limit <= v <= limit:
            return v
    elif t is float or isinstance(v, float):     # numpy.float64 is a float
        f = float(v)
        if -limit - 0.5 < f < limit + 0.5:       # false for nan and +-inf
            iv = int(round(f))
            if -limit <= iv <= limit:
                return iv
    return _wheel_value_checked(name, v, limit)


def _wheel_value_checked(name: str, v, limit: int) -> int:
    if isinstance(v, bool) or type(v).__name__ == "bool_" or not isinstance(v, numbers.Real):
        raise TypeError(f"{name} wheel speed must be a number of steps/s, got {v!r}")
    if isinstance(v, numbers.Integral):
        iv = int(v)                        # exact: no float round trip
    else:
        f = float(v)
        if not math.isfinite(f):
            raise UnsafeWheelCommand(f"{name} wheel speed must be finite, got {v!r}")
        if not -limit - 0.5 < f < limit + 0.5:
            raise UnsafeWheelCommand(f"{name} wheel speed {v!r} steps/s is outside +-{limit}")
        iv = int(round(f))
    if not -limit <= iv <= limit:
        raise UnsafeWheelCommand(f"{name} wheel speed {v!r} steps/s is outside +-{limit}")
    return iv


def _check_u8(name: str, value: int, hi: int = 255) -> int:
    value = int(value)
    if not 0 <= value <= hi:
        raise ValueError(f"{name}={value} out of range 0..{hi}")
    return value


# =================================================================== commands
@dataclass(frozen=True)
class SetSpeed:          # D
    left: int
    right: int


@dataclass(frozen=True)
class GetSpeed:          # E
    pass


@dataclass(frozen=True)
class GetSteps:          # Q
    pass


@dataclass(frozen=True)
class SetSteps:          # P
    left: int
    right: int


@dataclass(frozen=True)
class Stop:              # S (text only; binary stop is SetSpeed(0, 0))
    pass


@dataclass(frozen=True)
class SetLed:            # L: index 0-7 ring (text: >7 = all); binary: 8 body, 9 front
    index: int
    value: int           # 0 off, 1 on, 2 toggle


@dataclass(frozen=True)
class SetBodyLed:        # B
    value: int


@dataclass(frozen=True)
class SetFrontLed:       # F
    value: int


@dataclass(frozen=True)
class GetProximity:      # N
    pass


@dataclass(frozen=True)
class GetAmbient:        # O (text only)
    pass


@dataclass(frozen=True)
class GetBattery:        # b
    pass


@dataclass(frozen=True)
class GetVersion:        # V (text only)
    pass


@dataclass(frozen=True)
class ResetRobot:             # R (text only)
    pass


@dataclass(frozen=True)
class Actuators:
    """The e-puck2 19-byte "set all actuators" payload."""

    left: int = 0                  # steps/s (or step target when settings bit2)
    right: int = 0
    settings: int = 0              # bit0 calibrate IR, bit1 obstacle avoidance, bit2 step targets
    leds: int = 0                  # bit0 LED1, bit1 LED3, bit2 LED5, bit3 LED7, bit4 body, bit5 front
    rgb: tuple[int, ...] = (0,) * 12   # RGB LEDs 2, 4, 6, 8 as R, G, B (0-100)
    sound: int = 0

    SIZE = 19
    _FMT = struct.Struct("<BhhB12BB")

    def encode(self) -> bytes:
        if len(self.rgb) != 12:
            raise ValueError(f"rgb needs 12 values, got {len(self.rgb)}")
        return self._FMT.pack(_check_u8("settings", self.settings),
                              _check_int16("left", self.left),
                              _check_int16("right", self.right),
                              _check_u8("leds", self.leds),
                              *[_check_u8("rgb", v) for v in self.rgb],
                              _check_u8("sound", self.sound))

    @classmethod
    def decode(cls, data: bytes) -> "Actuators":
        v = cls._FMT.unpack(bytes(data))
        return cls(left=v[1], right=v[2], settings=v[0], leds=v[3],
                   rgb=tuple(v[4:16]), sound=v[16])


@dataclass(frozen=True)
class SetActuators:      # 0xF7 (e-puck2)
    actuators: Actuators


@dataclass(frozen=True)
class GetSensors:        # 0xF8 (e-puck2)
    pass


@dataclass(frozen=True)
class SetRgb:            # 0xF6 (e-puck2)
    rgb: tuple[int, ...]


@dataclass(frozen=True)
class UnknownCommand:
    """Robot-side parse result for a text line the firmware does not know."""

    line: bytes


Command = Union[SetSpeed, GetSpeed, GetSteps, SetSteps, Stop, SetLed, SetBodyLed,
                SetFrontLed, GetProximity, GetAmbient, GetBattery, GetVersion,
                ResetRobot, SetActuators, GetSensors, SetRgb]

# ==================================================================== replies
@dataclass(frozen=True)
class Ack:
    """Argument-less text reply: ``d``, ``p``, ``s``, ``l``, ``b``, ``f``, ``r``."""

    letter: str


@dataclass(frozen=True)
class Speeds:            # e / -E
    left: int
    right: int


@dataclass(frozen=True)
class Steps:             # q / -Q
    left: int
    right: int


@dataclass(frozen=True)
class Proximity:         # n / -N
    values: tuple[int, ...]


@dataclass(frozen=True)
class Ambient:           # o
    values: tuple[int, ...]


@dataclass(frozen=True)
class Battery:           # b,raw[ (pct%)] / -b
    raw: int
    percent: int | None = None


@dataclass(frozen=True)
class Version:           # v,...
    text: str


@dataclass(frozen=True)
class CommandNotFound:          # z,Command not found
    pass


@dataclass(frozen=True)
class Banner:            # the WELCOME banner
    pass


@dataclass(frozen=True)
class Stray:             # a line (or bytes) that is none of the above
    data: bytes


@dataclass(frozen=True)
class SensorPacket:
    """The e-puck2 103-byte "all sensors" packet (little-endian)."""

    acc_raw: tuple[int, int, int] = (0, 0, 0)
    acc_values: tuple[float, float, float] = (0.0, 0.0, 0.0)  # acceleration, orientation, inclination
    gyro_raw: tuple[int, int, int] = (0, 0, 0)
    magnetometer: tuple[float, float, float] = (0.0, 0.0, 0.0)
    temperature: int = 0
    proximity: tuple[int, ...] = (0,) * 8
    ambient: tuple[int, ...] = (0,) * 8
    tof_mm: int = 0
    microphones: tuple[int, int, int, int] = (0, 0, 0, 0)
    steps: tuple[int, int] = (0, 0)
    battery_raw: int = 0
    sd_state: int = 0
    ir_remote: tuple[int, int, int] = (0, 0, 0)   # check, address, data
    selector: int = 0
    ground_proximity: tuple[int, int, int] = (0, 0, 0)
    ground_ambient: tuple[int, int, int] = (0, 0, 0)
    reserved: int = 0
    extra: bytes = b""           # WiFi packets carry one more byte (104 B)

    SIZE = 103
    _FMT = struct.Struct("<3h3f3h3fb8H8HH4H2hHB3BB3H3HB")

    def encode(self) -> bytes:
        return self._FMT.pack(*self.acc_raw, *self.acc_values, *self.gyro_raw,
                              *self.magnetometer, self.temperature, *self.proximity,
                              *self.ambient, self.tof_mm, *self.microphones,
                              *self.steps, self.battery_raw, self.sd_state,
                              *self.ir_remote, self.selector, *self.ground_proximity,
                              *self.ground_ambient, self.reserved)

    @classmethod
    def decode(cls, data: bytes, extra: bytes = b"") -> "SensorPacket":
        v = cls._FMT.unpack(bytes(data))
        return cls(acc_raw=v[0:3], acc_values=v[3:6], gyro_raw=v[6:9],
                   magnetometer=v[9:12], temperature=v[12], proximity=v[13:21],
                   ambient=v[21:29], tof_mm=v[29], microphones=v[30:34],
                   steps=v[34:36], battery_raw=v[36], sd_state=v[37],
                   ir_remote=v[38:41], selector=v[41], ground_proximity=v[42:45],
                   ground_ambient=v[45:48], reserved=v[48], extra=bytes(extra))


assert SensorPacket._FMT.size == SensorPacket.SIZE
assert Actuators._FMT.size == Actuators.SIZE


@dataclass(frozen=True)
class Image:             # WiFi tag 0x01
    data: bytes


@dataclass(frozen=True)
class Empty:             # WiFi tag 0x03
    pass


Reply = Union[Ack, Speeds, Steps, Proximity, Ambient, Battery, Version, CommandNotFound,
              Banner, Stray, SensorPacket, Image, Empty]


def is_noise(reply) -> bool:
    """True for items that answer no command: banner, stray data, ``z`` lines."""
    return isinstance(reply, (Banner, Stray, CommandNotFound))


# ================================================================ text mode
def encode_text_command(cmd: Command) -> bytes:
    """PC side: one SerCom text command line, terminated by ``\\r``."""
    if isinstance(cmd, SetSpeed):
        s = f"D,{int(cmd.left)},{int(cmd.right)}"
    elif isinstance(cmd, SetSteps):
        s = f"P,{int(cmd.left)},{int(cmd.right)}"
    elif isinstance(cmd, SetLed):
        s = f"L,{int(cmd.index)},{int(cmd.value)}"
    elif isinstance(cmd, SetBodyLed):
        s = f"B,{int(cmd.value)}"
    elif isinstance(cmd, SetFrontLed):
        s = f"F,{int(cmd.value)}"
    else:
        letter = _TEXT_NOARG.get(type(cmd))
        if letter is None:
            raise ValueError(f"{type(cmd).__name__} has no SerCom text form")
        s = letter
    return s.encode("ascii") + b"\r"


_TEXT_NOARG = {GetSpeed: "E", GetSteps: "Q", Stop: "S", GetProximity: "N",
               GetAmbient: "O", GetBattery: "b", GetVersion: "V", ResetRobot: "R"}
_TEXT_NOARG_BY_LETTER = {v: k for k, v in _TEXT_NOARG.items()}


def _ints(fields: Sequence[bytes], n: int | None) -> tuple[int, ...] | None:
    if n is not None and len(fields) != n:
        return None
    try:
        out = tuple(int(f.strip()) for f in fields)
    except ValueError:
        return None
    return out


def _parse_text_command(line: bytes) -> Command | UnknownCommand:
    """Parse one command line (terminator removed) as the firmware would."""
    first = line[:1]
    if first not in (b"b", b"g"):
        first = first.upper()
    letter = first.decode("latin-1")
    fields = line[1:].split(b",")[1:] if line[1:2] == b"," else None
    if line[1:] and fields is None:   # letter followed by something not a comma
        return UnknownCommand(line)
    fields = fields or []
    if letter in _TEXT_NOARG_BY_LETTER:
        if fields:
            return UnknownCommand(line)
        return _TEXT_NOARG_BY_LETTER[letter]()
    two = {"D": SetSpeed, "P": SetSteps, "L": SetLed}
    one = {"B": SetBodyLed, "F": SetFrontLed}
    if letter in two:
        v = _ints(fields, 2)
        return two[letter](*v) if v is not None else UnknownCommand(line)
    if letter in one:
        v = _ints(fields, 1)
        return one[letter](*v) if v is not None else UnknownCommand(line)
    return UnknownCommand(line)


class TextCommandParser:
    """Robot side: split the incoming byte stream into SerCom text commands.

    A command is a line ending in ``\\r`` or ``\\n``; leading CR/LF are
    skipped; the first letter is uppercased except ``b`` and ``g``.  Unknown
    or malformed lines come out as :class:`UnknownCommand` (the firmware
    answers ``z,Command not found``).
    """

    def __init__(self) -> None:
        self._buf = bytearray()

    def reset(self) -> None:
        self._buf.clear()

    @property
    def mid_line(self) -> bool:
        """True when part of a command line has been received."""
        return bool(self._buf)

    def feed(self, data: bytes) -> list[Command | UnknownCommand]:
        self._buf += data
        out: list = []
        while True:
            while self._buf[:1] in (b"\r", b"\n"):
                del self._buf[0]
            i = _find_eol(self._buf)
            if i < 0:
                if len(self._buf) > TEXT_LINE_MAX:
                    out.append(UnknownCommand(bytes(self._buf)))
                    self._buf.clear()
                return out
            line = bytes(self._buf[:i])
            del self._buf[:i + 1]
            out.append(_parse_text_command(line))


def _find_eol(buf: bytearray) -> int:
    a, b = buf.find(b"\r"), buf.find(b"\n")
    if a < 0:
        return b
    if b < 0:
        return a
    return min(a, b)


def encode_text_reply(reply: Reply) -> bytes:
    """Robot side: the firmware's reply line for ``reply``."""
    if isinstance(reply, Ack):
        if len(reply.letter) != 1:
            raise ValueError(f"bad ack letter {reply.letter!r}")
        s = reply.letter
    elif isinstance(reply, Speeds):
        s = f"e,{reply.left},{reply.right}"
    elif isinstance(reply, Steps):
        s = f"q,{reply.left},{reply.right}"
    elif isinstance(reply, Proximity):
        s = "n," + ",".join(str(int(v)) for v in reply.values)
    elif isinstance(reply, Ambient):
        s = "o," + ",".join(str(int(v)) for v in reply.values)
    elif isinstance(reply, Battery):
        s = f"b,{reply.raw}" + ("" if reply.percent is None else f" ({reply.percent}%)")
    elif isinstance(reply, Version):
        s = "v," + reply.text
    elif isinstance(reply, CommandNotFound):
        return NOT_FOUND_LINE
    elif isinstance(reply, Banner):
        return BANNER
    else:
        raise ValueError(f"{type(reply).__name__} has no SerCom text form")
    return s.encode("latin-1") + b"\r\n"


_ACK_LETTERS = set("dpslbfr")


def _parse_reply_line(line: bytes) -> Reply | None:
    """Strictly parse one reply line (no terminator); None if it is not one."""
    if not line or not (0x61 <= line[0] <= 0x7A):
        return None
    letter = chr(line[0])
    rest = line[1:]
    if not rest:
        return Ack(letter) if letter in _ACK_LETTERS else None
    if rest[:1] != b",":
        return None
    body = rest[1:]
    fields = body.split(b",")
    if letter == "e" or letter == "q":
        v = _ints(fields, 2)
        if v is None:
            return None
        return Speeds(*v) if letter == "e" else Steps(*v)
    if letter in ("n", "o"):
        v = _ints(fields, None)
        if not v:
            return None
        return Proximity(v) if letter == "n" else Ambient(v)
    if letter == "b":
        # "b,raw" or "b,raw (pct%)"
        parts = body.split(b" ")
        try:
            raw = int(parts[0])
            if len(parts) == 1:
                return Battery(raw)
            if len(parts) == 2 and parts[1].startswith(b"(") and parts[1].endswith(b"%)"):
                return Battery(raw, int(parts[1][1:-2]))
        except ValueError:
            return None
        return None
    if letter == "v":
        try:
            return Version(body.decode("ascii"))
        except UnicodeDecodeError:
            return None
    if letter == "z" and body == b"Command not found":
        return CommandNotFound()
    return None


class TextReplyDecoder:
    """PC side: decode SerCom text replies from an arbitrarily chunked stream.

    Yields typed replies plus noise items (:class:`Banner`, :class:`CommandNotFound`,
    :class:`Stray`).  A line is split at CR or LF; empty lines are skipped.  A
    line that does not parse is searched for its longest valid suffix
    starting at a reply letter, so garbage glued in front of a reply does not
    lose the reply (the garbage is reported as :class:`Stray`).
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._in_banner = False

    def reset(self) -> None:
        self._buf.clear()
        self._in_banner = False

    def feed(self, data: bytes) -> list[Reply]:
        self._buf += data
        out: list[Reply] = []
        while True:
            i = _find_eol(self._buf)
            if i < 0:
                if len(self._buf) > TEXT_LINE_MAX:
                    out.append(Stray(bytes(self._buf)))
                    self._buf.clear()
                return out
            line = bytes(self._buf[:i])
            del self._buf[:i + 1]
            if line:
                out.extend(self._line(line))

    def _line(self, line: bytes) -> list[Reply]:
        if b"WELCOME to the SerCom" in line:
            self._in_banner = True
            return [Banner()]
        if self._in_banner:
            self._in_banner = False
            if b"for help" in line:
                return []
        rep = _parse_reply_line(line)
        if rep is not None:
            return [rep]
        for p in range(1, len(line)):
            if 0x61 <= line[p] <= 0x7A and (p + 1 == len(line) or line[p + 1] == 0x2C):
                rep = _parse_reply_line(line[p:])
                if rep is not None:
                    return [Stray(line[:p]), rep]
        return [Stray(line)]


# ============================================================== binary mode
def _neg(letter: str) -> int:
    return (0x100 - ord(letter)) & 0xFF


OP_SET_SPEED = _neg("D")      # 0xBC
OP_GET_SPEED = _neg("E")      # 0xBB
OP_GET_STEPS = _neg("Q")      # 0xAF
OP_SET_STEPS = _neg("P")      # 0xB0
OP_SET_LED = _neg("L")        # 0xB4
OP_GET_PROXIMITY = _neg("N")  # 0xB2
OP_GET_BATTERY = _neg("b")    # 0x9E
OP_SET_ACTUATORS = 0xF7
OP_GET_SENSORS = 0xF8
OP_SET_RGB = 0xF6

# opcode -> argument byte count
BINARY_ARG_SIZES = {OP_SET_SPEED: 4, OP_GET_SPEED: 0, OP_GET_STEPS: 0, OP_SET_STEPS: 4,
                    OP_SET_LED: 2, OP_GET_PROXIMITY: 0, OP_GET_BATTERY: 0,
                    OP_SET_ACTUATORS: Actuators.SIZE, OP_GET_SENSORS: 0, OP_SET_RGB: 12}
EPUCK2_ONLY_OPS = {OP_SET_ACTUATORS, OP_GET_SENSORS, OP_SET_RGB}

# reading command type -> reply size in bytes
BINARY_REPLY_SIZES = {GetSpeed: 4, GetSteps: 4, GetProximity: 16, GetBattery: 2,
                      GetSensors: SensorPacket.SIZE}
_I16x2 = struct.Struct("<hh")


def _encode_binary_command(cmd: Command) -> bytes:
    simple = _SIMPLE_BINARY.get(type(cmd))
    if simple is not None:               # reading commands: one opcode byte
        return simple
    if isinstance(cmd, SetSpeed):
        return bytes([OP_SET_SPEED]) + _I16x2.pack(_check_int16("left", cmd.left),
                                                   _check_int16("right", cmd.right))
    if isinstance(cmd, SetSteps):
        return bytes([OP_SET_STEPS]) + _I16x2.pack(_check_int16("left", cmd.left),
                                                   _check_int16("right", cmd.right))
    if isinstance(cmd, SetLed):
        return bytes([OP_SET_LED, _check_u8("led", cmd.index), _check_u8("value", cmd.value)])
    if isinstance(cmd, SetActuators):
        return bytes([OP_SET_ACTUATORS]) + cmd.actuators.encode()
    if isinstance(cmd, SetRgb):
        if len(cmd.rgb) != 12:
            raise ValueError(f"SetRgb needs 12 values, got {len(cmd.rgb)}")
        return bytes([OP_SET_RGB] + [_check_u8("rgb", v) for v in cmd.rgb])
    raise ValueError(f"{type(cmd).__name__} has no binary form")


_SIMPLE_BINARY = {GetSpeed: bytes([OP_GET_SPEED]), GetSteps: bytes([OP_GET_STEPS]),
                  GetProximity: bytes([OP_GET_PROXIMITY]), GetBattery: bytes([OP_GET_BATTERY]),
                  GetSensors: bytes([OP_GET_SENSORS])}


def encode_binary_chain(cmds: Iterable[Command]) -> bytes:
    """PC side: one binary chain (commands followed by the closing 0x00)."""
    cmds = list(cmds)
    if not cmds:
        raise ValueError("a binary chain needs at least one command")
    return b"".join(_encode_binary_command(c) for c in cmds) + b"\x00"


def reply_size(cmds: Iterable[Command]) -> int:
    """Bytes the robot answers to a binary chain (0: no reply at all)."""
    return sum(BINARY_REPLY_SIZES.get(type(c), 0) for c in cmds)


def _decode_binary_command(op: int, args: bytes) -> Command:
    if op == OP_SET_SPEED:
        return SetSpeed(*_I16x2.unpack(args))
    if op == OP_SET_STEPS:
        return SetSteps(*_I16x2.unpack(args))
    if op == OP_SET_LED:
        return SetLed(args[0], args[1])
    if op == OP_SET_ACTUATORS:
        return SetActuators(Actuators.decode(args))
    if op == OP_SET_RGB:
        return SetRgb(tuple(args))
    return {OP_GET_SPEED: GetSpeed, OP_GET_STEPS: GetSteps, OP_GET_PROXIMITY: GetProximity,
            OP_GET_BATTERY: GetBattery, OP_GET_SENSORS: GetSensors}[op]()


class BinaryCommandParser:
    """Robot side: parse binary chains (firmware semantics).

    A chain opens at a top-level byte with the high bit set and closes at
    0x00; ``feed`` returns the completed chains as lists of commands.  Inside
    a chain ASCII bytes and unknown opcodes are ignored (the firmware's
    ``default:`` case).  With ``epuck2=False`` the e-puck2-only opcodes are
    unknown.  Top-level bytes below 0x80 are text mode: :meth:`feed` skips
    them, :class:`SercomParser` routes them to the text parser.
    """

    def __init__(self, epuck2: bool = True) -> None:
        self._known = set(BINARY_ARG_SIZES) - (set() if epuck2 else EPUCK2_ONLY_OPS)
        self.reset()

    def reset(self) -> None:
        self._chain: list[Command] = []
        self._op = 0
        self._args = bytearray()
        self._need = 0
        self.in_chain = False

    def consume(self, data: bytes) -> tuple[int, list[list[Command]]]:
        """Parse from the start of ``data``; stop at a top-level byte < 0x80.

        Returns (bytes consumed, completed chains)."""
        chains: list[list[Command]] = []
        i, n = 0, len(data)
        while i < n:
            if self._need:
                take = min(self._need, n - i)
                self._args += data[i:i + take]
                i += take
                self._need -= take
                if not self._need:
                    self._chain.append(_decode_binary_command(self._op, bytes(self._args)))
                continue
            b = data[i]
            if not self.in_chain:
                if b < 0x80:
                    return i, chains
                self.in_chain = True
            i += 1
            if b == 0:
                chains.append(self._chain)
                self._chain = []
                self.in_chain = False
            elif b in self._known:
                size = BINARY_ARG_SIZES[b]
                if size:
                    self._op, self._args, self._need = b, bytearray(), size
                else:
                    self._chain.append(_decode_binary_command(b, b""))
        return i, chains

    def feed(self, data: bytes) -> list[list[Command]]:
        data = bytes(data)
        chains: list[list[Command]] = []
        while data:
            used, got = self.consume(data)
            chains += got
            data = data[used:]
            if data and not self.in_chain:
                data = data[1:]          # top-level text byte: not ours
        return chains


class SercomParser:
    """Robot side: the firmware's top-level loop, text and binary mixed.

    Between lines, a byte with the high bit set opens a binary chain, 0x00 is
    ignored, anything else starts a text line (which then runs to CR/LF
    whatever it contains).  ``feed`` returns items in arrival order: text
    commands (or :class:`UnknownCommand`) and binary chains as
    ``list[Command]``.
    """

    def __init__(self, epuck2: bool = False) -> None:
        self.text = TextCommandParser()
        self.binary = BinaryCommandParser(epuck2=epuck2)

    def reset(self) -> None:
        self.text.reset()
        self.binary.reset()

    def feed(self, data: bytes) -> list:
        out: list = []
        data = bytes(data)
        while data:
            if self.binary.in_chain or (not self.text.mid_line and data[0] >= 0x80):
                used, chains = self.binary.consume(data)
                out += chains
                data = data[used:]
                continue
            if not self.text.mid_line and data[0] == 0:
                data = data[1:]
                continue
            k = _find_eol(bytearray(data))
            if k < 0:
                out += self.text.feed(data)
                break
            out += self.text.feed(data[:k + 1])
            data = data[k + 1:]
        return out


def encode_binary_replies(replies: Iterable[Reply]) -> bytes:
    """Robot side: the concatenated binary answer to one chain."""
    out = bytearray()
    for r in replies:
        if isinstance(r, (Speeds, Steps)):
            out += _I16x2.pack(wrap_int16(r.left), wrap_int16(r.right))
        elif isinstance(r, Proximity):
            if len(r.values) != 8:
                raise ValueError("binary proximity needs 8 values")
            out += struct.pack("<8H", *[int(v) & 0xFFFF for v in r.values])
        elif isinstance(r, Battery):
            out += struct.pack("<H", int(r.raw) & 0xFFFF)
        elif isinstance(r, SensorPacket):
            out += r.encode()
        else:
            raise ValueError(f"{type(r).__name__} has no binary form")
    return bytes(out)


class BinaryReplyDecoder:
    """PC side: decode binary replies, given what each chain will answer.

    Call :meth:`expect` with a chain's commands before (or after) writing it;
    ``feed`` then returns one typed reply per reading command, in order, as
    soon as its bytes are complete.  Bytes arriving while nothing is expected
    are discarded and counted in ``unexpected_bytes``.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._expect: list[type] = []
        self.unexpected_bytes = 0

    def reset(self) -> None:
        self._buf.clear()
        self._expect.clear()

    def expect(self, cmds: Iterable[Command]) -> None:
        self._expect.extend(type(c) for c in cmds if type(c) in BINARY_REPLY_SIZES)

    @property
    def pending(self) -> int:
        """Reply bytes still awaited."""
        return sum(BINARY_REPLY_SIZES[t] for t in self._expect) - len(self._buf)

    def feed(self, data: bytes) -> list[Reply]:
        exp = self._expect
        if len(exp) == 1 and not self._buf and len(data) == BINARY_REPLY_SIZES[exp[0]]:
            return [_decode_binary_reply(exp.pop(), bytes(data))]   # one whole reply
        out: list[Reply] = []
        data = memoryview(bytes(data))
        while data:
            if not self._expect:
                self.unexpected_bytes += len(data)
                break
            t = self._expect[0]
            need = BINARY_REPLY_SIZES[t] - len(self._buf)
            self._buf += data[:need]
            data = data[need:]
            if len(self._buf) == BINARY_REPLY_SIZES[t]:
                out.append(_decode_binary_reply(t, bytes(self._buf)))
                self._buf.clear()
                self._expect.pop(0)
        return out


def _decode_binary_reply(t: type, b: bytes) -> Reply:
    if t is GetSpeed:
        return Speeds(*_I16x2.unpack(b))
    if t is GetSteps:
        return Steps(*_I16x2.unpack(b))
    if t is GetProximity:
        return Proximity(struct.unpack("<8H", b))
    if t is GetBattery:
        return Battery(struct.unpack("<H", b)[0])
    return SensorPacket.decode(b)


# ============================================================ e-puck2 WiFi
WIFI_REQUEST_START = 0x80
WIFI_REQ_IMAGE = 0x01
WIFI_REQ_SENSORS = 0x02
WIFI_TAG_IMAGE, WIFI_TAG_SENSORS, WIFI_TAG_EMPTY = 0x01, 0x02, 0x03
WIFI_IMAGE_SIZE = 160 * 120 * 2   # RGB565
WIFI_SENSORS_SIZE = 104
WIFI_REQUEST_SIZE = 2 + Actuators.SIZE


@dataclass(frozen=True)
class WifiRequest:
    request: int                   # bit0 image, bit1 sensors
    actuators: Actuators = field(default_factory=Actuators)


def encode_wifi_request(req: WifiRequest) -> bytes:
    """PC side: the 21-byte WiFi request (0x80, request byte, 19-byte actuators)."""
    return bytes([WIFI_REQUEST_START, _check_u8("request", req.request)]) + req.actuators.encode()


class WifiRequestParser:
    """Robot side: split the TCP stream into 21-byte requests (resync on 0x80)."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.skipped_bytes = 0

    def reset(self) -> None:
        self._buf.clear()

    def feed(self, data: bytes) -> list[WifiRequest]:
        self._buf += data
        out = []
        while True:
            i = self._buf.find(bytes([WIFI_REQUEST_START]))
            if i < 0:
                self.skipped_bytes += len(self._buf)
                self._buf.clear()
                return out
            if i:
                self.skipped_bytes += i
                del self._buf[:i]
            if len(self._buf) < WIFI_REQUEST_SIZE:
                return out
            frame = bytes(self._buf[:WIFI_REQUEST_SIZE])
            del self._buf[:WIFI_REQUEST_SIZE]
            out.append(WifiRequest(frame[1], Actuators.decode(frame[2:])))


def encode_wifi_reply(reply: Reply) -> bytes:
    """Robot side: one tagged WiFi packet."""
    if isinstance(reply, Image):
        if len(reply.data) != WIFI_IMAGE_SIZE:
            raise ValueError(f"WiFi image must be {WIFI_IMAGE_SIZE} bytes")
        return bytes([WIFI_TAG_IMAGE]) + reply.data
    if isinstance(reply, SensorPacket):
        extra = (reply.extra + b"\x00")[:WIFI_SENSORS_SIZE - SensorPacket.SIZE]
        return bytes([WIFI_TAG_SENSORS]) + reply.encode() + extra
    if isinstance(reply, Empty):
        return bytes([WIFI_TAG_EMPTY])
    raise ValueError(f"{type(reply).__name__} has no WiFi form")


class WifiReplyDecoder:
    """PC side: decode tagged WiFi packets; unknown tag bytes are skipped."""

    _SIZES = {WIFI_TAG_IMAGE: WIFI_IMAGE_SIZE, WIFI_TAG_SENSORS: WIFI_SENSORS_SIZE,
              WIFI_TAG_EMPTY: 0}

    def __init__(self) -> None:
        self._buf = bytearray()
        self.skipped_bytes = 0

    def reset(self) -> None:
        self._buf.clear()

    def feed(self, data: bytes) -> list[Reply]:
        self._buf += data
        out: list[Reply] = []
        while self._buf:
            tag = self._buf[0]
            if tag not in self._SIZES:
                self.skipped_bytes += 1
                del self._buf[0]
                continue
            n = self._SIZES[tag]
            if len(self._buf) < 1 + n:
                break
            body = bytes(self._buf[1:1 + n])
            del self._buf[:1 + n]
            if tag == WIFI_TAG_IMAGE:
                out.append(Image(body))
            elif tag == WIFI_TAG_SENSORS:
                out.append(SensorPacket.decode(body[:SensorPacket.SIZE], body[SensorPacket.SIZE:]))
            else:
                out.append(Empty())
        return out
