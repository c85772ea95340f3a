"""Calibration runs as jobs: kinds (name -> callable + parameter model) run in
background threads, with progress recorded in the store, writing their
results into the server's lab configuration.

Kinds (parameters: the pydantic models below, shown in the OpenAPI document):

* ``camera``: intrinsics from ChArUco board images, either uploaded
  (``POST /calibrations/images``, named in ``images``) or captured from the
  configured camera (``pose_source.device``); sets ``camera.intrinsics``.
* ``arena``: the floor homography from the surveyed floor markers
  (``arena.floor_markers``) seen by the configured camera (or in uploaded
  images), with the configured intrinsics; sets ``camera.floor``.
* ``robots``: drives the configured robots through their links, one at a
  time with the others stopped, watched by the configured pose source, and
  writes each robot's ``calibration`` and ``marker_mount``.  Every way out
  (error, cancel, server shutdown) ends in stop on every link; an e-stop
  (:meth:`JobManager.estop`) also latches the stop on the job's own links at
  once.  The server starts it only while no hardware trial holds the robots
  (:meth:`hil.trial_manager.TrialManager.start_robot_job`).
* ``selftest``: a short job reporting progress (checks the plumbing).

Parameters never name files on the server: images are upload names (checked
against a pattern, read only from the data folder's ``uploads/images``), and
everything else comes from the lab configuration.  A failed job's message
names the problem, never the content of a file.

A job callable is ``fn(params, ctx: JobContext) -> dict``; it reports
``ctx.progress(fraction, message)`` and returns early when ``ctx.cancelled``
is set.  Other code (and tests) add kinds with :func:`register`.
"""
from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any, Callable, Optional

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictFloat, StrictInt, ValidationError

from .lab_config import NAME_PATTERN, LabConfig, format_validation_error
from .limits import BOARD_DICTIONARY
from .store import Store

IMAGE_NAME_PATTERN = r"^[A-Za-z0-9_-]{1,64}\.(png|jpg|jpeg|bmp|tif|tiff)$"
IMAGES_DIR = Path("uploads") / "images"


class JobCancelled(Exception):
    pass


class JobContext:
    def __init__(self, store: Store, job_id: int, out_dir: Path, data_dir: Path | None = None,
                 get_config: Callable[[], LabConfig] | None = None,
                 update_config: Callable[[Callable[[LabConfig], LabConfig]], LabConfig] | None = None):
        self.store, self.job_id, self.out_dir = store, job_id, out_dir
        self.data_dir = Path(data_dir) if data_dir is not None else out_dir.parent.parent
        self._get_config, self._update_config = get_config, update_config
        self.cancelled = threading.Event()
        self.kind: str | None = None
        self.robot_names: set[str] = set()   # the robots this job drives (their ports are its own)
        self._groups: list = []
        self._estopped = False
        self._glock = threading.Lock()
        self.ended = threading.Event()       # set when the job's thread has finished

    def hold_links(self, group) -> None:
        """The links this job drives robots through: an e-stop latches a stop
        on them at once (at once here, when the e-stop came first)."""
        with self._glock:
            self._groups.append(group)
            late = self._estopped
        if late:
            group.estop()

    def estop(self) -> None:
        """Cancel the job and latch a stop on every link it holds (returns at once)."""
        with self._glock:
            self._estopped = True
            self.cancelled.set()
            groups = list(self._groups)
        for g in groups:
            g.estop()

    @property
    def estopped(self) -> bool:
        return self._estopped

    def progress(self, fraction: float, message: str = "") -> None:
        self.store.update_job(self.job_id, progress=max(0.0, min(1.0, float(fraction))), message=message)

    def config(self) -> LabConfig:
        return self._get_config() if self._get_config is not None else LabConfig()

    def update_config(self, change: Callable[[LabConfig], LabConfig]) -> LabConfig:
        if self._update_config is None:
            raise RuntimeError("this server cannot change its lab configuration")
        return self._update_config(change)

    def image(self, name: str) -> Path:
        """An uploaded calibration image (only inside the data folder's uploads)."""
        root = (self.data_dir / IMAGES_DIR).resolve()
        p = (root / name).resolve()
        if root not in p.parents or not p.is_file():
            raise ValueError(f"params.images: no uploaded image {name!r} (upload it with POST /calibrations/images)")
        return p


# ------------------------------------------------------------ parameters
class _Params(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


ImageName = Annotated[str, Field(pattern=IMAGE_NAME_PATTERN, max_length=69)]
RobotName = Annotated[str, Field(pattern=NAME_PATTERN)]


class BoardParams(_Params):
    squares: str = Field("9x6", pattern=r"^[1-9][0-9]?x[1-9][0-9]?$", description="squares across x down")
    square_mm: StrictFloat = Field(30.0, gt=1, le=500)
    marker_mm: StrictFloat = Field(22.0, gt=1, le=500)
    dictionary: str = Field(BOARD_DICTIONARY, pattern=r"^DICT_[A-Z0-9_]{1,26}$")
    legacy: StrictBool = Field(False, description="board printed with OpenCV < 4.6")


class CameraParams(BoardParams):
    """``camera``: intrinsics from uploaded board images, or from views of the
    board captured by the configured camera (``pose_source.device``)."""
    images: Optional[list[ImageName]] = Field(None, min_length=1, max_length=200,
                                              description="uploaded image names (POST /calibrations/images); "
                                                          "none: capture from the configured camera")
    views: StrictInt = Field(20, ge=4, le=100, description="configured camera: board views to capture")
    max_frames: StrictInt = Field(3000, ge=10, le=100000, description="configured camera: give up after this many frames")
    min_views: StrictInt = Field(6, ge=3, le=100)


class ArenaParams(_Params):
    """``arena``: floor homography from ``arena.floor_markers`` seen by the
    configured camera (or in uploaded images), with ``camera.intrinsics``."""
    images: Optional[list[ImageName]] = Field(None, min_length=1, max_length=20,
                                              description="uploaded image names; none: the configured camera")
    frames: StrictInt = Field(3, ge=1, le=30, description="configured camera: frames to average")
    threshold_mm: StrictFloat = Field(5.0, gt=0, le=100, description="warn above this marker residual")


class RobotsParams(_Params):
    """``robots``: the robot routine on the configured robots (all, or these)."""
    robots: Optional[list[RobotName]] = Field(None, min_length=1, max_length=64,
                                              description="configured robot names (default: all)")


class SelftestParams(_Params):
    steps: StrictInt = Field(5, ge=1, le=100)
    step_s: StrictFloat = Field(0.05, ge=0, le=1)


class AnyParams(BaseModel):
    """Kinds registered by other code take any JSON object."""
    model_config = ConfigDict(extra="allow")


def _check_names(names, pattern, what):
    import re
    for n in names or []:
        if not re.match(pattern, n) or "\n" in n:
            raise ValueError(f"params.{what}: {n!r} is not a valid name")


# ------------------------------------------------------------------ kinds
JobFn = Callable[[Any, JobContext], dict]
KINDS: dict[str, JobFn] = {}
PARAMS: dict[str, type[BaseModel]] = {}


def register(kind: str, fn: JobFn, params: type[BaseModel] = AnyParams) -> None:
    KINDS[kind] = fn
    PARAMS[kind] = params


def validate_params(kind: str, params: dict) -> BaseModel:
    """The kind's parameter model (ValueError naming the field)."""
    model = PARAMS.get(kind, AnyParams)
    try:
        p = model.model_validate(params or {})
    except ValidationError as e:
        raise ValueError(format_validation_error(e, "params.")) from None
    if isinstance(p, (CameraParams, ArenaParams)):
        _check_names(p.images, IMAGE_NAME_PATTERN, "images")
    if isinstance(p, RobotsParams):
        _check_names(p.robots, NAME_PATTERN, "robots")
    return p


def _selftest(p: SelftestParams, ctx: JobContext) -> dict:
    for k in range(p.steps):
        if ctx.cancelled.is_set():
            return {"steps_done": k, "cancelled": True}
        time.sleep(p.step_s)
        ctx.progress((k + 1) / p.steps, f"step {k + 1} of {p.steps}")
    return {"steps_done": p.steps}


def _device(cfg: LabConfig):
    dev = cfg.pose_source.device
    if not dev:
        raise ValueError("pose_source.device: no configured camera (give uploaded images instead)")
    return int(dev) if dev.isdigit() else dev


def _board(p: BoardParams):
    from calibration.board import BoardSpec
    nx, ny = (int(v) for v in p.squares.split("x"))
    return BoardSpec(nx, ny, p.square_mm / 1000, p.marker_mm / 1000, p.dictionary, p.legacy)


def _read_images(ctx: JobContext, names) -> list:
    import cv2
    out = []
    for n in names:
        img = cv2.imread(str(ctx.image(n)), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise ValueError(f"params.images: {n!r} is not an image OpenCV can read")
        out.append(img)
    return out


def _camera(p: CameraParams, ctx: JobContext) -> dict:
    from calibration.camera import calibrate_views, save_result
    spec = _board(p)
    if p.images:
        from calibration.board import detect_board
        images = _read_images(ctx, p.images)
        views, rejected = [], []
        for k, (name, img) in enumerate(zip(p.images, images)):
            if ctx.cancelled.is_set():
                raise JobCancelled()
            v = detect_board(img, spec, name=name)
            (views.append(v) if v else rejected.append(name))
            ctx.progress(0.8 * (k + 1) / len(images), f"board detected in {len(views)} of {k + 1} images")
        result = calibrate_views(views, images[0].shape[:2][::-1], min_views=p.min_views, rejected_images=rejected)
    else:
        from calibration.capture import capture_views
        ctx.progress(0.05, "capturing board views from the configured camera")
        views, _, cov = capture_views(_device(ctx.config()), spec, n_views=p.views, max_frames=p.max_frames,
                                      show=False)
        if cov is None:
            raise ValueError("the configured camera delivered no frames")
        result = calibrate_views(views, cov.image_size, min_views=p.min_views)
    ctx.progress(0.9, "saving")
    files = save_result(result, ctx.out_dir / "camera.yaml", plot=False)
    path = str(files[0].resolve())
    ctx.update_config(lambda c: _with_camera(c, intrinsics=path))
    return {"summary": result.summary(), "camera.intrinsics": path}


def _with_camera(cfg: LabConfig, **files) -> LabConfig:
    from .lab_config import updated
    cam = cfg.camera.model_dump() if cfg.camera else {}
    cam.update(files)
    return updated(cfg, camera=cam)


def _arena(p: ArenaParams, ctx: JobContext) -> dict:
    from calibration.arena import calibrate_floor_images, save_floor
    from calibration.capture import grab_frames
    from calibration.lab_config import check_arena
    from .sources.camera_model import CameraIntrinsics
    cfg = ctx.config()
    problems = check_arena(cfg)
    if problems:
        raise ValueError("the arena definition is inconsistent: " + "; ".join(problems))
    if cfg.camera is None or not cfg.camera.intrinsics:
        raise ValueError("camera.intrinsics: run the camera calibration first")
    intr = CameraIntrinsics.load(cfg.checked_file("camera.intrinsics"))
    ctx.progress(0.1, "reading the floor markers")
    images = _read_images(ctx, p.images) if p.images else grab_frames(_device(cfg), p.frames)
    dictionary = cfg.marker_settings.dictionary
    result = calibrate_floor_images(images, cfg.floor_markers(), intr, dictionary, threshold_mm=p.threshold_mm)
    files = save_floor(result, ctx.out_dir / "floor.yaml", plot=False)
    path = str(files[0].resolve())
    ctx.update_config(lambda c: _with_camera(c, floor=path))
    return {"summary": result.summary(), "warnings": list(result.warnings), "camera.floor": path}


def _robots(p: RobotsParams, ctx: JobContext) -> dict:
    from calibration.lab_rig import open_config_rig
    from calibration.robots import calibrate_robots
    from .lab_config import with_robot_results
    cfg = ctx.config()
    names = p.robots or [r.name for r in cfg.robots]
    unknown = [n for n in names if n not in {r.name for r in cfg.robots}]
    if unknown:
        raise ValueError(f"params.robots: not configured: {unknown}")
    ctx.progress(0.0, "opening the robots' links and the pose source")
    rig = open_config_rig(cfg, names)

    def on_tick(done, total, robot):
        if ctx.cancelled.is_set():
            raise JobCancelled()
        if done % 5 == 0 or done == total:
            ctx.progress(done / total, f"driving {robot}")
    try:
        if getattr(rig, "group", None) is not None:
            ctx.hold_links(rig.group)       # POST /estop latches a stop on these very links
        if ctx.cancelled.is_set():
            raise JobCancelled()
        res = calibrate_robots(rig, names=names, on_tick=on_tick, checks=cfg.calibration_checks)
    finally:
        rig.close()
    section = res.config_section()            # only the robots that passed their checks
    if section:
        ctx.update_config(lambda c: with_robot_results(c, section))
    if res.failure():
        raise ValueError(res.failure())         # the job ends failed, naming robot and check
    return {"robots": {r.name: {"body": r.marker_id, **r.fit.summary()} for r in res.robots},
            "warnings": res.warnings, "driving_s": res.sim_time_s}


register("selftest", _selftest, SelftestParams)
register("camera", _camera, CameraParams)
register("arena", _arena, ArenaParams)
register("robots", _robots, RobotsParams)
DRIVES_ROBOTS = {"robots"}        # kinds that open the configured robots' links and drive them


class JobManager:
    def __init__(self, store: Store, data_dir: Path, get_config: Callable[[], LabConfig] | None = None,
                 update_config=None):
        self.store, self.data_dir = store, Path(data_dir)
        self.get_config, self.update_config = get_config, update_config
        self.contexts: dict[int, JobContext] = {}
        self.threads: dict[int, threading.Thread] = {}

    def running(self, kind: str | None = None) -> list[int]:
        return [j for j, t in list(self.threads.items()) if t.is_alive()
                and (kind is None or self._kind(j) == kind)]

    def _kind(self, j: int) -> str | None:
        """A job's kind: from its context in memory (no store read on the event
        loop), else from the store."""
        c = self.contexts.get(j)
        return c.kind if c is not None else (self.store.job(j) or {}).get("kind")

    def start(self, kind: str, params, on_end: Callable[[], None] | None = None) -> int:
        """Start a job; ``on_end()`` is called when it has ended, however it ended."""
        fn = KINDS.get(kind)
        if fn is None:
            raise KeyError(kind)
        p = params if isinstance(params, BaseModel) else validate_params(kind, params)
        stored = p.model_dump(mode="json")
        job_id = self.store.create_job(kind, stored)
        ctx = JobContext(self.store, job_id, self.data_dir / "calibrations" / str(job_id), self.data_dir,
                         self.get_config, self.update_config)
        ctx.kind = kind
        if kind in DRIVES_ROBOTS:
            ctx.robot_names = set(getattr(p, "robots", None) or [r.name for r in ctx.config().robots])
        ctx.out_dir.mkdir(parents=True, exist_ok=True)
        self.contexts[job_id] = ctx
        arg = stored if isinstance(p, AnyParams) else p

        def run():
            try:
                result = fn(arg, ctx)
                state = "cancelled" if ctx.cancelled.is_set() else "finished"
                extra = {"progress": 1.0} if state == "finished" else {}
                self.store.update_job(job_id, state=state, result=result, ended_at=time.time(), **extra)
            except JobCancelled:
                why = "E-STOP" if ctx.estopped else "cancelled"
                self.store.update_job(job_id, state="cancelled", message=f"{why} (robots stopped)",
                                      ended_at=time.time())
            except Exception as e:
                self.store.update_job(job_id, state="failed", message=_message(e), ended_at=time.time())
            finally:
                ctx.ended.set()
                if on_end is not None:
                    on_end()
        t = threading.Thread(target=run, name=f"job-{job_id}", daemon=True)
        self.threads[job_id] = t
        t.start()
        return job_id

    def cancel(self, job_id: int) -> bool:
        ctx = self.contexts.get(job_id)
        if ctx is None:
            return False
        ctx.cancelled.set()
        return True

    def estop(self) -> tuple[list[int], set[str]]:
        """E-stop: cancel every running job and latch a stop on every link a
        job drives through (at once, from any thread).  Returns the jobs hit
        and the robots they drive: those robots' ports are the jobs' own (a
        second connection would race their replies), so nobody else opens them."""
        hit, held = [], set()
        for job_id, ctx in list(self.contexts.items()):
            if ctx.ended.is_set():
                continue
            ctx.estop()
            hit.append(job_id)
            held |= ctx.robot_names
        return hit, held

    def driving(self) -> list[int]:
        """Jobs of a robot-driving kind that have not ended (no store read)."""
        return [j for j, c in list(self.contexts.items()) if c.kind in DRIVES_ROBOTS and not c.ended.is_set()]

    def driven_robots(self) -> set[str]:
        """The robots that jobs not yet ended drive (their links are the jobs' own)."""
        return set().union(*[c.robot_names for c in list(self.contexts.values()) if not c.ended.is_set()])

    def shutdown(self, timeout_s: float = 5.0) -> None:
        """Cancel every job and wait for it (a robots job stops its robots)."""
        for ctx in self.contexts.values():
            ctx.cancelled.set()
        deadline = time.monotonic() + timeout_s
        for t in self.threads.values():
            t.join(max(0.0, deadline - time.monotonic()))


def _message(e: Exception) -> str:
    """A failed job's message: the error's first line, capped (a file's
    content is never part of it: the loaders name only the file and line)."""
    text = str(e).splitlines()[0] if str(e) else ""
    return f"{type(e).__name__}: {text}"[:600]
