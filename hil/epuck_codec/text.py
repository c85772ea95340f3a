"""e-puck1 SerCom text mode: :func:`encode_text_command` (PC side),
:class:`TextCommandParser` (robot side), :func:`encode_text_reply` (robot side)
and :class:`TextReplyDecoder` (PC side)."""
from __future__ import annotations

from typing import Sequence

from .messages import (Ack, Ambient, Banner, Battery, Command, CommandNotFound, GetAmbient, GetBattery,
                       GetProximity, GetSpeed, GetSteps, GetVersion, Proximity, Reply, ResetRobot, SetBodyLed,
                       SetFrontLed, SetLed, SetSpeed, SetSteps, Speeds, Steps, Stop, Stray, UnknownCommand,
                       Version)

TEXT_LINE_MAX = 512  # a longer line without terminator is garbage

BANNER = (b"\x0c\x07WELCOME to the SerCom protocol on e-Puck\r\n"
          b"the EPFL education robot type \"H\" for help\r\n")
NOT_FOUND_LINE = b"z,Command not found\r\n"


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
