"""The lab twin's world description (:mod:`sim_fallback.lab_sim`) as typed
settings, validated as the lab model is (:mod:`hil.lab_config`: pydantic,
strict numbers, unknown keys refused, every number bounded, errors that name
the field).  Before, the world was a plain dict read with ``.get`` and a
default at each use: a typo'd key was ignored and ``pose_rate_hz: 0`` or
``wifi_port: 70000`` reached the twin.

A field left out is left out of :meth:`WorldSettings.as_world` too, so the
twin keeps its documented defaults (the module docstring of ``lab_sim``).

The one description of the simulated lab: the twin (:class:`sim_fallback.lab_sim.LabSim`)
and the fallback builders (:func:`hil.builder.simulated_lab` with ``world=``)
both build their plant from the same :class:`WorldSettings` accessors (arena,
object, robots and their start poses, robot spec, plant constants, hidden
wheel factors), so a world setting given once reaches both.
"""
from __future__ import annotations

import math
from typing import Annotated, Literal, Optional

import numpy as np
from pydantic import Field, StrictBool, StrictFloat, StrictInt, ValidationError, field_validator

from hil.link_dialects import PROTOCOLS
from hil.lab_config import (ARUCO_DICTIONARIES, NAME_PATTERN, POSE, LabXY, StrictModel,
                            format_validation_error)
from hil.limits import COORD_M, SIZE_M
from hil.model import EPUCK1, EPUCK2, Arena, ObjectSpec, RobotSpec, as_outline

from .plant import LAB_CONSTANTS, PlantSettings, with_lab_constants
from .radio import RADIO_PROFILES

# the virtual firmware (sim_fallback.virtual_epuck) that serves each link protocol
FIRMWARE = {"epuck1-text": "epuck1", "epuck1-binary": "epuck1", "epuck2": "epuck2",
            "epuck2-wifi": "epuck2-wifi"}
RADIOS = ("ideal", "realistic")          # sim_fallback.radio.RADIO_PROFILES
PORT = Annotated[StrictInt, Field(ge=0, le=65535)]        # 0: any free port
FACTOR = Annotated[StrictFloat, Field(ge=0.5, le=1.5)]


MAX_HIDDEN_OFFSET_M = 0.05
MAX_HIDDEN_HEADING_RAD = 0.8


def hidden_miscalibration(robots: list[dict], spec: dict | None) -> dict[str, dict]:
    """Per robot name: ``marker_offset_m`` (x, y in the robot frame),
    ``heading_offset_rad``, ``wheel_factors`` (left, right).  Random from
    ``spec['seed']`` (none when ``spec`` is None), a robot's ``hidden`` entry
    overriding; bounded (a twin must stay a plausible lab)."""
    spec = dict(spec or {})
    rng = np.random.default_rng(np.random.SeedSequence([int(spec.get("seed", 0)), 13]))
    max_off = float(spec.get("max_offset_m", 0.010))
    max_head = math.radians(float(spec.get("max_heading_deg", 15.0)))
    lo, hi = (float(v) for v in spec.get("wheel_factors", (0.9, 1.1)))
    out = {}
    for r in robots:
        if spec:
            rad, ang = rng.uniform(0.3, 1.0) * max_off, rng.uniform(-math.pi, math.pi)
            h = {"marker_offset_m": [rad * math.cos(ang), rad * math.sin(ang)],
                 "heading_offset_rad": float(rng.uniform(0.3, 1.0) * max_head * rng.choice([-1, 1])),
                 "wheel_factors": [float(v) for v in rng.uniform(lo, hi, 2)]}
        else:
            h = {"marker_offset_m": [0.0, 0.0], "heading_offset_rad": 0.0, "wheel_factors": [1.0, 1.0]}
        h.update(r.get("hidden") or {})
        ox, oy = (float(v) for v in h["marker_offset_m"])
        ph = float(h["heading_offset_rad"])
        fl, fr = (float(v) for v in h["wheel_factors"])
        if not all(map(math.isfinite, (ox, oy, ph, fl, fr))) or math.hypot(ox, oy) > MAX_HIDDEN_OFFSET_M \
                or abs(ph) > MAX_HIDDEN_HEADING_RAD or not (0.5 <= fl <= 1.5 and 0.5 <= fr <= 1.5):
            raise ValueError(f"robots.{r['name']}.hidden: offset <= {MAX_HIDDEN_OFFSET_M} m, |heading| <= "
                             f"{MAX_HIDDEN_HEADING_RAD} rad, wheel factors in [0.5, 1.5]; got {h}")
        out[r["name"]] = {"marker_offset_m": [ox, oy], "heading_offset_rad": ph, "wheel_factors": [fl, fr]}
    return out


class WorldError(ValueError):
    """A world description the twin cannot use; the message names the field."""


class TwinArena(StrictModel):
    width_m: StrictFloat = Field(2.0, gt=0, le=COORD_M)     # the lab file's bound (a twin writes one)
    height_m: StrictFloat = Field(2.0, gt=0, le=COORD_M)
    obstacles: list[Annotated[list[LabXY], Field(min_length=3, max_length=256)]] = Field(
        default_factory=list, max_length=64)


class TwinObject(StrictModel):
    shape: Literal["rectangle", "octagon", "triangle", "polygon"] = "rectangle"
    size: Optional[list[Annotated[StrictFloat, Field(gt=0, le=SIZE_M)]]] = Field(None, min_length=1, max_length=2)
    vertices: Optional[list[LabXY]] = Field(None, min_length=3, max_length=256)
    mass_kg: Optional[StrictFloat] = Field(None, gt=0, le=1000)
    friction: Optional[StrictFloat] = Field(None, ge=0, le=5)
    pose: Optional[POSE] = None
    tracking: Optional[str] = Field(None, min_length=1, max_length=64, description="its rigid-body name")
    marker_id: Optional[StrictInt] = Field(None, ge=0, le=100000)


class Hidden(StrictModel):
    """A robot's own hidden miscalibration (bounds checked again with the random ones)."""
    marker_offset_m: Optional[tuple[StrictFloat, StrictFloat]] = None
    heading_offset_rad: Optional[StrictFloat] = Field(None, ge=-3.2, le=3.2)
    wheel_factors: Optional[tuple[FACTOR, FACTOR]] = None


class TwinRobot(StrictModel):
    name: str = Field(..., pattern=NAME_PATTERN)
    tracking: Optional[str] = Field(None, min_length=1, max_length=64, description="its rigid-body name")
    pose: POSE
    protocol: Optional[Literal[PROTOCOLS]] = None            # type: ignore[valid-type]
    radio: Optional[Literal[RADIOS]] = None                  # type: ignore[valid-type]
    marker_id: Optional[StrictInt] = Field(None, ge=0, le=100000)
    motor_quantisation: Optional[StrictBool] = None
    hidden: Optional[Hidden] = None


class Miscalibration(StrictModel):
    seed: StrictInt = Field(0, ge=0, le=2**31 - 1)
    max_offset_m: Optional[StrictFloat] = Field(None, ge=0, le=0.05)
    max_heading_deg: Optional[StrictFloat] = Field(None, ge=0, le=45)
    wheel_factors: Optional[tuple[FACTOR, FACTOR]] = None


class Operator(StrictModel):
    delay_s: Optional[StrictFloat] = Field(None, ge=0, le=3600)


class TwinCamera(StrictModel):
    dictionary: Optional[str] = Field(None, max_length=32)
    fps: Optional[StrictFloat] = Field(None, gt=0, le=120)
    image_size: Optional[tuple[Annotated[StrictInt, Field(ge=64, le=8192)],
                               Annotated[StrictInt, Field(ge=64, le=8192)]]] = None
    robot_side_m: Optional[StrictFloat] = Field(None, gt=0, le=0.5)
    robot_height_m: Optional[StrictFloat] = Field(None, ge=0, le=1)
    object_side_m: Optional[StrictFloat] = Field(None, gt=0, le=0.5)
    latency_s: Optional[StrictFloat] = Field(None, ge=0, le=10)
    distortion: Optional[list[Annotated[StrictFloat, Field(ge=-10, le=10)]]] = Field(None, min_length=4,
                                                                                      max_length=8)
    blur_sigma_px: Optional[StrictFloat] = Field(None, ge=0, le=20)
    noise_sigma: Optional[StrictFloat] = Field(None, ge=0, le=100)
    supersample: Optional[StrictInt] = Field(None, ge=1, le=4)
    seed: Optional[StrictInt] = Field(None, ge=0, le=2**31 - 1)
    port: Optional[PORT] = None

    @field_validator("dictionary")
    @classmethod
    def _known(cls, v):
        if v is not None and v not in ARUCO_DICTIONARIES:
            raise ValueError(f"unknown ArUco dictionary {v!r}; one of {', '.join(ARUCO_DICTIONARIES)}")
        return v


class WorldSettings(StrictModel):
    """The world of one lab twin (the keys of ``lab_sim``'s module docstring)."""
    arena: Optional[TwinArena] = None
    object: TwinObject
    robots: list[TwinRobot] = Field(..., min_length=1, max_length=64)
    poses_to: Optional[tuple[Annotated[str, Field(min_length=1, max_length=253)], PORT]] = None
    pose_rate_hz: Optional[StrictFloat] = Field(None, gt=0, le=1000)
    miscalibration: Optional[Miscalibration] = None
    reset_port: Optional[PORT] = None
    radio: Optional[Literal[RADIOS]] = None                  # type: ignore[valid-type]
    radio_seed: Optional[StrictInt] = Field(None, ge=0, le=2**31 - 1)
    wifi_port: Optional[PORT] = None
    motor_quantisation: Optional[StrictBool] = None
    natnet_port: Optional[PORT] = None
    natnet_rate_hz: Optional[StrictFloat] = Field(None, gt=0, le=1000)
    camera: Optional[TwinCamera] = None
    operator: Optional[Operator] = None
    plant: Optional[dict[Literal[LAB_CONSTANTS], Annotated[StrictFloat, Field(ge=0, le=10)]]] = None  # type: ignore[valid-type]

    @field_validator("robots")
    @classmethod
    def _unique(cls, v):
        names = [r.name for r in v]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"robot name {dup[0]!r} is used twice")
        return v

    def as_world(self) -> dict:
        """The validated world as the twin's dict: only the keys that were given."""
        return self.model_dump(mode="json", exclude_none=True)

    # ------------------------------------ the simulated lab (twin and builders)
    def arena_spec(self) -> Arena:
        a = self.arena or TwinArena()
        return Arena(float(a.width_m), float(a.height_m), tuple(as_outline(o) for o in a.obstacles))

    def object_spec(self) -> ObjectSpec:
        o = self.object
        return ObjectSpec.make(o.shape, o.size if o.size is not None else [0.14, 0.48],
                               o.mass_kg if o.mass_kg is not None else 0.55,
                               o.friction if o.friction is not None else 0.5, vertices=o.vertices)

    def object_pose(self) -> tuple[float, float, float]:
        return tuple(float(v) for v in (self.object.pose or (0.0, 0.0, 0.0)))

    def robot_names(self) -> list[str]:
        return [r.name for r in self.robots]

    def robot_poses(self) -> np.ndarray:
        """(N, 3) start poses (wheel axis), in the world's order."""
        return np.array([r.pose for r in self.robots], float)

    def robot_spec(self) -> RobotSpec:
        """EPUCK2 when any robot speaks an e-puck2 protocol, else EPUCK1."""
        return EPUCK2 if any(str(r.protocol or "").startswith("epuck2") for r in self.robots) else EPUCK1

    def hidden(self) -> dict[str, dict]:
        """Per robot: its hidden miscalibration (:func:`hidden_miscalibration`)."""
        w = self.as_world()
        return hidden_miscalibration(w["robots"], w.get("miscalibration"))

    def wheel_factors(self) -> np.ndarray:
        """(N, 2) the robots' hidden wheel factors, in the world's order."""
        h = self.hidden()
        return np.array([h[r.name]["wheel_factors"] for r in self.robots], float)

    def plant_settings(self, base: PlantSettings = PlantSettings()) -> PlantSettings:
        """``base`` with the world's hidden plant constants (``plant:``)."""
        return with_lab_constants(base, self.robot_spec().axle_m, self.plant or {})


def parse_world(world) -> WorldSettings:
    """``world`` (a dict, or WorldSettings) validated; WorldError naming the field."""
    if isinstance(world, WorldSettings):
        return world
    if not isinstance(world, dict):
        raise WorldError(f"world: a mapping, got {type(world).__name__}")
    try:
        return WorldSettings.model_validate(world)
    except ValidationError as e:
        raise WorldError("world: " + format_validation_error(e)) from None
