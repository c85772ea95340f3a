"""What can be said on the e-puck wire: the commands (PC -> robot) and the
replies (robot -> PC) of every protocol, as typed values; the framings
(:mod:`.text`, :mod:`.binary`, :mod:`.wifi`) turn them into bytes and back."""
from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Union

from .checks import _check_int16, _check_u8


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
