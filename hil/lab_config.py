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
from typing import Annotated, Literal, Optional

import yaml
from pydantic import (BaseModel, ConfigDict, Field, PrivateAttr, StrictBool, StrictFloat, StrictInt, ValidationError,
                      ValidationInfo, field_validator, model_validator)

from . import device_policy
from .atomic_file import write_text_atomic
from .limits import COORD_M, MARKER_DICTIONARY, SIZE_M, TICK_RATE_HZ

NAME_PATTERN = r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,31}$"


class LabConfigError(ValueError):
    """A lab configuration that cannot be used; the message names the field."""


class _Strict(BaseModel):
    # every float finite (NaN / inf refused), unknown keys refused; numbers and
    # booleans are Strict* types: ``false`` is not 0, ``"1"`` is not 1, 1.0 is
    # not an int (an int is a fine float, so YAML ``width_m: 2`` loads)
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


StrictModel = _Strict      # the base of every settings model validated as the lab file is (the twin's world)


LabXY = tuple[Annotated[StrictFloat, Field(ge=-COORD_M, le=COORD_M)], Annotated[StrictFloat, Field(ge=-COORD_M, le=COORD_M)]]
ANGLE = Annotated[StrictFloat, Field(ge=-100.0, le=100.0)]     # radians, any winding but bounded
POSE = tuple[Annotated[StrictFloat, Field(ge=-COORD_M, le=COORD_M)], Annotated[StrictFloat, Field(ge=-COORD_M, le=COORD_M)], ANGLE]
FILE_NAME = Field(None, min_length=1, max_length=512)


class FloorMarkerModel(_Strict):
    """A fixed marker at a surveyed arena position (written by ``hil calibrate arena``)."""
    id: StrictInt = Field(..., ge=0, le=100000)
    x: StrictFloat = Field(..., ge=-COORD_M, le=COORD_M)
    y: StrictFloat = Field(..., ge=-COORD_M, le=COORD_M)
    yaw: StrictFloat = Field(1.5707963267948966, ge=-100, le=100)
    side_m: StrictFloat = Field(0.08, gt=0, le=1)
    height_m: StrictFloat = Field(0.0, ge=0, le=3)

    def marker(self):
        """This marker as the tracker's :class:`~hil.sources.camera_model.FloorMarker`."""
        from .sources.camera_model import FloorMarker
        return FloorMarker(self.id, self.x, self.y, self.yaw, self.side_m, self.height_m)


class ArenaModel(_Strict):
    width_m: StrictFloat = Field(2.0, gt=0, le=COORD_M)
    height_m: StrictFloat = Field(2.0, gt=0, le=COORD_M)
    obstacles: list[Annotated[list[LabXY], Field(min_length=3, max_length=256)]] = Field(
        default_factory=list, max_length=64)
    goal: Optional[LabXY] = None
    waypoints: Optional[list[LabXY]] = Field(None, min_length=1, max_length=64)
    floor_markers: list[FloorMarkerModel] = Field(default_factory=list, max_length=64)


class ObjectModel(_Strict):
    name: str = Field("object", pattern=NAME_PATTERN)
    rigid_body: Optional[str] = Field(None, max_length=64, description="tracking name of the object")
    marker_id: Optional[StrictInt] = Field(None, ge=0, le=100000)
    shape: Literal["rectangle", "octagon", "triangle", "polygon"] = "rectangle"
    size: Optional[list[StrictFloat]] = Field(default_factory=lambda: [0.14, 0.48], min_length=1, max_length=2)
    vertices: Optional[list[LabXY]] = Field(None, min_length=3, max_length=256)
    mass_kg: StrictFloat = Field(0.55, gt=0, le=1000)
    friction: StrictFloat = Field(0.5, ge=0, le=5)
    pose: POSE = (0.0, 0.0, 0.0)

    @field_validator("size")
    @classmethod
    def _size_positive(cls, v):
        if v is not None and any(not (0 < s <= SIZE_M) for s in v):
            raise ValueError(f"sizes must be in (0, {SIZE_M:g}] m")
        return v

    def tracking_name(self) -> str:
        if self.rigid_body:
            return self.rigid_body
        if self.marker_id is not None:
            return str(self.marker_id)
        return "object"


class CalibrationModel(_Strict):
    """Wheel constants (``hil calibrate robots``): actual m/s per nominal m/s of
    each wheel, and the effective axle length; the fit figures of that run."""
    left_factor: StrictFloat = Field(1.0, gt=0.2, lt=5)
    right_factor: StrictFloat = Field(1.0, gt=0.2, lt=5)
    axle_m: Optional[StrictFloat] = Field(None, gt=0.01, lt=1)
    fit_rms_position_mm: Optional[StrictFloat] = Field(None, ge=0, le=1000)
    fit_rms_heading_deg: Optional[StrictFloat] = Field(None, ge=0, le=360)

    def wheels(self):
        """These constants as the wheel mapping's :class:`~hil.wheel_mapping.WheelCalibration`."""
        from .wheel_mapping import WheelCalibration
        return WheelCalibration(self.left_factor, self.right_factor, self.axle_m)


class CalibrationChecksModel(_Strict):
    """What a robot calibration result must meet to be written (``hil calibrate
    robots``, ``POST /calibrations/robots``); a result outside is refused."""
    wheel_factor_min: StrictFloat = Field(0.8, ge=0.3, le=1.0, description="lowest wheel factor accepted")
    wheel_factor_max: StrictFloat = Field(1.25, ge=1.0, le=3.0, description="highest wheel factor accepted")
    axle_tolerance: StrictFloat = Field(0.10, gt=0, le=0.5, description="axle at most this fraction off the spec's")
    max_fit_rms_mm: StrictFloat = Field(6.0, gt=0, le=100, description="fit residual (RMS position) at most")


class MarkerMountModel(_Strict):
    """Where a robot's marker sits (``hil calibrate robots``): offset from the
    wheel axis in the robot frame, heading offset, height above the floor."""
    offset_x_m: StrictFloat = Field(0.0, ge=-0.1, le=0.1)
    offset_y_m: StrictFloat = Field(0.0, ge=-0.1, le=0.1)
    heading_offset_rad: StrictFloat = Field(0.0, ge=-3.2, le=3.2)
    height_m: StrictFloat = Field(0.05, ge=0, le=1)

    def mount(self):
        """This mount as the tracker's :class:`~hil.sources.camera_model.MarkerMount`."""
        from .sources.camera_model import MarkerMount
        return MarkerMount(self.offset_x_m, self.offset_y_m, self.heading_offset_rad, self.height_m)


class CameraFilesModel(_Strict):
    """Files written by ``hil calibrate camera`` (intrinsics) and ``hil calibrate
    arena`` (floor homography); the calibration commands write absolute paths."""
    intrinsics: Optional[str] = FILE_NAME
    floor: Optional[str] = FILE_NAME


ARUCO_DICTIONARIES = tuple(f"DICT_{g}_{n}" for g in ("4X4", "5X5", "6X6", "7X7")
                           for n in (50, 100, 250, 1000)) + (
    "DICT_ARUCO_ORIGINAL", "DICT_APRILTAG_16h5", "DICT_APRILTAG_25h9", "DICT_APRILTAG_36h10",
    "DICT_APRILTAG_36h11", "DICT_ARUCO_MIP_36h12")


class MarkersModel(_Strict):
    dictionary: str = Field(MARKER_DICTIONARY, max_length=32,
                            description="a predefined OpenCV ArUco/AprilTag dictionary by name")
    robot_side_m: StrictFloat = Field(0.045, gt=0, le=0.5)
    robot_height_m: StrictFloat = Field(0.05, ge=0, le=1)
    object_side_m: StrictFloat = Field(0.05, gt=0, le=0.5, description="side of the object's marker")
    robot_ids: Optional[str] = Field(None, max_length=256, pattern=r"^[0-9, -]*$",
                                     description="robot marker ids in use, e.g. '10-14' (camera calibration)")

    @field_validator("dictionary")
    @classmethod
    def _known_dictionary(cls, v):
        by_upper = {d.upper(): d for d in ARUCO_DICTIONARIES}
        key = v.strip().upper()
        key = key if key.startswith("DICT_") else "DICT_" + key
        if key not in by_upper:
            raise ValueError(f"unknown ArUco dictionary {v!r}; one of {', '.join(ARUCO_DICTIONARIES)}")
        return by_upper[key]


class LinkTimingModel(_Strict):
    """A robot's link timing; a field left out takes its protocol's default
    (hil.epuck_link.LINK_DEFAULTS, where the reasoning is written down)."""

    timeout_s: Optional[StrictFloat] = Field(None, ge=0.02, le=10.0,
                                       description="request/reply: no reply this long = lost; "
                                                   "WiFi: no sensor packet this long = lost")
    confirm_timeout_s: Optional[StrictFloat] = Field(None, ge=0.02, le=10.0,
                                               description="WiFi: re-send a command the sensor stream "
                                                           "has not shown applied within this")
    keepalive_s: Optional[StrictFloat] = Field(None, ge=0.05, le=10.0,
                                         description="poll a robot that got no command for this long")

    def link_options(self) -> dict:
        return {k: v for k, v in self.model_dump().items() if v is not None}


class RobotModel(_Strict):
    name: str = Field(..., pattern=NAME_PATTERN)
    rigid_body: Optional[str] = Field(None, max_length=64)
    marker_id: Optional[StrictInt] = Field(None, ge=0, le=100000)
    protocol: Literal["epuck1-text", "epuck1-binary", "epuck2", "epuck2-wifi"] = "epuck1-binary"
    port: str = Field(..., min_length=1, max_length=256,
                      description="device path (/dev/rfcomm0), pty path, socket://host:port or rfc2217://host:port "
                                  "(checked: hil.device_policy; hosts beyond loopback in allow.hosts)")
    spec: Literal["epuck1", "epuck2"] = "epuck1"
    calibration: Optional[CalibrationModel] = None
    marker_mount: Optional[MarkerMountModel] = None
    link: Optional[LinkTimingModel] = None
    battery_min_v: Optional[StrictFloat] = Field(
        None, ge=2.5, le=5.0, description="campaigns pause when this robot's battery reads below this (V); "
                                           "default: the firmware's low level (hil.live_health)")

    def link_options(self) -> dict:
        """Options for hil.epuck_link.open_link (per-protocol defaults fill the rest)."""
        return self.link.link_options() if self.link is not None else {}

    @model_validator(mode="after")
    def _tracked_once(self):
        if (self.rigid_body is None) == (self.marker_id is None):
            raise ValueError("give exactly one of rigid_body or marker_id")
        return self

    @model_validator(mode="after")
    def _spec_within_protocol(self):
        # the wheel mapping clamps to the spec's limit, the link refuses above
        # the protocol's: a spec faster than its protocol would fail a trial at
        # its first saturated turn (README "Safety")
        from .link_dialects import MAX_STEPS_PER_S
        from .model import EPUCK1, EPUCK2
        spec_max = {"epuck1": EPUCK1, "epuck2": EPUCK2}[self.spec].max_steps_per_s
        if spec_max > MAX_STEPS_PER_S[self.protocol]:
            raise ValueError(f"robot {self.name!r}: spec {self.spec} drives up to {spec_max} steps/s but "
                             f"protocol {self.protocol} accepts at most {MAX_STEPS_PER_S[self.protocol]}: "
                             "give spec epuck1 (or an epuck2 protocol)")
        return self

    def tracking_name(self) -> str:
        return self.rigid_body if self.rigid_body is not None else str(self.marker_id)


class FloorTransformModel(_Strict):
    """Motion capture -> arena floor (see :class:`hil.sources.motive_csv.FloorTransform`):
    Y-up (Motive's default) or Z-up, then scale, rotation and offset."""
    up_axis: Literal["Y", "Z"] = "Y"
    offset_x_m: StrictFloat = Field(0.0, ge=-COORD_M, le=COORD_M, allow_inf_nan=False)
    offset_y_m: StrictFloat = Field(0.0, ge=-COORD_M, le=COORD_M, allow_inf_nan=False)
    rotation_rad: StrictFloat = Field(0.0, ge=-7, le=7, allow_inf_nan=False)
    scale: StrictFloat = Field(1.0, gt=0, le=1000, allow_inf_nan=False)


class PoseSourceModel(_Strict):
    kind: Literal["none", "udp-json", "natnet", "camera"] = "none"
    device: Optional[str] = Field(None, max_length=512,
                                  description="camera: a cv2.VideoCapture index ('0'), URL or video file")
    host: str = Field("127.0.0.1", max_length=253)
    port: StrictInt = Field(5005, ge=1, le=65535)
    server_address: Optional[str] = Field(None, max_length=253, description="NatNet: Motive's address")
    local_interface: Optional[str] = Field(
        None, max_length=253, description="NatNet: this machine's address on Motive's network "
                                          "(default 127.0.0.1 for a loopback server, else any)")
    multicast: StrictBool = Field(False, description="NatNet: Motive's transmission type is multicast "
                                               "(default unicast)")
    multicast_address: str = Field("239.255.42.99", max_length=15, description="NatNet: multicast group")
    command_port: StrictInt = Field(1510, ge=1, le=65535, description="NatNet: Motive's command port")
    data_port: StrictInt = Field(1511, ge=1, le=65535, description="NatNet: Motive's data port (multicast)")
    keepalive_s: StrictFloat = Field(1.0, ge=0.1, le=10, description="NatNet unicast: keep-alive period")
    key_file: Optional[str] = Field(None, max_length=1024,
                                    description="udp-json: file with the shared key; datagrams must be "
                                                "signed with it (HMAC-SHA256)")
    stale_after_s: StrictFloat = Field(0.5, gt=0, le=10)
    floor_transform: Optional[FloorTransformModel] = Field(
        None, description="mocap (NatNet, Motive CSV replay): Motive frame -> arena floor")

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


class TwinModel(_Strict):
    """The lab twin (:mod:`sim_fallback.lab_sim`) behind this configuration:
    before every hardware trial the server asks it to put robots and object
    back at their start poses (``POST reset_url``, loopback only)."""
    reset_url: str = Field(..., max_length=256, description="http://127.0.0.1:PORT/reset")
    reset_before_trial: StrictBool = True
    reset_timeout_s: StrictFloat = Field(2.0, gt=0, le=30)

    @field_validator("reset_url")
    @classmethod
    def _loopback(cls, v):
        from urllib.parse import urlsplit
        try:
            u = urlsplit(v)
            host, port = u.hostname, u.port
        except ValueError:
            raise ValueError("not a URL") from None
        if u.scheme != "http" or not host or not is_loopback(host) or port is None:
            raise ValueError("must be http://<loopback address>:<port>/... (the twin runs on this PC)")
        return v


class PlantModel(_Strict):
    """Plant constants of this lab's fallback (``hil sim2real --fit --config`` writes them):
    fallback trials of the lab use them instead of the defaults."""
    traction_force_n: Optional[StrictFloat] = Field(None, gt=0, le=10, description="most a robot's wheels push (N)")
    object_friction: Optional[StrictFloat] = Field(None, gt=0, le=2, description="object ground friction mu")
    robot_object_friction: Optional[StrictFloat] = Field(None, ge=0, le=2,
                                                   description="contact friction robot-object")

    def constants(self) -> dict:
        return {k: v for k, v in self.model_dump().items() if v is not None}


class ControllerDefaultsModel(_Strict):
    """Controller defaults of this lab's trials; a trial request's controller
    section overrides them."""
    profile: Optional[Literal["paper-sim", "paper-real"]] = Field(
        None, description="controller profile of every trial of this lab (None: the scenario's): "
                          "paper-sim (the authors' simulation code) or paper-real (their real-robot node)")


class AllowModel(_Strict):
    """What the lab's robot ports and hosts may be beyond the defaults
    (:mod:`hil.device_policy`): device path patterns and hosts."""
    port_patterns: list[str] = Field(default_factory=list, max_length=32,
                                     description="extra robot port globs, absolute under /dev/ (e.g. /dev/ttyBT*)")
    hosts: list[str] = Field(default_factory=list, max_length=64,
                             description="hosts beyond loopback: addresses, networks (10.0.0.0/24) or names "
                                         "(robot socket:// and rfc2217:// URLs, NatNet server, udp-json senders)")

    @field_validator("port_patterns")
    @classmethod
    def _patterns(cls, v):
        return [device_policy.check_port_pattern(p) for p in v]

    @field_validator("hosts")
    @classmethod
    def _hosts(cls, v):
        return [device_policy.check_host_entry(h) for h in v]


class LabConfig(_Strict):
    name: str = Field("lab", max_length=64)
    arena: ArenaModel = Field(default_factory=ArenaModel)
    # one object: every trial pushes one (a second entry would be ignored; refused instead)
    objects: list[ObjectModel] = Field(default_factory=lambda: [ObjectModel()])
    robots: list[RobotModel] = Field(default_factory=list, max_length=64)
    pose_source: PoseSourceModel = Field(default_factory=PoseSourceModel)
    tick_rate_hz: StrictFloat = Field(TICK_RATE_HZ, ge=1, le=50)
    mapping: Literal["sim", "epuck"] = "sim"
    controller: ControllerDefaultsModel = Field(default_factory=ControllerDefaultsModel)
    camera: Optional[CameraFilesModel] = None     # written by ``hil calibrate camera|arena``
    markers: Optional[MarkersModel] = None
    twin: Optional[TwinModel] = None              # written by ``python -m sim_fallback.lab_sim --write-lab``
    plant: Optional[PlantModel] = None            # written by ``hil sim2real --fit --config``
    allow: Optional[AllowModel] = None            # robot ports and hosts beyond the defaults
    calibration_checks: CalibrationChecksModel = Field(default_factory=CalibrationChecksModel)
    # the folders files named here must lie in (the lab file's, the data folder); None: not known
    _folders: Optional[tuple[Path, ...]] = PrivateAttr(None)

    @field_validator("objects", mode="before")
    @classmethod
    def _one_object(cls, v):
        if isinstance(v, (list, tuple)) and len(v) != 1:
            raise ValueError(f"a lab has exactly one object (every trial pushes one); got {len(v)}: "
                             "keep the one the trials push")
        return v

    @model_validator(mode="after")
    def _devices_allowed(self, info: ValidationInfo):
        """Robot ports, hosts and files against :mod:`hil.device_policy`."""
        pats, hosts = (self.allow.port_patterns, self.allow.hosts) if self.allow else ((), ())
        for i, r in enumerate(self.robots):
            device_policy.check_port(r.port, pats, hosts, f"robots[{i}].port")
        ps = self.pose_source
        device_policy.check_bind_host(ps.host, hosts, "pose_source.host")
        if ps.server_address is not None:
            device_policy.check_host(ps.server_address, hosts, "pose_source.server_address")
        if ps.local_interface is not None:
            device_policy.check_bind_host(ps.local_interface, hosts, "pose_source.local_interface")
        if ps.device and "://" in ps.device:
            from urllib.parse import urlsplit
            try:
                host = urlsplit(ps.device).hostname
            except ValueError:
                host = None
            device_policy.check_host(host or "", hosts, "pose_source.device: host")
        folders = (info.context or {}).get("folders") if info is not None else None
        if folders is not None:
            self._folders = tuple(Path(f) for f in folders if f is not None)
            for what, value in self._named_files():
                device_policy.check_file(value, self._folders, what)
        device_policy.allow(pats, hosts)
        return self

    def _named_files(self):
        if self.pose_source.key_file:
            yield "pose_source.key_file", self.pose_source.key_file
        if self.camera is not None:
            for k in ("intrinsics", "floor"):
                if getattr(self.camera, k):
                    yield f"camera.{k}", getattr(self.camera, k)

    def checked_file(self, what: str) -> str:
        """The file a field names (``pose_source.key_file``, ``camera.intrinsics``,
        ``camera.floor``), checked again against the lab's folders right before it
        is read (symlinks resolved); its path as given when the folders are not known."""
        value = dict(self._named_files()).get(what)
        if value is None:
            raise LabConfigError(f"{what}: not set")
        if self._folders is None:
            return value
        try:
            return str(device_policy.check_file(value, self._folders, what))
        except device_policy.PolicyError as e:
            raise LabConfigError(str(e)) from None

    @model_validator(mode="after")
    def _unique(self):
        for what, items in (("robots", self.robots), ("objects", self.objects)):
            seen = set()
            for i, r in enumerate(items):
                if r.name in seen:
                    raise ValueError(f"{what}[{i}].name {r.name!r} is used twice")
                seen.add(r.name)
        tracked: dict[str, str] = {}
        for r in list(self.robots) + [self.object]:
            tn = r.tracking_name()
            if tn in tracked:
                raise ValueError(f"tracking name {tn!r} is given to both {tracked[tn]!r} and {r.name!r}")
            tracked[tn] = r.name
        specs = {r.spec for r in self.robots}
        if len(specs) > 1:       # trials and the calibration drive every robot with one spec (the first's)
            odd = next(r for r in self.robots if r.spec != self.robots[0].spec)
            raise ValueError(f"robots: {odd.name!r} has spec {odd.spec} but {self.robots[0].name!r} has "
                             f"{self.robots[0].spec}: every robot of a lab drives with one spec")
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
        m[self.object.tracking_name()] = "object"
        return m

    # ---- the lab model's conversions: every consumer reads these, none re-derives them
    @property
    def object(self) -> ObjectModel:
        """The lab's object (a lab has exactly one)."""
        return self.objects[0]

    @property
    def marker_settings(self) -> MarkersModel:
        """The ``markers`` section, its defaults when the file has none (dictionary
        :data:`hil.limits.MARKER_DICTIONARY`, robot / object marker sizes)."""
        return self.markers if self.markers is not None else MarkersModel()

    def wheel_calibrations(self, names) -> list:
        """Per robot, in ``names`` order, its :class:`~hil.wheel_mapping.WheelCalibration`
        for the trial runner: the neutral one for a robot with no ``calibration``
        (the same wheel speeds as no calibration at all).  A name the lab does not
        have is a LabConfigError naming it (never silently uncalibrated)."""
        from .wheel_mapping import WheelCalibration
        out = []
        for n in names:
            try:
                c = self.robot(n).calibration
            except KeyError:
                raise LabConfigError(f"robots: no robot {n!r} in the lab (configured: "
                                     f"{', '.join(r.name for r in self.robots) or 'none'})") from None
            out.append(c.wheels() if c is not None else WheelCalibration())
        return out

    def marker_mounts(self) -> dict:
        """Robot name -> calibrated :class:`~hil.sources.camera_model.MarkerMount`
        (robots with a ``marker_mount`` only)."""
        return {r.name: r.marker_mount.mount() for r in self.robots if r.marker_mount is not None}

    def floor_markers(self) -> list:
        """The surveyed floor markers as :class:`~hil.sources.camera_model.FloorMarker`."""
        return [fm.marker() for fm in self.arena.floor_markers]


def format_validation_error(e: ValidationError, prefix: str = "") -> str:
    parts = []
    for err in e.errors():
        loc = ".".join(str(x) for x in err.get("loc", ()) if x != "__root__")
        msg = str(err.get("msg"))
        if not loc and isinstance((err.get("ctx") or {}).get("error"), device_policy.PolicyError):
            parts.append(f"{prefix}{msg.removeprefix('Value error, ')}")   # names its own field
            continue
        parts.append(f"{prefix}{loc or '<root>'}: {msg}")
    return "; ".join(parts)


def old_layout_problem(data) -> str | None:
    """What marks ``data`` as the old calibration layout (None: it is not)."""
    if not isinstance(data, dict):
        return None
    if isinstance(data.get("robots"), dict):
        return "robots is a mapping name -> entry"
    if isinstance(data.get("arena"), dict) and "object" in data["arena"]:
        return "the object is under arena.object"
    return None


CONVERT_HINT = "convert it with `python -m hil.lab_convert convert FILE` (keeps a .bak copy)"


def lab_folders(config_path: str | Path | None, data_dir: str | Path | None) -> tuple[Path, ...]:
    """The folders a lab's files may lie in: the lab file's and the data folder."""
    return tuple(Path(p) for p in ((Path(config_path).parent if config_path else None), data_dir) if p is not None)


def parse_lab_config(data, folders=None) -> LabConfig:
    """A validated lab configuration; ``folders``: where the files it names must
    lie (:func:`lab_folders`; None: not checked, no lab context)."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise LabConfigError(f"lab configuration must be a mapping, got {type(data).__name__}")
    old = old_layout_problem(data)
    if old:
        raise LabConfigError(f"old calibration layout ({old}); {CONVERT_HINT}")
    try:
        return LabConfig.model_validate(data, context={"folders": folders})
    except ValidationError as e:
        raise LabConfigError(format_validation_error(e)) from None


MAX_FILE_BYTES = 4 << 20


def _read_yaml(p: Path):
    try:
        if p.stat().st_size > MAX_FILE_BYTES:
            raise LabConfigError(f"{p}: over {MAX_FILE_BYTES} bytes; not a lab configuration")
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise LabConfigError(f"{p}: cannot read: {e.strerror}") from None
    except UnicodeDecodeError:
        raise LabConfigError(f"{p}: not a text (UTF-8) file") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise LabConfigError(f"{p}: invalid YAML{where}") from None


def load_lab_config(path: str | Path, data_dir: str | Path | None = None) -> LabConfig:
    """The lab file at ``path``; the files it names must lie in its folder (or ``data_dir``)."""
    p = Path(path)
    data = _read_yaml(p)
    try:
        return parse_lab_config(data, lab_folders(p, data_dir))
    except LabConfigError as e:
        raise LabConfigError(f"{p}: {str(e).replace('FILE', str(p))}") from None


def lab_config_dict(cfg: LabConfig) -> dict:
    """The YAML form of a configuration: defaults included, ``None`` left out."""
    return cfg.model_dump(mode="json", exclude_none=True)


def save_lab_config(cfg: LabConfig, path: str | Path) -> Path:
    """Write ``cfg`` to ``path`` atomically (:func:`hil.atomic_file.write_text_atomic`:
    a crash leaves the old file or the new one, never half of one), keeping the
    old file as ``PATH.bak`` first; never writes what would not load."""
    LabConfig.model_validate(cfg.model_dump(), context={"folders": cfg._folders})
    return write_text_atomic(path, yaml.safe_dump(lab_config_dict(cfg), sort_keys=False))


def updated(cfg: LabConfig, **sections) -> LabConfig:
    """``cfg`` with top-level sections replaced (validated; LabConfigError naming the field)."""
    data = cfg.model_dump()
    data.update({k: (v.model_dump() if isinstance(v, BaseModel) else v) for k, v in sections.items()})
    return parse_lab_config(data, cfg._folders)


def with_robot_results(cfg: LabConfig, results: dict[str, dict]) -> LabConfig:
    """``cfg`` with per-robot calibration results merged into its robots (by
    name): ``calibration`` (wheel constants, fit figures), ``marker_mount`` and,
    for a marker-tracked robot, ``marker_id``.  Every other field is kept; a
    result for a robot the configuration does not have is a LabConfigError."""
    robots = [r.model_dump() for r in cfg.robots]
    by_name = {r["name"]: r for r in robots}
    for name, res in results.items():
        r = by_name.get(name)
        if r is None:
            raise LabConfigError(f"robots: no robot {name!r} in the configuration "
                                 f"(configured: {', '.join(sorted(by_name)) or 'none'})")
        for key in ("calibration", "marker_mount"):
            if key in res:
                r[key] = dict(res[key])
        if res.get("marker_id") is not None:
            r["marker_id"], r["rigid_body"] = int(res["marker_id"]), None
    return updated(cfg, robots=robots)


def without_calibration(cfg: LabConfig) -> LabConfig:
    """The same lab with every robot's calibration results removed."""
    return updated(cfg, robots=[{**r.model_dump(), "calibration": None, "marker_mount": None}
                                for r in cfg.robots])


def is_loopback(host: str) -> bool:
    if host in ("localhost", "ip6-localhost"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
