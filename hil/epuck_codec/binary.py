"""Binary mode (e-puck1 and e-puck2 "advanced sercom"): opcodes,
:func:`encode_binary_chain` / :class:`BinaryCommandParser` and
:func:`encode_binary_replies` / :class:`BinaryReplyDecoder`."""
from __future__ import annotations

import struct
from typing import Iterable

from .checks import _check_int16, _check_u8, wrap_int16
from .messages import (Actuators, Battery, Command, GetBattery, GetProximity, GetSensors, GetSpeed, GetSteps,
                       Proximity, Reply, SensorPacket, SetActuators, SetLed, SetRgb, SetSpeed, SetSteps, Speeds,
                       Steps)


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


_DRIVE_CHAIN = struct.Struct("<BhhBB")      # -D left right -E 00


def encode_drive_chain(left: int, right: int) -> bytes:
    """``encode_binary_chain([SetSpeed(left, right), GetSpeed()])`` in one
    pack: the chain every e-puck1 binary drive is (a link sends one a tick)."""
    return _DRIVE_CHAIN.pack(OP_SET_SPEED, _check_int16("left", left), _check_int16("right", right),
                             OP_GET_SPEED, 0)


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
