"""The e-puck dialects a link speaks: what a drive, a stop and a keep-alive
look like on the wire, and which reply acknowledges each.

* :attr:`EpuckProtocol.TEXT` (``"epuck1-text"``): SerCom text; drive =
  ``D,l,r`` acknowledged by ``d``, stop = ``S`` / ``s``, keep-alive = ``b``.
* :attr:`EpuckProtocol.BINARY` (``"epuck1-binary"``): chain ``-D l r -E 00``;
  the acknowledgement is the robot echoing the commanded speeds (a mismatch
  means desync: flush and send again); stop = ``-D 0 0 -E``; keep-alive ``-b``.
* :attr:`EpuckProtocol.EPUCK2_BT` (``"epuck2"``): the GCtronic cycle ``F7 +
  19 B + F8 + 00`` answered by the 103-byte sensor packet; keep-alive ``-b``.
* :attr:`EpuckProtocol.EPUCK2_WIFI` (``"epuck2-wifi"``): ``0x80, 0x02, 19 B``;
  the robot streams sensor packets (``hil.link_wifi`` reads the stream).

Each dialect builds :class:`Exchange` records (request bytes, the binary
chain the decoder expects, and a verdict on each reply); the conversation that
writes and reads them is :mod:`hil.link_exchange`.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Callable

from hil import epuck_codec as C


class _StrEnum(str, enum.Enum):
    """An enum whose members are their string values (compare, hash, print
    and serialise as the string)."""

    def __str__(self) -> str:
        return self.value

    __format__ = str.__format__


class EpuckProtocol(_StrEnum):
    TEXT = "epuck1-text"
    BINARY = "epuck1-binary"
    EPUCK2_BT = "epuck2"
    EPUCK2_WIFI = "epuck2-wifi"


PROTOCOLS = tuple(p.value for p in EpuckProtocol)
MAX_STEPS_PER_S = {EpuckProtocol.TEXT: 1000, EpuckProtocol.BINARY: 1000,
                   EpuckProtocol.EPUCK2_BT: 1100, EpuckProtocol.EPUCK2_WIFI: 1100}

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
    EpuckProtocol.TEXT: dict(timeout_s=0.5, keepalive_s=0.5),
    EpuckProtocol.BINARY: dict(timeout_s=0.5, keepalive_s=0.5),
    EpuckProtocol.EPUCK2_BT: dict(timeout_s=0.5, keepalive_s=0.5),
    EpuckProtocol.EPUCK2_WIFI: dict(timeout_s=0.5, keepalive_s=0.5, confirm_timeout_s=0.3),
}


def check_protocol(protocol: str) -> EpuckProtocol:
    try:
        return EpuckProtocol(protocol)
    except ValueError:
        raise ValueError(f"unknown e-puck protocol {protocol!r}; expected one of {list(PROTOCOLS)}") from None


class Verdict(_StrEnum):
    """What a reply means for the request awaiting it (None: not its reply)."""
    ACK = "ack"
    RETRY = "retry"          # garbled or out of step: drain and send again


@dataclass
class Exchange:
    request: bytes
    chain: list | None                          # binary chain (decoder expectation)
    accept: Callable[[object], Verdict | None]  # reply -> verdict


class TextDialect:
    # the decoder tolerates stale bytes (noise lines), so input is drained right
    # after each acknowledgement, off the send path; binary e-puck1 detects stale
    # bytes by the speed echo.  e-puck2 packets cannot tell: drain before writing.
    drain_before_write = False

    def new_decoder(self):
        return C.TextReplyDecoder()

    def begin(self, decoder, ex: Exchange) -> None:
        decoder.reset()

    def more(self, decoder, ex: Exchange) -> None:
        """A request written while earlier ones still await their replies."""

    @staticmethod
    def answers(rep) -> bool:
        """Whether ``rep`` is some request's reply (not a banner or stray bytes)."""
        return not isinstance(rep, (C.Banner, C.Stray))

    @staticmethod
    def _ack(letter):
        def accept(rep):
            if isinstance(rep, C.Ack) and rep.letter == letter:
                return Verdict.ACK
            return Verdict.RETRY if isinstance(rep, C.CommandNotFound) else None
        return accept

    def drive(self, left: int, right: int) -> Exchange:
        return Exchange(C.encode_text_command(C.SetSpeed(left, right)), None, self._ack("d"))

    def stop(self) -> Exchange:
        return Exchange(C.encode_text_command(C.Stop()), None, self._ack("s"))

    def poll(self, speeds) -> Exchange:
        return Exchange(C.encode_text_command(C.GetBattery()), None,
                        lambda rep: Verdict.ACK if isinstance(rep, C.Battery) else
                        (Verdict.RETRY if isinstance(rep, C.CommandNotFound) else None))


_GET_SPEED = C.GetSpeed()                   # immutable: one instance serves every chain


# (left, right) exchanges kept per link.  The server holds its links for its whole life (issue 21):
# 4096 of them were ~1.3 MB per link, grown over the first few hundred trials
_DRIVE_CACHE = 256


class BinaryDialect:
    drain_before_write = False

    def __init__(self) -> None:
        self._drives: dict[tuple[int, int], Exchange] = {}

    def new_decoder(self):
        return C.BinaryReplyDecoder()

    def begin(self, decoder, ex: Exchange) -> None:
        decoder.reset()
        decoder.expect(ex.chain)

    def more(self, decoder, ex: Exchange) -> None:
        decoder.expect(ex.chain)

    @staticmethod
    def answers(rep) -> bool:
        return True

    @staticmethod
    def _chain_ex(chain, accept) -> Exchange:
        return Exchange(C.encode_binary_chain(chain), chain, accept)

    def drive(self, left: int, right: int) -> Exchange:
        # the same (left, right) makes the same bytes: keep the exchange (its
        # request, chain and acceptance never change); the values reaching
        # here have passed the choke point (EpuckLink.command_speeds)
        key = (left, right)
        ex = self._drives.get(key)
        if ex is None:
            if len(self._drives) >= _DRIVE_CACHE:
                self._drives.clear()
            ex = self._drives[key] = self._drive_ex(left, right)
        return ex

    def _drive_ex(self, left: int, right: int) -> Exchange:
        def accept(rep):                    # the speed echo must be exactly the command
            ok = type(rep) is C.Speeds and rep.left == left and rep.right == right
            return Verdict.ACK if ok else Verdict.RETRY
        return Exchange(C.encode_drive_chain(left, right), [C.SetSpeed(left, right), _GET_SPEED], accept)

    def stop(self) -> Exchange:
        return self.drive(0, 0)

    def poll(self, speeds) -> Exchange:
        return self._chain_ex([C.GetBattery()],
                              lambda rep: Verdict.ACK if isinstance(rep, C.Battery) else None)


class Epuck2Dialect(BinaryDialect):
    drain_before_write = True

    def drive(self, left: int, right: int) -> Exchange:
        chain = [C.SetActuators(C.Actuators(left=left, right=right)), C.GetSensors()]
        return self._chain_ex(chain, lambda rep: Verdict.ACK if isinstance(rep, C.SensorPacket) else None)


class WifiDialect:
    """e-puck2 WiFi request framing (the stream itself: ``hil.link_wifi``);
    also serves inline (lockstep) links as a plain request/reply dialect."""
    drain_before_write = True

    def new_decoder(self):
        return C.WifiReplyDecoder()

    def begin(self, decoder, ex: Exchange) -> None:
        decoder.reset()

    def more(self, decoder, ex: Exchange) -> None:
        """A request written while earlier ones still await their replies."""

    @staticmethod
    def answers(rep) -> bool:
        return isinstance(rep, C.SensorPacket)

    def drive(self, left: int, right: int) -> Exchange:
        req = C.WifiRequest(C.WIFI_REQ_SENSORS, C.Actuators(left=left, right=right))
        return Exchange(C.encode_wifi_request(req), None,
                        lambda rep: Verdict.ACK if isinstance(rep, C.SensorPacket) else None)

    def stop(self) -> Exchange:
        return self.drive(0, 0)

    def poll(self, speeds) -> Exchange:
        return self.drive(*speeds)       # every WiFi request carries the actuators


DIALECTS = {EpuckProtocol.TEXT: TextDialect, EpuckProtocol.BINARY: BinaryDialect,
            EpuckProtocol.EPUCK2_BT: Epuck2Dialect, EpuckProtocol.EPUCK2_WIFI: WifiDialect}


def dialect_for(protocol: str):
    return DIALECTS[check_protocol(protocol)]()
