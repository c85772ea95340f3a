"""The SerCom firmware's top-level loop on the robot side: text and binary
mixed on one stream (:class:`SercomParser`)."""
from __future__ import annotations

from .binary import BinaryCommandParser
from .text import TextCommandParser, _find_eol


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
