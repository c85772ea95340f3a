"""Bounds and constants that the command line, the REST requests and the
trial builder share (DESIGN.md decision 9: a request field without bounds is
a defect; one bound, one place).

Only plain numbers, names and patterns here: no imports from the rest of the
stack, so every layer may use it.
"""
from __future__ import annotations

# ------------------------------------------------------------ request bounds
MAX_ROBOTS = 50                  # robots in one trial (CLI --robots, REST robots)
MAX_SEED = 2**31 - 1             # seeds and ids (a signed 32-bit integer)
MAX_ID = 2**31 - 1
MAX_TIME_S = 86_400.0            # a trial's time limit, seconds (CLI --max-time, REST max_time_s)
COORD_M = 100.0                  # |x|, |y| of any position, metres (an arena is at most 100 m wide)
ANGLE_RAD = 10.0                 # |yaw| of a requested pose, radians (any winding, bounded)
SIZE_M = 100.0                   # an object's size, metres
MAX_WAYPOINTS = 64
MAX_NAME = 64                    # names of robots, scenarios, bodies
MIN_REALTIME_FACTOR = 0.05       # paced trials: at most 20 s of wall time per simulated second
MAX_REALTIME_FACTOR = 1000.0

# --------------------------------------------------------------- the loop
TICK_RATE_HZ = 10.0              # the default control rate (paper-sim; a lab's tick_rate_hz, a profile's rate)
TICK_PERIOD_S = 1.0 / TICK_RATE_HZ

# --------------------------------------------------------------- battery
BATTERY_V_PER_RAW = 1.0 / 819.2     # e-puck2 firmware's battery scale (reference/epuck_protocol.md)
BATTERY_LOW_RAW = 2900              # "low" in the firmware; off at 2600
# below this no answering e-puck's battery reads (the firmware switches off at 2600 raw, 3.17 V): the
# figure of a link going down (seen on the twin: 0.30 V as e2's radio closed), not a low battery
BATTERY_PLAUSIBLE_MIN_V = 2.0

# ------------------------------------------------------------------ names
OBJECT = "object"                # the pushed object's body name in every frame


def robot_name(i: int) -> str:
    """The name of robot ``i`` of a trial with no lab names (fallback, plain replays)."""
    return f"r{int(i)}"


def robot_names(n: int) -> list[str]:
    """``r0 .. r{n-1}``: the robots of a trial with no lab names."""
    return [robot_name(i) for i in range(int(n))]


def twin_robot_name(i: int) -> str:
    """The lab twin's name of its robot ``i`` (``e1`` ..): the lab file's robot name."""
    return f"e{int(i) + 1}"


def twin_tracking_name(i: int) -> str:
    """The lab twin's rigid-body name of its robot ``i`` (``epuck1`` ..), as Motive names it."""
    return f"epuck{int(i) + 1}"


# ---------------------------------------------------------------- uploads
UPLOAD_NAME_PATTERN = r"^[A-Za-z0-9_-]{1,64}\.csv$"      # an uploaded pose recording's name
UPLOAD_NAME_RULE = "letters, digits, _ and - then .csv"
MAX_UPLOAD_NAME = 68

# ---------------------------------------------------------------- markers
MARKER_DICTIONARY = "DICT_4X4_100"   # robots', object's and floor markers (a lab's markers.dictionary default)
BOARD_DICTIONARY = "DICT_5X5_100"    # the ChArUco camera-calibration board's: another family than the
                                     # arena's, so board and arena markers are never mistaken for each other
