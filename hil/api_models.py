"""The GRF server's request and response models, in one module.

Every number of a request is finite and bounded (DESIGN.md decision 9):
JSON NaN / Infinity / 1e999 are refused (``allow_inf_nan=False``), counts are
strict integers (``true`` is not 1), sizes and coordinates have the ranges of
:mod:`hil.limits`, the same the command line takes.  Every field says what it
is (``description``): the OpenAPI document (/docs) shows it.
"""
from __future__ import annotations

from typing import Annotated, Any, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictFloat, StrictInt, field_serializer

from .limits import (ANGLE_RAD, COORD_M, MAX_ID, MAX_NAME, MAX_REALTIME_FACTOR, MAX_ROBOTS, MAX_SEED, MAX_TIME_S,
                     MAX_WAYPOINTS, MIN_REALTIME_FACTOR, SIZE_M, UPLOAD_NAME_PATTERN)

_STRICT = ConfigDict(extra="forbid", allow_inf_nan=False)
Coord = Annotated[StrictFloat, Field(ge=-COORD_M, le=COORD_M, allow_inf_nan=False)]     # m
Yaw = Annotated[StrictFloat, Field(ge=-ANGLE_RAD, le=ANGLE_RAD, allow_inf_nan=False)]    # rad
XY = tuple[Coord, Coord]
Size = Annotated[StrictFloat, Field(gt=0.0, le=SIZE_M, allow_inf_nan=False)]             # m
Name = Annotated[str, Field(min_length=1, max_length=MAX_NAME)]


# ------------------------------------------------------------------ trials
class ControllerRequest(BaseModel):
    """Overrides of the GRF controller constants (:class:`hil.grf_controller.GRFParams`)."""
    model_config = _STRICT
    sensing_radius_m: Optional[StrictFloat] = Field(None, gt=0, le=5, description="lambda: the sensing radius, m")
    horizon_s: Optional[StrictFloat] = Field(None, gt=0, le=10, description="dt of the prediction, s")
    safezone_m: Optional[StrictFloat] = Field(None, ge=0, le=2, description="the safe zone kept around "
                                                                           "neighbours and obstacles, m")
    vmax_mps: Optional[StrictFloat] = Field(None, gt=0, le=1, description="the robots' top speed, m/s")
    mass: Optional[StrictFloat] = Field(None, gt=0, le=1e9, description="the kinetic-energy mass term")
    n_proposals: Optional[StrictInt] = Field(None, ge=1, le=1000, description="Metropolis-Hastings proposals "
                                                                             "per robot and tick")
    proposal_std_mps: Optional[StrictFloat] = Field(None, gt=0, le=1, description="standard deviation of a "
                                                                                 "velocity proposal, m/s")
    keep_from: Optional[StrictFloat] = Field(None, ge=0, lt=1,
                                             description="fraction of the chain dropped (at least one sample kept)")
    temperature: Optional[StrictFloat] = Field(None, gt=0, le=1e6, description="the sampler's temperature")
    rho: Optional[StrictFloat] = Field(None, ge=0, le=1, description="weight of the goal term against the "
                                                                   "object term")
    grad_saturation: Optional[StrictFloat] = Field(None, gt=0, le=1e6, description="saturation of the "
                                                                                  "potential's gradient")
    lost_energy: Optional[StrictFloat] = Field(None, ge=0, le=1e9, description="energy of a proposal that "
                                                                              "loses the object")
    saturation: Optional[Literal["linf", "euclidean"]] = Field(None, description="how a velocity is limited to "
                                                                                "vmax: per axis or by norm")
    push_rule: Optional[Literal["occlusion", "towards-goal", "towards-goal-contact"]] = Field(
        None, description="when a robot pushes rather than circles")
    push_goal_margin_m: Optional[StrictFloat] = Field(None, ge=0, le=10, description="towards-goal rules: "
                                                                                    "margin, m")
    profile: Optional[Literal["paper-sim", "paper-real"]] = Field(
        None, description="controller profile: paper-sim (the authors' simulation code) or paper-real (their "
                          "real-robot node); brings that profile's constants, which the other fields override "
                          "(default: the lab's controller.profile, else the scenario's)")

    def overrides(self) -> dict:
        return self.model_dump(exclude_none=True)


class ObjectRequest(BaseModel):
    """The pushed object of a trial (fallback; hardware takes the lab's)."""
    model_config = _STRICT
    shape: Literal["rectangle", "octagon", "triangle", "polygon"] = Field("rectangle", description="outline")
    size: Optional[list[Size]] = Field(None, min_length=1, max_length=2,
                                       description="rectangle: [width, height] m; octagon / triangle: [side] m")
    vertices: Optional[list[XY]] = Field(None, min_length=3, max_length=256,
                                         description="polygon: the outline's vertices in the object's frame, m")
    mass_kg: StrictFloat = Field(0.55, gt=0, le=1000, description="mass, kg")
    friction: StrictFloat = Field(0.5, ge=0, le=5, description="ground friction coefficient")
    pose: tuple[Coord, Coord, Yaw] = Field((0.0, 0.0, 0.0), description="start pose (x m, y m, yaw rad)")


class TrialRequest(BaseModel):
    """A trial to create.  Fallback: a named scenario (default ``real-robot``)
    with optional overrides; hardware: the lab's arena, object and robots with
    the goal / waypoints of the request (else the lab's, else ``scenario``'s)
    and the controller of the request (or of ``scenario``);
    replay: the poses of ``replay_of`` (a trial id) or ``recording`` (an upload)."""
    model_config = _STRICT
    mode: Literal["hardware", "fallback", "replay"] = Field(
        "fallback", description="hardware (the lab's robots and pose source), fallback (the pymunk plant) or "
                                "replay (recorded poses)")
    scenario: Optional[str] = Field(None, max_length=MAX_NAME, description="a named scenario (GET /scenarios); "
                                                                           "default real-robot")
    object: Optional[ObjectRequest] = Field(None, description="fallback: the object (default: the scenario's)")
    goal: Optional[XY] = Field(None, description="the goal (x, y), m (default: the lab's, else the scenario's)")
    waypoints: Optional[list[XY]] = Field(None, min_length=1, max_length=MAX_WAYPOINTS,
                                          description="goals in turn (x, y), m; replaces goal")
    robots: Optional[StrictInt] = Field(None, ge=1, le=MAX_ROBOTS, description="fallback: number of robots")
    robot_names: Optional[list[Name]] = Field(None, min_length=1, max_length=MAX_NAME,
                                              description="hardware: configured robots to use (default all)")
    controller: ControllerRequest = Field(default_factory=ControllerRequest,
                                          description="overrides of the controller's constants")
    seed: StrictInt = Field(0, ge=0, le=MAX_SEED, description="seeds the robots' placement and the controller")
    max_time_s: Optional[StrictFloat] = Field(None, gt=0, le=MAX_TIME_S,
                                              description="time limit, s (default: the scenario's)")
    realtime_factor: Optional[StrictFloat] = Field(None, ge=MIN_REALTIME_FACTOR, le=MAX_REALTIME_FACTOR,
                                                   description="fallback/replay: pace to wall time x factor "
                                                               "(None: as fast as possible)")
    link: Literal["direct", "loopback"] = Field(
        "loopback", description="fallback: wheel commands straight into the plant (direct) or as e-puck bytes "
                                "to virtual robots (loopback)")
    replay_of: Optional[StrictInt] = Field(None, ge=1, le=MAX_ID, description="replay: the trial whose poses "
                                                                              "to replay")
    recording: Optional[str] = Field(None, pattern=UPLOAD_NAME_PATTERN,
                                     description="replay: an uploaded recording (POST /recordings)")
    body_map: Optional[dict[Annotated[str, Field(min_length=1, max_length=MAX_NAME)],
                            Annotated[str, Field(pattern=r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,31}$")]]] = Field(
        None, min_length=1, max_length=65,
        description="replay: recorded rigid body (or bone) name -> robot name / 'object', as `hil replay --map`")
    record_rrd: StrictBool = Field(True, description="write the trial's rerun recording (trial.rrd)")
    live_rerun: Optional[StrictBool] = Field(None, description="serve the rerun recording live on 127.0.0.1 "
                                             "while the trial runs (default: hardware trials and paced ones)")
    start: StrictBool = Field(False, description="start the trial at once")

    @field_serializer("controller")
    def _controller_overrides(self, c: ControllerRequest) -> dict:
        return c.overrides()          # the record keeps only what was set


class GoalRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    goal: XY = Field(..., description="the new goal (x, y), m, inside the arena")


class FailRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    robot: StrictInt = Field(..., ge=0, le=1000, description="robot index in the trial")


# ------------------------------------------------------------ calibrations
class JobRequest(BaseModel):
    kind: str = Field(..., max_length=64, description="camera, arena, robots, selftest (GET /calibrations/kinds)")
    params: dict[str, Any] = Field(default_factory=dict, max_length=64,
                                   description="the kind's parameters: CameraParams, ArenaParams, RobotsParams "
                                               "(also POST /calibrations/{camera,arena,robots})")


# --------------------------------------------------------------- responses
class Created(BaseModel):
    id: int = Field(..., description="the new trial's or calibration run's id")


class Ok(BaseModel):
    ok: bool = Field(True, description="whether it was done")
    detail: Optional[str] = Field(None, description="why not, when not")


class EstopResult(BaseModel):
    trials: list[int] = Field(..., description="trials e-stopped")
    calibrations: list[int] = Field(default_factory=list, description="calibration jobs cancelled "
                                                                         "(their links latched a stop)")
    configured_robots_stop_sent: bool = Field(..., description="a stop went to the configured robots "
                                                               "outside any trial")
    handled_in_ms: float = Field(..., description="how long the server took to answer")


class ValidateResult(BaseModel):
    valid: bool = Field(..., description="whether the lab configuration is valid")
    errors: Optional[str] = Field(None, description="what is wrong with it")
