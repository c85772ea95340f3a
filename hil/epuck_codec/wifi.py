"""e-puck2 WiFi framing: :func:`encode_wifi_request` / :class:`WifiRequestParser`
and :func:`encode_wifi_reply` / :class:`WifiReplyDecoder` (tags 0x01 image,
0x02 sensors (104 B), 0x03 empty)."""
from __future__ import annotations

from dataclasses import dataclass, field

from .checks import _check_u8
from .messages import Actuators, Empty, Image, Reply, SensorPacket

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
