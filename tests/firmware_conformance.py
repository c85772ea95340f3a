"""The conformance table: what the e-puck firmware does, byte by byte, read from
its public sources, and a runner that checks a virtual robot against it over a
real pty and real TCP.

One row per behaviour: protocol; the bytes sent (one or more steps); the reply
(exact bytes, a pattern, an exact size, or silence); the state after; the
firmware line it follows.  Sources (GCtronic, public):

* ``Asercom.c``: e-puck-library ``program/DemoGCtronic-complete/Asercom.c`` @4b2b492;
  ``e_led.c`` / ``e_motors.c``: its ``library/motor_led/advance_one_timer/``;
* ``Asercom2.c``: e-puck2_main-processor ``src/epuck1x/Asercom2.c``, the version
  with opcodes 0xEF-0xF8 and binary ``-Y``.  Line numbers: of the stored fork copy
  (Uhrbaan/fripuck2 @3d9ad50) less its own ``case 0x12`` and two statics, which
  gives upstream's numbering (static speedl :78, text D sscanf :1135, S :1474,
  as issue 23 cites them; +-1 line elsewhere);
  ``e_motors.c(e2)`` / ``epuck1x e_led.c``: its ``src/epuck1x/motor_led/advance_one_timer/``
  wrappers (@26ac90e / @072fb69);
* ``socket_e-puck2.c``: the ESP32 firmware's WiFi socket task (REV 1.0, 22 March 2018).

Run it against any tree: ``PYTHONPATH=TREE python tests/firmware_conformance.py``
prints the pass count (how the "before" figure was measured).
"""
from __future__ import annotations

import os
import re
import select
import socket
import struct
import sys
import time
import tty
from dataclasses import dataclass, field

# ------------------------------------------------------------------ replies


@dataclass(frozen=True)
class Re:
    """The reply matches ``pattern`` (whole, bytes regex)."""
    pattern: bytes


@dataclass(frozen=True)
class Size:
    """Exactly ``n`` bytes, beginning with ``prefix``."""
    n: int
    prefix: bytes = b""


SILENT = b""


def neg(letter: str) -> int:
    return (0x100 - ord(letter)) & 0xFF


def b(*ops) -> bytes:
    """A binary chain: letters become their opcodes, ints are bytes; closes with 0x00."""
    out = bytearray()
    for o in ops:
        if isinstance(o, str):
            out.append(neg(o))
        elif isinstance(o, (bytes, bytearray)):
            out += o
        else:
            out.append(o & 0xFF)
    return bytes(out) + b"\x00"


def i16(*vals) -> bytes:
    return struct.pack(f"<{len(vals)}h", *vals)


def f7(left=0, right=0, settings=0, leds=0, rgb=(0,) * 12, sound=0) -> bytes:
    return bytes([0xF7, settings]) + struct.pack("<hh", left, right) + bytes([leds, *rgb, sound])


def wreq(request=2, left=0, right=0, settings=0, leds=0, tag=0x80) -> bytes:
    return bytes([tag, request, settings]) + struct.pack("<hh", left, right) + bytes([leds]) + bytes(13)


@dataclass(frozen=True)
class Case:
    name: str
    protocol: str                 # epuck1 | epuck2 | epuck2-wifi
    steps: tuple                  # ((bytes sent, expected reply, seconds to wait first), ...)
    state: dict = field(default_factory=dict)
    cite: str = ""


def S(send: bytes, expect=SILENT, wait: float = 0.0):
    return (send, expect, wait)


HELP = Re(rb'\n"A" {15}Accelerometer\r\n"B,#" {13}Body led 0=off 1=on 2=inverse\r\n(.+\r\n){25}')
ON, OFF = [True] * 8, [False] * 8
E1, E2 = "epuck1", "epuck2"

# =================================================================== the table
TEXT_E1 = [
    Case("A accelerometer", E1, (S(b"A\r", Re(rb"a,-?\d+,-?\d+,-?\d+\r\n")),), cite="Asercom.c:615-630"),
    Case("b battery raw (pct%)", E1, (S(b"b\r", Re(rb"b,\d+ \(\d+%\)\r\n")),), cite="Asercom.c:631-642"),
    Case("B,1 body on", E1, (S(b"B,1\r", b"b\r\n"),), {"body_led": True}, "Asercom.c:643-651"),
    Case("B,1 then F: LED_action shared", E1, (S(b"B,1\r", b"b\r\n"), S(b"F\r", b"f\r\n")),
         {"front_led": True}, "Asercom.c:58, 644, 680"),
    Case("C selector", E1, (S(b"C\r", Re(rb"c,\d+\r\n")),), cite="Asercom.c:652-660"),
    Case("D sets speeds", E1, (S(b"D,100,-200\r", b"d\r\n"),), {"speeds": (100, -200)}, "Asercom.c:661-670"),
    Case("D without values keeps the speeds", E1, (S(b"D,500,-400\r", b"d\r\n"), S(b"D\r", b"d\r\n")),
         {"speeds": (500, -400), "raw_speeds": (500, -400)}, "Asercom.c:58, 662"),
    Case("D,100 keeps the right speed", E1, (S(b"D,500,-400\r", b"d\r\n"), S(b"D,100\r", b"d\r\n")),
         {"speeds": (100, -400)}, "Asercom.c:662"),
    Case("D,abc keeps both", E1, (S(b"D,300,300\r", b"d\r\n"), S(b"D,abc,1\r", b"d\r\n")),
         {"speeds": (300, 300)}, "Asercom.c:662"),
    Case("D,12x,7 stops at the mismatch", E1, (S(b"D,300,300\r", b"d\r\n"), S(b"D,12x,7\r", b"d\r\n")),
         {"speeds": (12, 300)}, "Asercom.c:662"),
    Case("D values are 16-bit ints", E1, (S(b"D,70000,-5\r", b"d\r\n"), S(b"E\r", b"e,4464,-5\r\n")),
         cite="Asercom.c:58 (int is 16 bits on the dsPIC)"),
    Case("D clamps the motor, E echoes the raw value", E1,
         (S(b"D,5000,-3000\r", b"d\r\n"), S(b"E\r", b"e,5000,-3000\r\n")),
         {"speeds": (1000, -1000)}, "Asercom.c:671-678; e_motors.c e_set_speed_left"),
    Case("E after S prints the old speeds", E1,
         (S(b"D,300,-300\r", b"d\r\n"), S(b"S\r", b"s\r\n"), S(b"E\r", b"e,300,-300\r\n")),
         {"speeds": (0, 0)}, "Asercom.c:951-954, 671"),
    Case("F,1 front on", E1, (S(b"F,1\r", b"f\r\n"),), {"front_led": True}, "Asercom.c:679-687"),
    Case("F,2 toggles", E1, (S(b"F,1\r", b"f\r\n"), S(b"F,2\r", b"f\r\n")), {"front_led": False},
         "e_led.c e_set_front_led"),
    Case("G IR receiver", E1, (S(b"G\r", Re(rb"g IR check : 0x[0-9a-f]+, address : 0x[0-9a-f]+, "
                                         rb"data : 0x[0-9a-f]+\r\n")),), cite="Asercom.c:689-694"),
    Case("g gyro", E1, (S(b"g\r", Re(rb"g,-?\d+,-?\d+,-?\d+\r\n")),), cite="Asercom.c:696-707"),
    Case("H help", E1, (S(b"H\r", HELP),), cite="Asercom.c:709-751"),
    Case("I camera parameters", E1, (S(b"I\r", b"i,1,40,40,8,3200\r\n"),), cite="Asercom.c:790-795"),
    Case("J sets the camera", E1, (S(b"J,0,20,20,4\r", b"j\r\n"), S(b"I\r", b"i,0,20,20,4,400\r\n")),
         cite="Asercom.c:796-822"),
    Case("J too large: defaults", E1, (S(b"J,1,100,100,8\r", b"j\r\n"), S(b"I\r", b"i,1,40,40,8,3200\r\n")),
         cite="Asercom.c:804-810"),
    Case("K calibrates: two lines, the second later", E1,
         (S(b"K\r", b"k, Starting calibration - Remove any object in sensors range\r\n"),
          S(b"", b"k, Calibration finished\r\n", 0.6)), {"ring_leds": OFF}, "Asercom.c:823-840"),
    Case("L,3,1 one LED", E1, (S(b"L,3,1\r", b"l\r\n"),), {"ring_leds": [False] * 3 + [True] + [False] * 4},
         "Asercom.c:841-849; e_led.c"),
    Case("L,3,2 toggles", E1, (S(b"L,3,1\r", b"l\r\n"), S(b"L,3,2\r", b"l\r\n")), {"ring_leds": OFF},
         "e_led.c e_set_led case 3"),
    Case("L,8,1 all on", E1, (S(b"L,8,1\r", b"l\r\n"),), {"ring_leds": ON}, "e_led.c e_set_led default"),
    Case("L,8,2 writes 2 into one-bit latches: all off", E1, (S(b"L,2,1\r", b"l\r\n"), S(b"L,8,2\r", b"l\r\n")),
         {"ring_leds": OFF}, "e_led.c e_set_led default"),
    Case("L,9,3 all on", E1, (S(b"L,9,3\r", b"l\r\n"),), {"ring_leds": ON}, "e_led.c e_set_led default"),
    Case("L,5 keeps LED_action", E1, (S(b"L,2,1\r", b"l\r\n"), S(b"L,5\r", b"l\r\n")),
         {"ring_leds": [False, False, True, False, False, True, False, False]}, "Asercom.c:842"),
    Case("M floor sensors: 5 values", E1, (S(b"M\r", Re(rb"m,\d+,\d+,\d+,\d+,\d+\r\n")),), cite="Asercom.c:850-896"),
    Case("N proximity", E1, (S(b"N\r", Re(rb"n(,\d+){8}\r\n")),), cite="Asercom.c:897-910"),
    Case("O ambient", E1, (S(b"O\r", Re(rb"o(,\d+){8}\r\n")),), cite="Asercom.c:911-924"),
    Case("P then Q", E1, (S(b"P,5,-5\r", b"p\r\n"), S(b"Q\r", b"q,5,-5\r\n")), {"counters": (5, -5)},
         "Asercom.c:925-942"),
    Case("P,7 keeps the right counter value", E1, (S(b"P,5,-5\r", b"p\r\n"), S(b"P,7\r", b"p\r\n")),
         {"counters": (7, -5)}, "Asercom.c:926"),
    Case("R: r, then the banner after the reboot", E1,
         (S(b"D,200,200\r", b"d\r\n"), S(b"R\r", b"r\r\n"), S(b"", Re(rb"\x0c\x07WELCOME.*help\r\n"), 0.6)),
         {"speeds": (0, 0), "raw_speeds": (0, 0)}, "Asercom.c:943-950, 114-119"),
    Case("R: input is lost while the robot reboots", E1, (S(b"R\r", b"r\r\n"), S(b"V\r", SILENT)),
         cite="Asercom.c:949 RESET()"),
    Case("S stops motors and ring LEDs, keeps the body LED", E1,
         (S(b"D,100,100\r", b"d\r\n"), S(b"L,8,1\r", b"l\r\n"), S(b"B,1\r", b"b\r\n"), S(b"S\r", b"s\r\n")),
         {"speeds": (0, 0), "ring_leds": OFF, "body_led": True}, "Asercom.c:951-960"),
    Case("T sound", E1, (S(b"T,1\r", b"t\r\n"),), cite="Asercom.c:961-988"),
    Case("t is upper-cased to T: the temperature case is unreachable", E1, (S(b"t\r", b"t\r\n"),),
         cite="Asercom.c:611-613, 961-988 (case 't' at 990 never matches)"),
    Case("U microphones", E1, (S(b"U\r", Re(rb"u,\d+,\d+,\d+\r\n")),), cite="Asercom.c:1003-1010"),
    Case("V two lines", E1, (S(b"V\r", Re(rb"v,Version 1\.2\.2 August 2008 GCtronic\r\nHW version: [0-9A-F]+\r\n")),),
         cite="Asercom.c:1011-1023"),
    Case("W writes I2C, Y reads it back", E1,
         (S(b"W,60,1,5\r", b"w\r\n"), S(b"Y,60,1\r", b"y,60,1\r\ny,5\r\n")), cite="Asercom.c:1024-1049"),
    Case("Y of an absent device", E1, (S(b"Y,10,0\r", Re(rb"y,10,0\r\ny,-?\d+\r\n")),), cite="Asercom.c:1033-1049"),
    Case("Z scans I2C", E1, (S(b"Z\r", Re(rb"(\d+: \d+\r\n)+")),), cite="Asercom.c:1050-1062"),
    Case("unknown letter", E1, (S(b"X\r", b"z,Command not found\r\n"),), cite="Asercom.c:1063-1069"),
    Case("lowercase accepted", E1, (S(b"d,10,20\r", b"d\r\n"),), {"speeds": (10, 20)}, "Asercom.c:611-613"),
    Case("CR LF, then any byte starts a text line", E1, (S(b"\r\n" + bytes([0xBC]) + b"\r", b"z,Command not found\r\n"),),
         {"speeds": (0, 0)}, "Asercom.c:594-600"),
]

BIN_E1 = [
    Case("-a 6 bytes", E1, (S(b("a"), Size(6)),), cite="Asercom.c:260-286"),
    Case("-A 12 bytes", E1, (S(b("A"), Size(12)),), cite="Asercom.c:287-326"),
    Case("-b 2 bytes raw", E1, (S(b("b"), Size(2)),), cite="Asercom.c:327-337"),
    Case("-D then -E", E1, (S(b("D", i16(300, -200), "E"), i16(300, -200)),), {"speeds": (300, -200)},
         "Asercom.c:339-364"),
    Case("-D acts before the chain ends", E1, (S(b("D", i16(250, 250))[:-1], SILENT),), {"speeds": (250, 250)},
         "Asercom.c:354-355"),
    Case("-E after S: the old speeds", E1, (S(b("D", i16(300, -300)), SILENT), S(b"S\r", b"s\r\n"), S(b("E"), i16(300, -300))),
         cite="Asercom.c:359-364, 951-954"),
    Case("-g 6 bytes", E1, (S(b("g"), Size(6)),), cite="Asercom.c:366-384"),
    Case("-I 3 + 3200 bytes", E1, (S(b("I"), Size(3203, bytes([1, 40, 40]))),), cite="Asercom.c:385-394"),
    Case("-L 8 body", E1, (S(b("L", 8, 1), SILENT),), {"body_led": True}, "Asercom.c:403-408"),
    Case("-L 9 front", E1, (S(b("L", 9, 1), SILENT),), {"front_led": True}, "Asercom.c:409-413"),
    Case("-L 3 one LED", E1, (S(b("L", 3, 1), SILENT),), {"ring_leds": [False] * 3 + [True] + [False] * 4},
         "Asercom.c:414-416"),
    Case("-M 10 bytes (floor + cliff)", E1, (S(b("M"), Size(10)),), cite="Asercom.c:419-440"),
    Case("-N 16 bytes", E1, (S(b("N"), Size(16)),), cite="Asercom.c:441-455"),
    Case("-O 16 bytes", E1, (S(b("O"), Size(16)),), cite="Asercom.c:456-471"),
    Case("-P then -Q", E1, (S(b("P", i16(9, -9), "Q"), i16(9, -9)),), {"counters": (9, -9)}, "Asercom.c:473-501"),
    Case("-t 1 byte", E1, (S(b("t"), Size(1)),), cite="Asercom.c:502-508"),
    Case("-u 6 bytes", E1, (S(b("u"), Size(6)),), cite="Asercom.c:510-522"),
    Case("-U 600 + 1 bytes", E1, (S(b("U"), Size(601)),), cite="Asercom.c:523-531"),
    Case("-W takes 3 argument bytes", E1, (S(b("W", 0xBB, 0xBB, 0xBB, "E"), i16(0, 0)),), cite="Asercom.c:533-542"),
    Case("-w takes 35 argument bytes", E1, (S(b("w", bytes([0xBB]) * 35, "E"), i16(0, 0)),), cite="Asercom.c:543-567"),
    Case("unknown opcode ignored", E1, (S(b(0x80, "E"), i16(0, 0)),), cite="Asercom.c:568-569"),
    Case("-S is no binary command", E1, (S(b("D", i16(100, 100)), SILENT), S(b("S", "E"), i16(100, 100))),
         {"speeds": (100, 100)}, "Asercom.c:260-569 (no case 'S')"),
    Case("0xF7 is no e-puck1 command: its bytes are opcodes", E1, (S(b(0xF7, "E"), i16(0, 0)),),
         cite="Asercom.c:568-569"),
    Case("a chain without reading commands: no answer", E1, (S(b("D", i16(10, 10)), SILENT),),
         {"speeds": (10, 10)}, "Asercom.c:577"),
    Case("text inside an open chain is swallowed", E1,
         (S(b("D", i16(400, 400))[:-1], SILENT), S(b"S\r", SILENT), S(b"\x00", SILENT)),
         {"speeds": (400, 400)}, "Asercom.c:570-576"),
]

TEXT_E2 = [
    Case("V e-puck2 version", E2, (S(b"V\r", b"v,Version 2.0 January 2018 GCtronic\r\nHW version: FFF7\r\n"),),
         cite="Asercom2.c:1542-1553 (text case 'V'); epuck1x DataEEPROM.c:6 (HWversion 0xFFF7)"),
    Case("R is commented out", E2, (S(b"D,200,-200\r", b"d\r\n"), S(b"R\r", SILENT)), {"speeds": (200, -200)},
         "Asercom2.c:1465 (text case 'R')"),
    Case("D without values keeps the speeds (e-puck2)", E2, (S(b"D,500,-400\r", b"d\r\n"), S(b"D\r", b"d\r\n")),
         {"speeds": (500, -400)}, "Asercom2.c:1134 (text case 'D') (static speedl)"),
    Case("D values are 32-bit ints (e-puck2)", E2, (S(b"D,70000,-5\r", b"d\r\n"), S(b"E\r", b"e,70000,-5\r\n")),
         cite="Asercom2.c:1146 (text case 'E'); int is 32 bits on the STM32"),
    Case("E after S (e-puck2)", E2, (S(b"D,300,-300\r", b"d\r\n"), S(b"S\r", b"s\r\n"), S(b"E\r", b"e,300,-300\r\n")),
         {"speeds": (0, 0)}, "Asercom2.c:1473, 1146 (text cases 'S' 'E')"),
    Case("B,1 then F (e-puck2)", E2, (S(b"B,1\r", b"b\r\n"), S(b"F\r", b"f\r\n")), {"front_led": True},
         "Asercom2.c:1112, 1156 (text cases 'B' 'F')"),
    Case("b battery (e-puck2)", E2, (S(b"b\r", Re(rb"b,\d+ \(\d+%\)\r\n")),), cite="Asercom2.c:1102 (text case 'b')"),
    Case("M 5 values (e-puck2)", E2, (S(b"M\r", Re(rb"m,\d+,\d+,\d+,\d+,\d+\r\n")),), cite="Asercom2.c:1388 (text case 'M')"),
    Case("P does not set the counters (e-puck2)", E2, (S(b"P,5,-5\r", b"p\r\n"), S(b"Q\r", b"q,0,0\r\n")),
         {"counters": (0, 0)}, "e_motors.c(e2) e_set_steps_left: empty"),
    Case("L,8,2 toggles every LED (e-puck2)", E2, (S(b"L,2,1\r", b"l\r\n"), S(b"L,8,2\r", b"l\r\n")),
         {"ring_leds": [True, True, False, True, True, True, True, True]},
         "Asercom2.c:1377 (text case 'L'); epuck1x e_led.c e_set_led default: e_set_led(i, value) for each"),
    Case("H help (e-puck2)", E2, (S(b"H\r", HELP),), cite="Asercom2.c:1194 (text case 'H')"),
    Case("K (e-puck2)", E2, (S(b"K\r", b"k, Starting calibration - Remove any object in sensors range\r\n"),
                              S(b"", b"k, Calibration finished\r\n", 1.1)), cite="Asercom2.c:1353 (text case 'K')"),
    Case("Y two lines (e-puck2)", E2, (S(b"Y,82,0\r", Re(rb"y,82,0\r\ny,-?\d+\r\n")),), cite="Asercom2.c:1572 (text case 'Y')"),
    Case("Z (e-puck2)", E2, (S(b"Z\r", Re(rb"(\d+: \d+\r\n)+")),), cite="Asercom2.c:1592 (text case 'Z')"),
    Case("G, g, t, U, A, C, I, J, T, W (e-puck2)", E2,
         (S(b"G\r", Re(rb"g IR check : .*\r\n")), S(b"g\r", Re(rb"g(,-?\d+){3}\r\n")), S(b"t\r", b"t\r\n"),
          S(b"U\r", Re(rb"u(,\d+){3}\r\n")), S(b"A\r", Re(rb"a(,-?\d+){3}\r\n")), S(b"C\r", Re(rb"c,\d+\r\n")),
          S(b"I\r", b"i,1,40,40,8,3200\r\n"), S(b"J,1,40,40,8\r", b"j\r\n"), S(b"T,2\r", b"t\r\n"),
          S(b"W,82,1,1\r", b"w\r\n")), cite="Asercom2.c:1168, 1179, 1517, 1532, 1088, 1123, 1312, 1322, 1485, 1559 (text cases 'G' 'g' 't' 'U' 'A' 'C' 'I' 'J' 'T' 'W')"),
]

BIN_E2 = [
    Case("-M 8 bytes (e-puck2)", E2, (S(b("M"), Size(8)),), cite="Asercom2.c:874 (binary case 'M') (3 ground + 1 cliff)"),
    Case("-U commented out (e-puck2)", E2, (S(b("U"), SILENT),), cite="Asercom2.c:964 (binary case 'U')"),
    Case("-Y reads I2C: 2 args, 1 byte", E2, (S(b("Y", 0x52, 0, "E"), Size(5)),), cite="Asercom2.c:1017 (binary case 'Y') (binary)"),
    Case("0xF5 button 1 byte", E2, (S(b(0xF5), Size(1)),), cite="Asercom2.c:590 (binary case 0xB)"),
    Case("0xF4 four microphones 8 bytes", E2, (S(b(0xF4), Size(8)),), cite="Asercom2.c:594 (binary case 0xC)"),
    Case("0xF3 ToF 2 bytes", E2, (S(b(0xF3), Size(2)),), cite="Asercom2.c:612 (binary case 0xD)"),
    Case("0xF2 SD state 1 byte", E2, (S(b(0xF2), Size(1)),), cite="Asercom2.c:623 (binary case 0xE)"),
    Case("0xF1 magnetometer: argument 0 does not close the chain", E2, (S(b(0xF1, 0, "E"), Size(5)),),
         cite="Asercom2.c:633 (binary case 0xF)"),
    Case("0xF0 proximity state: 1 arg, 1 byte", E2, (S(b(0xF0, 0, "E"), Size(5)),), cite="Asercom2.c:664 (binary case 0x10)"),
    Case("0xEF ToF enable: 1 arg, 1 byte", E2, (S(b(0xEF, 0), Size(1)),), cite="Asercom2.c:696 (binary case 0x11)"),
    Case("0xF8 all sensors 103 bytes", E2, (S(b(0xF8), Size(103)),), cite="Asercom2.c:296 (binary case 0x8)"),
    Case("0xF7 + 0xF8 cycle", E2, (S(b(f7(300, -300), 0xF8), Size(103)),), {"speeds": (300, -300)},
         "Asercom2.c:470, 296 (binary cases 0x9 0x8)"),
    Case("0xF7 bit2: counters stay, speeds stay, E echoes the values", E2,
         (S(b(f7(300, -300)), SILENT), S(b(f7(7, -9, settings=4), "E"), i16(7, -9))),
         {"speeds": (300, -300), "counters_not": (7, -9)}, "Asercom2.c:470 (binary case 0x9); e_motors.c(e2) e_set_steps_left"),
    Case("0xF7 LEDs", E2, (S(b(f7(leds=0x3F)), SILENT),),
         {"ring_leds": [True, False] * 4, "body_led": True, "front_led": True}, "Asercom2.c:470 (binary case 0x9)"),
    Case("0xF6 RGB 12 bytes", E2, (S(b(0xF6, bytes(range(12)), "E"), Size(4)),), {"rgb": tuple(range(12))},
         "Asercom2.c:574 (binary case 0xA)"),
    Case("-t 1 byte (e-puck2)", E2, (S(b("t"), Size(1, b"\x00")),), cite="Asercom2.c:943 (binary case 't')"),
    Case("-w 35 args, no answer (e-puck2)", E2, (S(b("w", bytes([0xBB]) * 35), SILENT),), cite="Asercom2.c:992 (binary case 'w')"),
    Case("-D negative, text E prints the unsigned value (e-puck2)", E2,
         (S(b("D", i16(-300, 300)), SILENT), S(b"E\r", b"e,65236,300\r\n")), {"speeds": (-300, 300)},
         "Asercom2.c:791 (binary case 'D') ((unsigned int) c2 << 8, 32-bit int); e_motors.c(e2) (int16_t)"),
    Case("-a -A -g -b -E -Q -N -O -I -u (e-puck2)", E2,
         (S(b("a", "A", "g", "b", "E", "Q", "N", "O", "u"), Size(6 + 12 + 6 + 2 + 4 + 4 + 16 + 16 + 6)),
          S(b("I"), Size(3203))), cite="Asercom2.c:727, 748, 822, 784, 815, 934, 895, 902, 951, 841 (binary cases 'a' 'A' 'g' 'b' 'E' 'Q' 'N' 'O' 'u' 'I')"),
]

# WiFi rows: the steps are scenario names run by run_wifi() (see there)
WIFI = [
    Case("nothing before the first valid command", "epuck2-wifi", (("silent_until_request",),),
         cite="socket_e-puck2.c:121, 182"),
    Case("request 0x02: a stream of 0x02 + 104 bytes, tag and body two sends", "epuck2-wifi", (("stream", 2),),
         {"speeds": (100, -100)}, "socket_e-puck2.c:171-172, 182-196, 240-264"),
    Case("request 0x00: a stream of empty 0x03 packets", "epuck2-wifi", (("stream", 0),),
         {"speeds": (100, -100)}, "socket_e-puck2.c:190-191, 266-276"),
    Case("request 0x01: 0x01 + 38400-byte images", "epuck2-wifi", (("stream", 1),), cite="socket_e-puck2.c:200-238"),
    Case("request 0x03: image, then sensors one loop later", "epuck2-wifi", (("stream", 3),),
         cite="socket_e-puck2.c:229-231"),
    Case("request 0x04: nothing sent, the actuators applied", "epuck2-wifi", (("stream", 4),),
         {"speeds": (100, -100)}, "socket_e-puck2.c:188-195"),
    Case("a first command with another tag is not valid", "epuck2-wifi", (("bad_tag_first",),),
         {"speeds": (0, 0)}, "socket_e-puck2.c:171, 174-178"),
    Case("after a valid command the tag is not checked", "epuck2-wifi", (("bad_tag_later",),),
         {"speeds": (-250, 250)}, "socket_e-puck2.c:174-178, 188"),
    Case("a first command split across two reads is dropped", "epuck2-wifi", (("split_first",),),
         {"speeds": (0, 0)}, "socket_e-puck2.c:174-182"),
    Case("a later split command is completed (MSG_WAITALL) and applied", "epuck2-wifi", (("split_later",),),
         {"speeds": (-120, 120)}, "socket_e-puck2.c:176-177"),
    Case("a second client waits in the backlog", "epuck2-wifi", (("backlog",),),
         {"speeds": (-77, 77)}, "socket_e-puck2.c:110, 119-135, 206-209"),
    Case("105+ bytes waiting: older commands thrown away", "epuck2-wifi", (("flush",),),
         {"speeds": (66, 66)}, "socket_e-puck2.c:149-162"),
    Case("the robot socket has no TCP_NODELAY", "epuck2-wifi", (("no_nodelay",),),
         cite="socket_e-puck2.c (no setsockopt TCP_NODELAY)"),
    Case("a peer that closes before any valid command wedges the task", "epuck2-wifi", (("wedge",),),
         cite="socket_e-puck2.c:171-182 (recv 0 -> MSG_WAITALL 0 -> no send, no accept)"),
    Case("the WiFi LED byte", "epuck2-wifi", (("leds",),),
         {"ring_leds": [True, False] * 4, "body_led": True, "front_led": True},
         "socket_e-puck2.c:188 -> Asercom2.c:470 (0xF7)"),
]

TABLE = TEXT_E1 + BIN_E1 + TEXT_E2 + BIN_E2 + WIFI


# =================================================================== runner
def _matches(expect, got: bytes) -> bool:
    if isinstance(expect, Re):
        return re.fullmatch(expect.pattern, got, re.S) is not None
    if isinstance(expect, Size):
        return len(got) == expect.n and got.startswith(expect.prefix)
    return got == expect


def _want(expect) -> int | None:
    if isinstance(expect, Size):
        return expect.n
    if isinstance(expect, bytes):
        return len(expect)
    return None


class _Stream:
    """The PC end of a pty or a TCP connection."""

    def __init__(self, fd=None, sock=None) -> None:
        self.fd, self.sock = fd, sock

    def fileno(self):
        return self.sock.fileno() if self.sock else self.fd

    def write(self, data: bytes) -> None:
        if self.sock:
            self.sock.sendall(data)
        else:
            os.write(self.fd, data)

    def read_some(self, timeout: float) -> bytes:
        r, _, _ = select.select([self.fileno()], [], [], max(0.0, timeout))
        if not r:
            return b""
        try:
            return self.sock.recv(65536) if self.sock else os.read(self.fd, 65536)
        except (BlockingIOError, OSError):
            return b""

    def read_reply(self, expect, quiet: float = 0.15, limit: float = 1.5) -> bytes:
        want, got = _want(expect), b""
        t_end = time.monotonic() + limit
        while time.monotonic() < t_end:
            if want is not None and len(got) >= want:
                got += self.read_some(0.05)            # nothing more may follow
                if len(got) == want:
                    return got
            d = self.read_some(quiet if want is None or want == 0 else t_end - time.monotonic())
            if not d:
                if want is None or want == 0:
                    return got
                continue
            got += d
            if isinstance(expect, Re) and _matches(expect, got):
                quiet_more = self.read_some(0.05)
                return got + quiet_more
        return got

    def close(self) -> None:
        if self.sock:
            self.sock.close()
        else:
            os.close(self.fd)


def check_state(robot, state: dict) -> list[str]:
    bad = []
    for k, v in state.items():
        if k == "counters_not":
            if tuple(robot.step_counters()) == v:
                bad.append(f"counters were set to {v}")
            continue
        got = robot.step_counters() if k == "counters" else getattr(robot, k)
        got = list(got) if isinstance(v, list) else (tuple(got) if isinstance(v, tuple) else got)
        if got != v:
            bad.append(f"{k}: {got!r} != {v!r}")
    return bad


def run_sercom(case: Case, transport: str, mods) -> list[str]:
    """Run one SerCom row on a fresh robot over ``transport`` ("pty" | "tcp");
    returns what did not match (empty: the row passes)."""
    ve = mods
    robot = ve.VirtualEpuck(ve.IdealWheels(), protocol=case.protocol, name="conf")
    srv = ve.serve_pty(robot) if transport == "pty" else ve.serve_tcp(robot)
    try:
        if transport == "pty":
            fd = os.open(srv.path, os.O_RDWR | os.O_NOCTTY)
            tty.setraw(fd)
            st = _Stream(fd=fd)
        else:
            st = _Stream(sock=socket.create_connection(("127.0.0.1", srv.port), timeout=2))
        bad = []
        try:
            for k, (send, expect, wait) in enumerate(case.steps):
                if send:
                    st.write(send)
                if wait:
                    time.sleep(wait)
                got = st.read_reply(expect)
                if not _matches(expect, got):
                    bad.append(f"step {k}: got {got[:80]!r}{'...' if len(got) > 80 else ''} "
                               f"({len(got)} B), want {expect!r}"[:300])
            time.sleep(0.02)
            bad += check_state(robot, case.state)
        finally:
            st.close()
        return bad
    finally:
        srv.close()


# ------------------------------------------------------------------ WiFi
def _tcp(srv):
    s = socket.create_connection(("127.0.0.1", srv.port), timeout=2)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return _Stream(sock=s)


def _collect(st: _Stream, seconds: float) -> bytes:
    got, t_end = b"", time.monotonic() + seconds
    while time.monotonic() < t_end:
        got += st.read_some(t_end - time.monotonic())
    return got


def _tags(data: bytes, C) -> list:
    return C.WifiReplyDecoder().feed(data)


def run_wifi(case: Case, mods) -> list[str]:
    ve, C = mods, mods.C
    robot = ve.VirtualEpuck(ve.IdealWheels(), protocol="epuck2-wifi", name="conf")
    srv = ve.serve_tcp(robot)
    bad: list[str] = []
    try:
        bad += _WIFI_SCENARIOS[case.steps[0][0]](srv, robot, C, *case.steps[0][1:])
        time.sleep(0.05)
        bad += check_state(robot, case.state)
    finally:
        srv.close()
    return bad


def _w_silent(srv, robot, C):
    st = _tcp(srv)
    try:
        got = _collect(st, 0.3)
        return [] if got == b"" else [f"sent {len(got)} B before any command"]
    finally:
        st.close()


def _w_stream(srv, robot, C, bits):
    st = _tcp(srv)
    try:
        st.write(wreq(bits, 100, -100))
        got = _collect(st, 1.5 if bits & 1 else 0.6)
    finally:
        st.close()
    pk = _tags(got, C)
    kinds = [type(p).__name__ for p in pk]
    sizes = list(getattr(srv, "write_sizes", []))
    if bits == 4:
        return [] if not got else [f"sent {kinds[:5]} for request 0x04"]
    want = {0: {"Empty"}, 1: {"Image"}, 2: {"SensorPacket"}, 3: {"Image", "SensorPacket"}}[bits]
    bad = []
    if len(pk) < (2 if bits & 1 else 10) or set(kinds) != want:
        bad.append(f"packets {kinds[:6]} ({len(pk)}), want a stream of {sorted(want)}")
    if bits == 2 and sizes[:4] != [1, 104, 1, 104]:
        bad.append(f"robot send sizes {sizes[:4]}, want tag and body apart [1, 104, 1, 104]")
    if bits == 3 and kinds[:2] != ["Image", "SensorPacket"]:
        bad.append(f"first packets {kinds[:2]}")
    return bad


def _w_bad_tag_first(srv, robot, C):
    st = _tcp(srv)
    try:
        st.write(wreq(2, 100, 100, tag=0x81))
        got = _collect(st, 0.4)
    finally:
        st.close()
    return [] if not got else [f"answered a first command tagged 0x81 ({len(got)} B)"]


def _w_bad_tag_later(srv, robot, C):
    st = _tcp(srv)
    try:
        st.write(wreq(2, 100, 100))
        _collect(st, 0.2)
        st.write(wreq(2, -250, 250, tag=0x42))
        got = _collect(st, 0.3)
    finally:
        st.close()
    return [] if _tags(got, C) else ["the stream stopped"]


def _w_split_first(srv, robot, C):
    st = _tcp(srv)
    try:
        r = wreq(2, 100, 100)
        st.write(r[:10])
        time.sleep(0.1)
        st.write(r[10:])
        got = _collect(st, 0.4)
    finally:
        st.close()
    return [] if not got else [f"answered a split first command ({len(got)} B)"]


def _w_split_later(srv, robot, C):
    st = _tcp(srv)
    try:
        st.write(wreq(2, 100, 100))
        _collect(st, 0.2)
        r = wreq(2, -120, 120)
        st.write(r[:7])
        time.sleep(0.1)
        st.write(r[7:])
        _collect(st, 0.2)
    finally:
        st.close()
    return []


def _w_backlog(srv, robot, C):
    a = _tcp(srv)
    try:
        a.write(wreq(2, 50, 50))
        _collect(a, 0.2)
        b2 = _tcp(srv)
        try:
            b2.write(wreq(0, -77, 77))
            first = _collect(b2, 0.3)
            still = _tags(_collect(a, 0.2), C)
            bad = []
            if first:
                bad.append(f"the second client was served at once ({len(first)} B)")
            if not still:
                bad.append("the first client was dropped")
            if tuple(robot.speeds) != (50, 50):
                bad.append(f"the second client's command applied while the first is served: {robot.speeds}")
            a.close()
            a = None
            later = _tags(_collect(b2, 0.5), C)
            if not later or not all(type(p).__name__ == "Empty" for p in later):
                bad.append(f"after the first closed, the second got {[type(p).__name__ for p in later][:4]}")
            return bad
        finally:
            b2.close()
    finally:
        if a is not None:
            a.close()


def _w_flush(srv, robot, C):
    st = _tcp(srv)
    try:
        st.write(wreq(2, 10, 10))
        _collect(st, 0.2)
        st.write(b"".join(wreq(2, 11 + k, 11 + k) for k in range(5)) + wreq(2, 66, 66))
        _collect(st, 0.3)
        seen = [c.actuators.left for t, c in robot.history if hasattr(c, "actuators")]
    finally:
        st.close()
    return [] if 11 not in seen else [f"older queued commands were applied: {seen}"]


def _w_no_nodelay(srv, robot, C):
    st = _tcp(srv)
    try:
        st.write(wreq(2))
        _collect(st, 0.1)
        conn = getattr(srv, "_conn", None)
        nd = conn.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) if conn else None
    finally:
        st.close()
    return [] if nd == 0 else [f"robot socket TCP_NODELAY={nd}"]


def _w_leds(srv, robot, C):
    st = _tcp(srv)
    try:
        st.write(wreq(2, leds=0x3F))
        _collect(st, 0.2)
    finally:
        st.close()
    return []


def _w_wedge(srv, robot, C):
    a = _tcp(srv)
    a.close()                          # connects, says nothing, leaves
    time.sleep(0.1)
    b2 = _tcp(srv)
    try:
        b2.write(wreq(2, 30, 30))
        got = _collect(b2, 0.4)
    finally:
        b2.close()
    bad = [] if not got else [f"a client after a silent close was served ({len(got)} B)"]
    robot.drop_link()                  # the robot's WiFi reconnects: the task starts again
    robot.restore_link()
    time.sleep(0.05)
    c3 = _tcp(srv)
    try:
        c3.write(wreq(2, 40, 40))
        if not _tags(_collect(c3, 0.4), C):
            bad.append("not served after the WiFi came back")
    finally:
        c3.close()
    return bad


_WIFI_SCENARIOS = {"wedge": _w_wedge, "silent_until_request": _w_silent, "stream": _w_stream, "bad_tag_first": _w_bad_tag_first,
                   "bad_tag_later": _w_bad_tag_later, "split_first": _w_split_first,
                   "split_later": _w_split_later, "backlog": _w_backlog, "flush": _w_flush,
                   "no_nodelay": _w_no_nodelay, "leds": _w_leds}


def rows():
    """(case, transport) pairs: SerCom rows over pty and TCP, WiFi rows over TCP."""
    for c in TABLE:
        if c.protocol == "epuck2-wifi":
            yield c, "tcp"
        else:
            yield c, "pty"
            yield c, "tcp"


def run(case: Case, transport: str) -> list[str]:
    from sim_fallback import virtual_epuck as ve
    if case.protocol == "epuck2-wifi":
        return run_wifi(case, ve)
    return run_sercom(case, transport, ve)


if __name__ == "__main__":
    results = []
    for c, t in rows():
        try:
            bad = run(c, t)
        except Exception as e:            # an old tree may lack what a row needs
            bad = [f"error {e!r}"]
        results.append((c, t, bad))
        if "-v" in sys.argv and bad:
            print(f"FAIL {c.protocol} {t} {c.name}: {bad}")
    by_case = {}
    for c, t, bad in results:
        by_case.setdefault(c.name + c.protocol, []).append(not bad)
    passed_rows = sum(all(v) for v in by_case.values())
    print(f"conformance: {passed_rows}/{len(by_case)} behaviours pass on both transports; "
          f"{sum(bool(b) for _, _, b in results)} of {len(results)} runs fail")
