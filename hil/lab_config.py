"""The lab configuration: arena, objects, robots and the pose source, as typed
pydantic models (validated with errors that name the field), loaded from YAML.

Example ``lab.yaml``::

    arena: {width_m: 2.0, height_m: 2.0}
    objects:
      - {name: box, rigid_body: object, shape: rectangle, size: [0.14, 0.48],
         mass_kg: 0.55, friction: 0.5}
    robots:
      - {name: e1, rigid_body: epuck1, protocol: epuck1-binary, port: /dev/rfcomm0}
      - {name: e2, marker_id: 7, protocol: epuck2, port: "socket://10.0.0.12:1000",
         calibration: {left_factor: 0.98, right_factor: 1.01}}
    pose_source: {kind: udp-json, host: 127.0.0.1, port: 5005}

A robot is tracked either by its motion-capture rigid-body name or by its
ArUco marker id (the pose source's body name is then the id as a string).
"""
from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Literal, Optional

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

PROTOCOLS = ("epuck1-text", "epuck1-binary", "epuck2", "epuck2-wifi")
NAME_PATTERN = r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,31}$"


class LabConfigError(ValueError):
    """A lab configuration that cannot be used; the message names the field."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class FloorMarkerModel(_Strict):
    """A fixed marker at a surveyed arena position (written by ``hil calibrate arena``)."""
    id: int = Field(..., ge=0, le=100000)
    x: float
    y: float
    yaw: float = 1.5707963267948966
    side_m: float = Field(0.08, gt=0, le=1)
    height_m: float = Field(0.0, ge=0, le=3)


class ArenaModel(_Strict):
    width_m: float = Field(2.0, gt=0, le=100)
    height_m: float = Field(2.0, gt=0, le=100)
    obstacles: list[list[tuple[float, float]]] = Field(default_factory=list, max_length=64)
    goal: Optional[tuple[float, float]] = None
    waypoints: Optional[list[tuple[float, float]]] = Field(None, max_length=64)
    floor_markers: list[FloorMarkerModel] = Field(default_factory=list, max_length=64)
    object: Optional[dict] = Field(None, description="calibration's copy of the object (shape, size, pose)")


class ObjectModel(_Strict):
    name: str = Field("object", pattern=NAME_PATTERN)
    rigid_body: Optional[str] = Field(None, max_length=64, description="tracking name of the object")
    marker_id: Optional[int] = Field(None, ge=0, le=100000)
    shape: Literal["rectangle", "octagon", "triangle", "polygon"] = "rectangle"
    size: Optional[list[float]] = Field(default_factory=lambda: [0.14, 0.48], max_length=2)
    vertices: Optional[list[tuple[float, float]]] = Field(None, max_length=256)
    mass_kg: float = Field(0.55, gt=0, le=1000)
    friction: float = Field(0.5, ge=0, le=5)
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @field_validator("size")
    @classmethod
    def _size_positive(cls, v):
        if v is not None and any(not (0 < s <= 100) for s in v):
            raise ValueError("sizes must be in (0, 100] m")
        return v

    def tracking_name(self) -> str:
        if self.rigid_body:
            return self.rigid_body
        if self.marker_id is not None:
            return str(self.marker_id)
        return "object"

    def as_scenario_dict(self) -> dict:
        d = {"shape": self.shape, "size": self.size if self.shape == "rectangle" else
             (self.size[0] if self.size else None),
             "mass_kg": self.mass_kg, "friction": self.friction, "pose": list(self.pose)}
        if self.vertices:
            d["vertices"] = [list(v) for v in self.vertices]
        return d


class CalibrationModel(_Strict):
    left_factor: float = Field(1.0, gt=0.2, lt=5)
    right_factor: float = Field(1.0, gt=0.2, lt=5)
    axle_m: Optional[float] = Field(None, gt=0.01, lt=1)


class MarkerMountModel(_Strict):
    """Where a robot's marker sits (``hil calibrate robots``): offset from the
    wheel axis in the robot frame, heading offset, height above the floor."""
    offset_x_m: float = Field(0.0, ge=-0.1, le=0.1)
    offset_y_m: float = Field(0.0, ge=-0.1, le=0.1)
    heading_offset_rad: float = Field(0.0, ge=-3.2, le=3.2)
    height_m: float = Field(0.05, ge=0, le=1)


class CameraFilesModel(_Strict):
    intrinsics: Optional[str] = Field(None, max_length=512)
    floor: Optional[str] = Field(None, max_length=512)


ARUCO_DICTIONARIES = tuple(f"DICT_{g}_{n}" for g in ("4X4", "5X5", "6X6", "7X7")
                           for n in (50, 100, 250, 1000)) + (
    "DICT_ARUCO_ORIGINAL", "DICT_APRILTAG_16h5", "DICT_APRILTAG_25h9", "DICT_APRILTAG_36h10",
    "DICT_APRILTAG_36h11", "DICT_ARUCO_MIP_36h12")


class MarkersModel(_Strict):
    dictionary: str = Field("DICT_4X4_100", max_length=32,
                            description="a predefined OpenCV ArUco/AprilTag dictionary by name")
    robot_side_m: float = Field(0.045, gt=0, le=0.5)
    robot_height_m: float = Field(0.05, ge=0, le=1)
    object_side_m: float = Field(0.05, gt=0, le=0.5, description="side of the object's marker")
    robot_ids: Optional[str] = Field(None, max_length=256)

    @field_validator("dictionary")
    @classmethod
    def _known_dictionary(cls, v):
        by_upper = {d.upper(): d for d in ARUCO_DICTIONARIES}
        key = v.strip().upper()
        key = key if key.startswith("DICT_") else "DICT_" + key
        if key not in by_upper:
            raise ValueError(f"unknown ArUco dictionary {v!r}; one of {', '.join(ARUCO_DICTIONARIES)}")
        return by_upper[key]


class RobotModel(_Strict):
    name: str = Field(..., pattern=NAME_PATTERN)
    rigid_body: Optional[str] = Field(None, max_length=64)
    marker_id: Optional[int] = Field(None, ge=0, le=100000)
    protocol: Literal["epuck1-text", "epuck1-binary", "epuck2", "epuck2-wifi"] = "epuck1-binary"
    port: str = Field(..., min_length=1, max_length=256,
                      description="device path (/dev/rfcomm0), pty path or socket://host:port")
    spec: Literal["epuck1", "epuck2"] = "epuck1"
    calibration: Optional[CalibrationModel] = None
    marker_mount: Optional[MarkerMountModel] = None

    @model_validator(mode="after")
    def _tracked_once(self):
        if (self.rigid_body is None) == (self.marker_id is None):
            raise ValueError("give exactly one of rigid_body or marker_id")
        return self

    def tracking_name(self) -> str:
        return self.rigid_body if self.rigid_body is not None else str(self.marker_id)


class PoseSourceModel(_Strict):
    kind: Literal["none", "udp-json", "natnet", "camera"] = "none"
    device: Optional[str] = Field(None, max_length=512,
                                  description="camera: a cv2.VideoCapture index ('0'), URL or video file")
    host: str = Field("127.0.0.1", max_length=253)
    port: int = Field(5005, ge=1, le=65535)
    server_address: Optional[str] = Field(None, max_length=253, description="NatNet: Motive's address")
    local_interface: Optional[str] = Field(
        None, max_length=253, description="NatNet: this machine's address on Motive's network "
                                          "(default 127.0.0.1 for a loopback server, else any)")
    multicast: bool = Field(False, description="NatNet: Motive's transmission type is multicast "
                                               "(default unicast)")
    multicast_address: str = Field("239.255.42.99", max_length=15, description="NatNet: multicast group")
    command_port: int = Field(1510, ge=1, le=65535, description="NatNet: Motive's command port")
    data_port: int = Field(1511, ge=1, le=65535, description="NatNet: Motive's data port (multicast)")
    keepalive_s: float = Field(1.0, ge=0.1, le=10, description="NatNet unicast: keep-alive period")
    key_file: Optional[str] = Field(None, max_length=1024,
                                    description="udp-json: file with the shared key; datagrams must be "
                                                "signed with it (HMAC-SHA256)")
    stale_after_s: float = Field(0.5, gt=0, le=10)

    @field_validator("multicast_address")
    @classmethod
    def _is_multicast(cls, v):
        try:
            ok = ipaddress.IPv4Address(v).is_multicast
        except ValueError:
            ok = False
        if not ok:
            raise ValueError(f"{v!r} is not an IPv4 multicast address (224.0.0.0/4)")
        return v


class LabConfig(_Strict):
    name: str = Field("lab", max_length=64)
    arena: ArenaModel = Field(default_factory=ArenaModel)
    objects: list[ObjectModel] = Field(default_factory=lambda: [ObjectModel()], min_length=1, max_length=8)
    robots: list[RobotModel] = Field(default_factory=list, max_length=64)
    pose_source: PoseSourceModel = Field(default_factory=PoseSourceModel)
    tick_rate_hz: float = Field(10.0, ge=1, le=50)
    mapping: Literal["sim", "epuck"] = "sim"
    camera: Optional[CameraFilesModel] = None     # written by ``hil calibrate camera|arena``
    markers: Optional[MarkersModel] = None

    @model_validator(mode="after")
    def _unique(self):
        for what, items in (("robots", self.robots), ("objects", self.objects)):
            seen = set()
            for i, r in enumerate(items):
                if r.name in seen:
                    raise ValueError(f"{what}[{i}].name {r.name!r} is used twice")
                seen.add(r.name)
        tracked: dict[str, str] = {}
        for r in list(self.robots) + [self.objects[0]]:
            tn = r.tracking_name()
            if tn in tracked:
                raise ValueError(f"tracking name {tn!r} is given to both {tracked[tn]!r} and {r.name!r}")
            tracked[tn] = r.name
        ports = [r.port for r in self.robots]
        dup = {p for p in ports if ports.count(p) > 1}
        if dup:
            raise ValueError(f"port {sorted(dup)[0]!r} is given to more than one robot")
        return self

    def robot(self, name: str) -> RobotModel:
        for r in self.robots:
            if r.name == name:
                return r
        raise KeyError(name)

    def body_map(self) -> dict[str, str]:
        """tracking name -> role (robot name, or ``object``)."""
        m = {r.tracking_name(): r.name for r in self.robots}
        m[self.objects[0].tracking_name()] = "object"
        return m


def format_validation_error(e: ValidationError, prefix: str = "") -> str:
    parts = []
    for err in e.errors():
        loc = ".".join(str(x) for x in err.get("loc", ()) if x != "__root__")
        parts.append(f"{prefix}{loc or '<root>'}: {err.get('msg')}")
    return "; ".join(parts)


def parse_lab_config(data) -> LabConfig:
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise LabConfigError(f"lab configuration must be a mapping, got {type(data).__name__}")
    try:
        return LabConfig.model_validate(data)
    except ValidationError as e:
        raise LabConfigError(format_validation_error(e)) from None


def load_lab_config(path: str | Path) -> LabConfig:
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except OSError as e:
        raise LabConfigError(f"{p}: cannot read: {e.strerror}") from None
    except yaml.YAMLError as e:
        raise LabConfigError(f"{p}: invalid YAML: {e}") from None
    try:
        return parse_lab_config(data)
    except LabConfigError as e:
        raise LabConfigError(f"{p}: {e}") from None


def is_loopback(host: str) -> bool:
    if host in ("localhost", "ip6-localhost"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
