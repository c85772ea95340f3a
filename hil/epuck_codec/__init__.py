"""Pure codecs for the e-puck wire protocols (no I/O, no threads, no clocks).

Both sides of every protocol live here, so the PC link (``hil.epuck_link``) and
the fallback's virtual robot (``sim_fallback.virtual_epuck``) share one
definition of the bytes (see ``epuck_protocol.md`` in the reference folder beside the repository):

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

The package is the codec's one door (README, docs/safety.md): import
``hil.epuck_codec`` and use the names below; each lives in the module of its
job: :mod:`.messages` (the commands and replies, as typed values),
:mod:`.checks` (the wheel choke point :func:`check_wheel_steps` and the field
checks), :mod:`.text`, :mod:`.binary`, :mod:`.sercom` (the robot's mixed
text/binary loop) and :mod:`.wifi` (the framings).

All incremental decoders/parsers have ``feed(data: bytes) -> list`` and accept
arbitrarily split or merged reads.  Noise is reported as :class:`Banner`,
:class:`CommandNotFound` and :class:`Stray` items so a caller can count it; use
:func:`is_noise` to filter.
"""
from __future__ import annotations

from .checks import INT16_MAX, INT16_MIN, UnsafeWheelCommand, check_wheel_steps, wrap_int16
from .messages import (Ack, Actuators, Ambient, Banner, Battery, Command, CommandNotFound, Empty, GetAmbient,
                       GetBattery, GetProximity, GetSensors, GetSpeed, GetSteps, GetVersion, Image, Proximity,
                       Reply, ResetRobot, SensorPacket, SetActuators, SetBodyLed, SetFrontLed, SetLed, SetRgb,
                       SetSpeed, SetSteps, Speeds, Steps, Stop, Stray, UnknownCommand, Version, is_noise)
from .text import (BANNER, NOT_FOUND_LINE, TEXT_LINE_MAX, TextCommandParser, TextReplyDecoder,
                   encode_text_command, encode_text_reply)
from .binary import (BINARY_ARG_SIZES, BINARY_REPLY_SIZES, BinaryCommandParser, BinaryReplyDecoder,
                     EPUCK2_ONLY_OPS, OP_GET_BATTERY, OP_GET_PROXIMITY, OP_GET_SENSORS, OP_GET_SPEED,
                     OP_GET_STEPS, OP_SET_ACTUATORS, OP_SET_LED, OP_SET_RGB, OP_SET_SPEED, OP_SET_STEPS,
                     encode_binary_chain, encode_binary_replies, encode_drive_chain, reply_size)
from .sercom import SercomParser
from .wifi import (WIFI_IMAGE_SIZE, WIFI_REQUEST_SIZE, WIFI_REQUEST_START, WIFI_REQ_IMAGE, WIFI_REQ_SENSORS,
                   WIFI_SENSORS_SIZE, WIFI_TAG_EMPTY, WIFI_TAG_IMAGE, WIFI_TAG_SENSORS, WifiReplyDecoder,
                   WifiRequest, WifiRequestParser, encode_wifi_reply, encode_wifi_request)

__all__ = ["Ack", "Actuators", "Ambient", "BANNER", "BINARY_ARG_SIZES", "BINARY_REPLY_SIZES", "Banner",
           "Battery", "BinaryCommandParser", "BinaryReplyDecoder", "Command", "CommandNotFound",
           "EPUCK2_ONLY_OPS", "Empty", "GetAmbient", "GetBattery", "GetProximity", "GetSensors", "GetSpeed",
           "GetSteps", "GetVersion", "INT16_MAX", "INT16_MIN", "Image", "NOT_FOUND_LINE", "OP_GET_BATTERY",
           "OP_GET_PROXIMITY", "OP_GET_SENSORS", "OP_GET_SPEED", "OP_GET_STEPS", "OP_SET_ACTUATORS",
           "OP_SET_LED", "OP_SET_RGB", "OP_SET_SPEED", "OP_SET_STEPS", "Proximity", "Reply", "ResetRobot",
           "SensorPacket", "SercomParser", "SetActuators", "SetBodyLed", "SetFrontLed", "SetLed", "SetRgb",
           "SetSpeed", "SetSteps", "Speeds", "Steps", "Stop", "Stray", "TEXT_LINE_MAX", "TextCommandParser",
           "TextReplyDecoder", "UnknownCommand", "UnsafeWheelCommand", "Version", "WIFI_IMAGE_SIZE",
           "WIFI_REQUEST_SIZE", "WIFI_REQUEST_START", "WIFI_REQ_IMAGE", "WIFI_REQ_SENSORS",
           "WIFI_SENSORS_SIZE", "WIFI_TAG_EMPTY", "WIFI_TAG_IMAGE", "WIFI_TAG_SENSORS", "WifiReplyDecoder",
           "WifiRequest", "WifiRequestParser", "check_wheel_steps", "encode_binary_chain", "encode_drive_chain",
           "encode_binary_replies", "encode_text_command", "encode_text_reply", "encode_wifi_reply",
           "encode_wifi_request", "is_noise", "reply_size", "wrap_int16"]
