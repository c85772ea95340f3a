"""The GRF server: a FastAPI app over the trial manager (HTTP only, no control
logic of its own).  ``hil serve`` runs it with uvicorn; see README "Server".

Security: binds 127.0.0.1 by default; Host allow-list, Origin checks, body
limits and the access log are in ``server_guard``, connection timeouts and
the connection cap in ``server_conn``, the one-server-per-folder lock in
``server_lock``.  A token (``HIL_TOKEN`` or the file
named by ``HIL_TOKEN_FILE`` / ``--token-file``; never logged) is required on
every endpoint that moves robots or changes configuration whenever the
server listens beyond loopback, or always with ``--require-token``.  Stop and
e-stop never need it (they only make robots safer).  Sent as
``Authorization: Bearer <token>`` or ``X-HIL-Token``.
"""
from __future__ import annotations

import asyncio
import json
import os
import re
import sys
import threading
from contextlib import asynccontextmanager, nullcontext
from pathlib import Path
from typing import Any, Optional

from fastapi import Body, Depends, FastAPI, HTTPException, Path as PathParam, Query, Request, WebSocket
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field, StrictInt
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.websockets import WebSocketDisconnect

from .cli_args import in_file, number
from .calibration_jobs import (DRIVES_ROBOTS, IMAGE_NAME_PATTERN, IMAGES_DIR, KINDS, ArenaParams, CameraParams,
                               JobManager, RobotsParams, validate_params)
from .device_lock import DeviceLockError, DeviceLocks, lab_devices
from .lab_config import LabConfig, LabConfigError, is_loopback, lab_folders, parse_lab_config, save_lab_config
from .live_health import HealthCadence
from .server_guard import AccessLog, GuardMiddleware, HostPolicy, presented_token, token_ok, ws_subprotocol
from .server_openapi import allowed_methods, install_openapi
from .store import Store, StoreError, describe_storage_error
from .trial_manager import XY, Hub, ManagerError, TrialManager, TrialRequest, _jsonable, displayed_state

MAX_BODY_BYTES = 1 << 20           # JSON bodies
MAX_UPLOAD_BYTES = 64 << 20        # pose recordings
MAX_IMAGE_BYTES = 32 << 20         # calibration images
STATIC = Path(__file__).with_name("static")
def _id():
    return PathParam(..., ge=1, le=2**31 - 1)


# ------------------------------------------------------------------ models
class GoalRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    goal: XY


class FailRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    robot: StrictInt = Field(..., ge=0, le=1000, description="robot index in the trial")


class JobRequest(BaseModel):
    kind: str = Field(..., max_length=64, description="camera, arena, robots, selftest (GET /calibrations/kinds)")
    params: dict[str, Any] = Field(default_factory=dict, max_length=64,
                                   description="the kind's parameters: CameraParams, ArenaParams, RobotsParams "
                                               "(also POST /calibrations/{camera,arena,robots})")


class Created(BaseModel):
    id: int


class Ok(BaseModel):
    ok: bool = True
    detail: Optional[str] = None


class EstopResult(BaseModel):
    trials: list[int]
    calibrations: list[int] = Field(default_factory=list, description="calibration jobs cancelled "
                                                                         "(their links latched a stop)")
    configured_robots_stop_sent: bool
    handled_in_ms: float


class ValidateResult(BaseModel):
    valid: bool
    errors: Optional[str] = None


# ---------------------------------------------------------------- settings
class ServerSettings:
    def __init__(self, config: LabConfig | None = None, data_dir: str | Path = "out/server",
                 host: str = "127.0.0.1", token: str | None = None, require_token: bool | None = None,
                 config_path: str | Path | None = None,
                 port: int | None = None, allowed_hosts: list[str] | tuple[str, ...] = (),
                 access_log: bool = True):
        self.data_dir = Path(data_dir)
        # the lab file given with --config: PUT /config and calibration results are written there
        self.config_path = Path(config_path) if config_path else None
        self.url: str | None = None         # set by cmd_serve, printed when ready
        self.host = host
        self.port = port
        self.allowed_hosts = tuple(allowed_hosts)
        self.access_log = access_log
        self.token = token
        self.require_token = (not is_loopback(host)) if require_token is None else bool(require_token)
        if self.require_token and not token:
            raise ValueError("a token is required when listening beyond loopback "
                             "(set HIL_TOKEN or HIL_TOKEN_FILE, or bind 127.0.0.1)")
        saved = self.data_dir / "lab_config.json"
        if config is None and saved.is_file():
            config = parse_lab_config(json.loads(saved.read_text()), lab_folders(self.config_path, self.data_dir))
        self.config = config or LabConfig()
        self.device_locks: DeviceLocks | None = None     # hil serve: this process owns the lab's devices

    def save_config(self, cfg: LabConfig) -> Path:
        """Persist ``cfg``: the --config file in place (atomic), else the data folder's copy."""
        if self.config_path is not None:
            return save_lab_config(cfg, self.config_path)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        p = self.data_dir / "lab_config.json"
        p.write_text(cfg.model_dump_json(indent=2))
        return p


def ready_message(settings: ServerSettings) -> str:
    """What ``hil serve`` prints once it is ready: URL, data folder, lab file, robots found."""
    cfg = settings.config
    robots = ", ".join(f"{r.name} ({r.port})" for r in cfg.robots) or "none configured"
    where = str(settings.config_path) if settings.config_path else "none (PUT /config to set one)"
    return (f"hil serve: ready at {settings.url or 'http://' + settings.host}\n"
            f"  data folder: {settings.data_dir.resolve()}\n"
            f"  lab configuration: {where}\n"
            f"  robots found: {len(cfg.robots)}: {robots}\n"
            f"  pose source: {cfg.pose_source.kind}"
            + (f"; lab twin: {cfg.twin.reset_url}" if cfg.twin else ""))


def same_origin(origin: str | None, host: str | None) -> bool:
    """True when a request carries no Origin (curl, scripts, the CLI) or its
    Origin names this server (the status page).  ``null`` origins (sandboxed
    frames, files) and other sites are refused."""
    if origin is None:
        return True
    if not host:
        return False
    from urllib.parse import urlsplit
    try:
        parts = urlsplit(origin)
    except ValueError:
        return False
    return parts.scheme in ("http", "https") and parts.netloc.lower() == host.lower()


def read_token(token_file: str | None = None) -> str | None:
    tok = os.environ.get("HIL_TOKEN")
    path = token_file or os.environ.get("HIL_TOKEN_FILE")
    if not tok and path:
        tok = Path(path).read_text(encoding="utf-8").strip()
    return tok or None


# --------------------------------------------------------------------- app
async def _receive(request: Request, d, name: str, max_bytes: int, what: str):
    """Stream a request body into a unique temp file in ``d`` (413 past ``max_bytes``,
    422 when empty; the temp file is removed on any error).  Returns (temp path, size)."""
    import uuid
    d.mkdir(parents=True, exist_ok=True)
    tmp = d / f".{name}.{uuid.uuid4().hex}.part"
    size = 0
    try:
        with open(tmp, "wb") as f:
            async for chunk in request.stream():
                size += len(chunk)
                if size > max_bytes:
                    raise HTTPException(413, f"{what} over {max_bytes} bytes")
                f.write(chunk)
        if size == 0:
            raise HTTPException(422, "empty upload")
    except BaseException:
        if tmp.exists():
            tmp.unlink()
        raise
    return tmp, size


def create_app(settings: ServerSettings) -> FastAPI:
    access_log = AccessLog(settings.data_dir / "access.log" if settings.access_log else None)
    store = Store(settings.data_dir / "trials.sqlite")
    hub = Hub()
    state = {"config": settings.config}
    manager = TrialManager(store, settings.data_dir, lambda: state["config"], hub)
    config_lock = threading.Lock()

    def update_config(change) -> LabConfig:
        """Apply ``change`` (LabConfig -> LabConfig) to the server's lab configuration and persist it."""
        with config_lock:
            new = change(state["config"])
            locks = settings.device_locks      # the new lab's devices are taken before it is saved
            with locks.moving_to(lab_devices(new)) if locks is not None else nullcontext():
                settings.save_config(new)
            state["config"] = settings.config = new
            return new

    jobs = JobManager(store, settings.data_dir, lambda: state["config"], update_config)
    # a robots calibration and a hardware trial never both drive the robots;
    # POST /estop cancels the jobs and latches a stop on their own links
    manager.robots_busy = lambda: ("a robot calibration is running: the robots are busy"
                                   if jobs.driving() else None)
    manager.estop_hooks.append(jobs.estop)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        hub.loop = asyncio.get_running_loop()
        app.state.recovery = await asyncio.to_thread(manager.recover)
        if settings.url:
            print(ready_message(settings), flush=True)
        try:
            yield
        finally:
            await asyncio.to_thread(jobs.shutdown)
            await asyncio.to_thread(manager.shutdown)
            # uvicorn re-raises SIGTERM / SIGINT once the lifespan is over: the
            # process then dies without atexit hooks, so any link still open
            # (a job or ping that outlived its timeout) is stopped and closed here
            from .epuck_link import _close_open_links
            await asyncio.to_thread(_close_open_links)
            store.close()
            access_log.close()

    app = FastAPI(title="GRF server", version="0.1.0", lifespan=lifespan,
                  description="Run GRF cooperative-transport trials on e-pucks (hardware), "
                              "in the pymunk fallback, or as replays of recorded poses.")
    app.state.manager, app.state.store, app.state.hub, app.state.jobs = manager, store, hub, jobs

    # ---------------------------------------------------------- plumbing
    def auth(request: Request) -> None:
        if not settings.require_token:
            return
        if not token_ok(presented_token(dict(request.headers)), settings.token):
            raise HTTPException(401, "a valid token is required (Authorization: Bearer <token>)",
                                headers={"WWW-Authenticate": "Bearer"})

    @app.exception_handler(Exception)
    async def _internal_error(request, exc: Exception):       # never a bare text/plain 500
        return JSONResponse({"detail": f"internal error: {type(exc).__name__}"}, status_code=500)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request, exc: StarletteHTTPException):
        headers = dict(exc.headers or {})
        if exc.status_code == 405:                           # Allow: every method of the path
            headers["Allow"] = ", ".join(allowed_methods(app, request.scope))
        return JSONResponse({"detail": exc.detail}, status_code=exc.status_code, headers=headers)

    @app.exception_handler(ManagerError)
    async def _manager_error(request, exc: ManagerError):
        return JSONResponse({"detail": exc.message}, status_code=exc.status)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request, exc: RequestValidationError):
        errs = []
        for e in exc.errors():
            loc = ".".join(str(x) for x in e.get("loc", ()))
            errs.append(f"{loc}: {e.get('msg')}")
        return JSONResponse({"detail": "; ".join(errs) or "invalid request"}, status_code=422)

    app.add_middleware(GuardMiddleware, policy=HostPolicy(settings.port, settings.allowed_hosts),
                       require_token=settings.require_token, token=settings.token, access_log=access_log,
                       max_body=MAX_BODY_BYTES, max_upload=MAX_UPLOAD_BYTES,
                       upload_paths=("/recordings", "/calibrations/images"))
    install_openapi(app, settings.require_token)

    # -------------------------------------------------------------- page
    app.mount("/static", StaticFiles(directory=str(STATIC)), name="static")

    @app.get("/", include_in_schema=False)
    async def index():
        return FileResponse(STATIC / "index.html")

    @app.get("/api", summary="server information")
    async def info():
        return {"name": "grf-server", "version": "0.1.0", "token_required": settings.require_token,
                "loopback_only": is_loopback(settings.host), "modes": ["hardware", "fallback", "replay"],
                "recovery": _jsonable(getattr(app.state, "recovery", None))}

    # ------------------------------------------------------------ config
    @app.get("/config", response_model=LabConfig, summary="the lab configuration")
    async def get_config():
        return state["config"]

    @app.put("/config", response_model=LabConfig, dependencies=[Depends(auth)],
             summary="replace the lab configuration")
    async def put_config(cfg: dict[str, Any] = Body(...)):
        try:
            new = parse_lab_config(cfg, lab_folders(settings.config_path, settings.data_dir))
        except LabConfigError as e:
            raise HTTPException(422, str(e))
        if manager.running_hardware() is not None:
            raise HTTPException(409, "a hardware trial is running: stop it before changing the configuration")
        if jobs.running("robots"):
            raise HTTPException(409, "a robot calibration is running: wait for it or cancel it")
        try:
            return await asyncio.to_thread(update_config, lambda _: new)
        except DeviceLockError as e:
            raise HTTPException(409, str(e))
        except OSError as e:
            raise HTTPException(507, f"cannot write the lab configuration: {e.strerror or e}")

    @app.post("/config/validate", response_model=ValidateResult, summary="check a lab configuration")
    async def validate_config(cfg: dict[str, Any] = Body(...)):
        try:
            parse_lab_config(cfg, lab_folders(settings.config_path, settings.data_dir))
            return ValidateResult(valid=True)
        except LabConfigError as e:
            return ValidateResult(valid=False, errors=str(e))

    # ------------------------------------------------------------ robots
    def _robot_status(r) -> dict:
        hw = manager.running_hardware()
        d = {"name": r.name, "protocol": r.protocol, "port": r.port,
             "tracking": r.tracking_name(), "in_trial": None, "link": None}
        if hw is not None and r.name in (hw.robot_names or []) and hw.io is not None:
            d["in_trial"] = hw.id
            try:
                d["link"] = _jsonable(hw.io.health().get(r.name))
            except Exception:
                pass
        elif manager.standby.link_health(r.name) is not None:
            d["link"] = _jsonable(manager.standby.link_health(r.name))   # the health panel's open link
            d["standby"] = True
        elif r.name in robot_pings:
            d["link"] = robot_pings[r.name]
        return d

    robot_pings: dict[str, dict] = {}

    def _robot(name: str):
        try:
            return state["config"].robot(name)
        except KeyError:
            raise HTTPException(404, f"no configured robot {name!r}")

    @app.get("/robots", summary="configured robots with link status, battery and latency")
    # Handlers that read the store or open links are plain functions: FastAPI
    # runs them in its thread pool, so a slow query never holds up /estop on
    # the event loop.
    def robots():
        return [_robot_status(r) for r in state["config"].robots]

    @app.get("/robots/{name}", summary="one robot's status")
    def robot(name: str = PathParam(..., max_length=64)):
        return _robot_status(_robot(name))

    @app.post("/robots/{name}/ping", dependencies=[Depends(auth)],
              summary="open the robot's link, exchange stop and a battery poll (or report the trial's link)")
    async def ping(name: str = PathParam(..., max_length=64)):
        r = _robot(name)
        st = _robot_status(r)
        if st["in_trial"] is not None or st.get("standby"):
            return st
        if r.name in jobs.driven_robots():     # a second connection would race the job's link
            raise HTTPException(409, "a robot calibration is driving this robot: its link is busy")
        from .links import ping_robot
        try:
            h = await asyncio.to_thread(ping_robot, r)
        except Exception as e:
            h = {"reachable": False, "last_error": f"{type(e).__name__}: {e}"}
        robot_pings[name] = _jsonable(h)
        return _robot_status(r)

    # ------------------------------------------------------ calibrations
    @app.get("/calibrations/kinds", summary="calibration job kinds")
    async def job_kinds():
        return sorted(KINDS)

    async def _start_job(kind: str, params) -> Created:
        try:
            if kind in DRIVES_ROBOTS:   # checked and started under the trial slot's lock, off the event loop
                return Created(id=await asyncio.to_thread(
                    manager.start_robot_job, lambda on_end: jobs.start(kind, params, on_end)))
            return Created(id=jobs.start(kind, params))
        except ValueError as e:
            raise HTTPException(422, str(e))

    @app.post("/calibrations", response_model=Created, status_code=201, dependencies=[Depends(auth)],
              summary="start a calibration run (kind + that kind's parameters)")
    async def start_job(req: JobRequest):
        if req.kind not in KINDS:
            raise HTTPException(422, f"kind: unknown calibration kind {req.kind!r}; known: {sorted(KINDS)}")
        try:
            json.dumps(req.params, allow_nan=False)
            validate_params(req.kind, req.params)
        except (TypeError, ValueError) as e:
            raise HTTPException(422, str(e) if isinstance(e, ValueError) and "params." in str(e)
                                else "params: must be JSON")
        return await _start_job(req.kind, req.params)

    @app.post("/calibrations/camera", response_model=Created, status_code=201, dependencies=[Depends(auth)],
              summary="camera intrinsics from uploaded board images or the configured camera")
    async def start_camera(params: CameraParams = Body(default_factory=CameraParams)):
        return await _start_job("camera", params)

    @app.post("/calibrations/arena", response_model=Created, status_code=201, dependencies=[Depends(auth)],
              summary="floor homography from the surveyed floor markers, seen by the configured camera")
    async def start_arena(params: ArenaParams = Body(default_factory=ArenaParams)):
        return await _start_job("arena", params)

    @app.post("/calibrations/robots", response_model=Created, status_code=201, dependencies=[Depends(auth)],
              summary="drive the configured robots one at a time and fit their calibration")
    async def start_robots(params: RobotsParams = Body(default_factory=RobotsParams)):
        return await _start_job("robots", params)

    image_re = re.compile(IMAGE_NAME_PATTERN)

    @app.post("/calibrations/images", status_code=201, dependencies=[Depends(auth)],
              summary="upload a calibration image (raw body, at most 32 MiB) for the camera / arena kinds")
    async def upload_image(request: Request, name: str = Query(..., max_length=69)):
        if not image_re.fullmatch(name) or "\n" in name:
            raise HTTPException(422, "name: letters, digits, _ and - then .png/.jpg/.jpeg/.bmp/.tif/.tiff")
        d = settings.data_dir / IMAGES_DIR
        tmp, size = await _receive(request, d, name, MAX_IMAGE_BYTES, "image")
        try:
            os.replace(tmp, d / name)
        finally:
            if tmp.exists():
                tmp.unlink()
        return {"name": name, "bytes": size}

    @app.get("/calibrations", summary="calibration runs")
    def list_jobs(limit: int = Query(100, ge=1, le=1000)):
        return _jsonable(store.jobs(limit))

    @app.get("/calibrations/{job_id:int}", summary="one calibration run (progress, result)")
    def get_job(job_id: int = _id()):
        j = store.job(job_id)
        if j is None:
            raise HTTPException(404, f"no calibration run {job_id}")
        return _jsonable(j)

    @app.post("/calibrations/{job_id:int}/cancel", response_model=Ok, dependencies=[Depends(auth)])
    async def cancel_job(job_id: int = _id()):
        if store.job(job_id) is None:
            raise HTTPException(404, f"no calibration run {job_id}")
        return Ok(ok=jobs.cancel(job_id))

    # ------------------------------------------------------------ trials
    @app.get("/scenarios", summary="named scenarios")
    async def scenarios():
        from .scenarios import list_scenarios
        return list_scenarios()

    @app.post("/trials", response_model=Created, status_code=201, dependencies=[Depends(auth)],
              summary="create a trial (and start it with start: true)")
    async def create_trial(req: TrialRequest):
        if req.mode == "hardware" and jobs.running("robots"):
            raise HTTPException(409, "a robot calibration is running: the robots are busy")
        return Created(id=await asyncio.to_thread(manager.create, req))

    @app.get("/trials", summary="trials, newest first")
    def list_trials(limit: int = Query(50, ge=1, le=1000)):
        out = []
        for t in store.trials(limit):
            h = manager.handles.get(t["id"])
            out.append({"id": t["id"], "mode": t["mode"],
                        "state": displayed_state(t["state"], h.state if h else None),
                        "created_at": t["created_at"], "ended_by": t["ended_by"]})
        return out

    @app.get("/trials/{trial_id}", summary="a trial's status (live while it runs)")
    def trial_status(trial_id: int = _id()):
        return _jsonable(manager.status(trial_id))

    @app.post("/trials/{trial_id}/start", response_model=Ok, dependencies=[Depends(auth)])
    async def start_trial(trial_id: int = _id()):
        manager.start(trial_id)
        return Ok()

    @app.post("/trials/{trial_id}/stop", response_model=Ok, summary="stop a trial (no token needed)")
    async def stop_trial(trial_id: int = _id()):
        manager.stop(trial_id)
        return Ok()

    @app.post("/trials/{trial_id}/goal", response_model=Ok, dependencies=[Depends(auth)])
    async def goal(req: GoalRequest, trial_id: int = _id()):
        manager.change_goal(trial_id, req.goal)
        return Ok()

    @app.post("/trials/{trial_id}/fail", response_model=Ok, dependencies=[Depends(auth)],
              summary="make a robot fail (it stops for good)")
    async def fail(req: FailRequest, trial_id: int = _id()):
        manager.fail_robot(trial_id, req.robot)
        return Ok()

    def _trial_rec(trial_id):
        rec = store.trial(trial_id)
        if rec is None:
            raise HTTPException(404, f"no trial {trial_id}")
        return rec

    @app.get("/trials/{trial_id}/metrics", summary="per-tick metrics")
    def metrics(trial_id: int = _id(), after: int = Query(-1, ge=-1, le=2**31 - 1),
                      limit: int = Query(1000, ge=1, le=100000)):
        _trial_rec(trial_id)
        return store.metrics(trial_id, after, limit)

    @app.get("/trials/{trial_id}/events", summary="a trial's events")
    def events(trial_id: int = _id()):
        _trial_rec(trial_id)
        return _jsonable(store.events(trial_id))

    @app.get("/trials/{trial_id}/summary", summary="a finished trial's summary")
    def summary(trial_id: int = _id()):
        rec = _trial_rec(trial_id)
        if rec["summary"] is None:
            raise HTTPException(409, f"trial {trial_id} has no summary yet ({rec['state']})")
        return rec["summary"]

    def _file(trial_id: int, name: str, media: str):
        _trial_rec(trial_id)
        root = (settings.data_dir / "trials").resolve()
        p = (root / str(int(trial_id)) / name).resolve()
        if root not in p.parents or not p.is_file():
            raise HTTPException(404, f"trial {trial_id} has no {name}")
        return FileResponse(p, media_type=media, filename=f"trial-{trial_id}-{name}")

    @app.get("/trials/{trial_id}/poses.csv", summary="the trial's poses (Motive CSV, every tick)")
    async def poses_csv(trial_id: int = _id()):
        return _file(trial_id, "poses.csv", "text/csv")

    @app.get("/trials/{trial_id}/recording.rrd", summary="the trial's rerun recording")
    async def recording(trial_id: int = _id()):
        return _file(trial_id, "trial.rrd", "application/octet-stream")

    @app.post("/estop", response_model=EstopResult, summary="stop every robot now, whatever is running")
    async def estop():
        return manager.estop_all()

    # -------------------------------------------------------- recordings
    name_re = re.compile(r"[A-Za-z0-9_-]{1,64}\.csv")     # fullmatch: no "x.csv\n"

    @app.post("/recordings", status_code=201, dependencies=[Depends(auth)],
              summary="upload a Motive CSV for replay (raw body, at most 64 MiB)")
    async def upload(request: Request, name: str = Query(..., max_length=68)):
        if not name_re.fullmatch(name):
            raise HTTPException(422, "name: letters, digits, _ and - then .csv")
        d = manager.uploads_dir()
        tmp, size = await _receive(request, d, name, MAX_UPLOAD_BYTES, "upload")
        try:
            try:
                from .sources.motive_csv import MotiveCsvSource
                with MotiveCsvSource(str(tmp)) as s:
                    bodies = list(s.metadata.rigid_bodies)
            except Exception as e:
                raise HTTPException(422, f"not a readable Motive CSV: {type(e).__name__}: {e}")
            os.replace(tmp, d / name)
        finally:
            if tmp.exists():
                tmp.unlink()
        return {"name": name, "bytes": size, "rigid_bodies": bodies}

    @app.get("/recordings", summary="uploaded pose recordings")
    def recordings():
        d = manager.uploads_dir()
        return sorted(p.name for p in d.glob("*.csv")) if d.is_dir() else []

    @app.get("/recordings/{name}", summary="an uploaded recording's rigid bodies and how a replay maps them")
    def recording_info(name: str = PathParam(..., max_length=68, pattern=r"^[A-Za-z0-9_-]{1,64}\.csv$")):
        if not name_re.match(name):
            raise HTTPException(422, "name: letters, digits, _ and - then .csv")
        p = manager.uploads_dir() / name
        if not p.is_file():
            raise HTTPException(404, f"no uploaded recording {name}")
        try:
            from .sources.motive_csv import MotiveCsvSource
            with MotiveCsvSource(str(p)) as src:
                bodies = list(src.metadata.rigid_bodies)
        except Exception as e:
            raise HTTPException(422, f"not a readable Motive CSV: {type(e).__name__}: {e}")
        # the replay's body map (TrialManager.create): "object" is the object, every other body a robot
        return {"name": name, "bytes": p.stat().st_size, "rigid_bodies": bodies,
                "body_map": {b: ("object" if b == "object" else "robot") for b in bodies}}

    # --------------------------------------------------------- websocket
    def health_text() -> str:          # in a worker thread: figures and their JSON
        try:
            return json.dumps(_jsonable(manager.health()), separators=(",", ":"))
        except Exception as e:           # a health figure failed: say so, keep going
            return json.dumps({"type": "health", "error": f"{type(e).__name__}: {e}"})

    @app.websocket("/ws")
    async def ws(websocket: WebSocket, trial: Optional[int] = None, health: bool = False):
        # Host, Origin and token were checked by GuardMiddleware.
        # health=1 (the status page): also a "health" message about every 0.25 s,
        # during a hardware trial right after one of its ticks (live_health.HealthCadence)
        await websocket.accept(subprotocol=ws_subprotocol(websocket.scope.get("subprotocols")))
        q: asyncio.Queue = asyncio.Queue(maxsize=256)
        hub.subscribers.add(q)
        loop = asyncio.get_running_loop()
        try:
            active = [{"id": h.id, "mode": h.mode, "state": h.state} for h in manager.handles.values()
                      if h.state in ("created", "starting", "running")]
            await websocket.send_json({"type": "hello", "active": active,
                                       "arena": _jsonable(state["config"].arena.model_dump())})
            recv = asyncio.ensure_future(websocket.receive())
            get = asyncio.ensure_future(q.get())
            # beat: the health message being computed ("compute") or the timer before the next ("timer")
            beat = asyncio.ensure_future(asyncio.to_thread(health_text)) if health else None
            beat_kind, cadence = "compute", HealthCadence(loop.time())
            while True:
                done, _ = await asyncio.wait({t for t in (recv, get, beat) if t is not None},
                                             return_when=asyncio.FIRST_COMPLETED)
                if beat is not None and beat in done:
                    if beat_kind == "compute":
                        await websocket.send_text(beat.result())
                        wait_s = cadence.sent(loop.time(), manager.running_hardware() is not None)
                        beat, beat_kind = asyncio.ensure_future(asyncio.sleep(wait_s)), "timer"
                    else:
                        beat, beat_kind = asyncio.ensure_future(asyncio.to_thread(health_text)), "compute"
                if recv in done:
                    m = recv.result()
                    if m.get("type") == "websocket.disconnect":
                        break
                    recv = asyncio.ensure_future(websocket.receive())
                if get in done:
                    msg = get.result()
                    get = asyncio.ensure_future(q.get())
                    if trial is None or msg.get("trial") == trial:
                        await websocket.send_json(msg)
                    if beat_kind == "timer" and cadence.after(msg, loop.time()):
                        beat.cancel()
                        beat, beat_kind = asyncio.ensure_future(asyncio.to_thread(health_text)), "compute"
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            hub.subscribers.discard(q)
            for t in (locals().get("recv"), locals().get("get"), locals().get("beat")):
                if t is not None:
                    t.cancel()

    return app


# --------------------------------------------------------------------- CLI
def add_serve_parser(sub) -> None:
    s = sub.add_parser("serve", help="run the GRF server (REST API, status page, live WebSocket)")
    s.add_argument("--host", default="127.0.0.1", help="address to bind (default loopback only)")
    s.add_argument("--port", type=number(1, 65535, integer=True), default=8000)
    s.add_argument("--config", type=in_file, help="lab configuration YAML")
    s.add_argument("--data", default="out/server", help="folder for trials.sqlite and trial files")
    s.add_argument("--token-file", type=in_file, help="file holding the API token (or set HIL_TOKEN)")
    s.add_argument("--require-token", action="store_true", help="require the token even on loopback")
    s.add_argument("--allowed-host", action="append", default=[], metavar="NAME[:PORT]",
                   help="a Host name clients use to reach the server, besides 127.0.0.1, localhost "
                        "and [::1] (repeatable; required when --host is not loopback)")
    s.add_argument("--max-connections", type=number(16, 100000, integer=True), default=1000,
                   help="open connections at most (kept below the open-file limit; default 1000)")
    s.add_argument("--header-timeout", type=number(0.1, 600), default=5.0,
                   help="seconds a client has to send a request's head (default 5)")
    s.add_argument("--body-timeout", type=number(0.1, 600), default=10.0,
                   help="seconds without data while a request body is read (default 10)")
    s.set_defaults(func=cmd_serve)


def _serve_args_error(args) -> str | None:
    # numbers and files are checked by their argparse types (hil.cli_args)
    for h in args.allowed_host:
        if not re.fullmatch(r"(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]{1,253})(:[0-9]{1,5})?", h):
            return f"--allowed-host: {h!r} is not a host name[:port]"
    if not is_loopback(args.host) and not args.allowed_host:
        return (f"--host {args.host} listens beyond loopback: name the host clients use "
                "with --allowed-host NAME[:PORT]")
    return _bind_error(args.host, args.port)


def _bind_error(host: str, port: int) -> str | None:
    """Why ``host:port`` cannot be listened on (in use, not an address of this
    machine), found by binding it once before anything else runs."""
    import socket
    try:               # numeric addresses only: a name is never looked up here (no DNS)
        infos = socket.getaddrinfo("127.0.0.1" if host == "localhost" else host, port,
                                   type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE | socket.AI_NUMERICHOST)
    except (socket.gaierror, UnicodeError):
        return None                                    # a host name: uvicorn resolves and reports it
    family, _, _, _, addr = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)     # as uvicorn does
        try:
            s.bind(addr)
        except OSError as e:
            return f"--host {host} --port {port}: cannot listen: {e.strerror or e}"
    return None


def cmd_serve(args) -> int:
    import uvicorn
    from .lab_config import load_lab_config
    from .server_conn import ConnectionGuard, plan_limits, raise_nofile_limit
    from .server_lock import DataLock, FolderLocked
    err = _serve_args_error(args)
    if err:
        print(f"hil serve: {err}", file=sys.stderr)
        return 2
    try:
        cfg = load_lab_config(args.config, args.data) if args.config else None
        token = read_token(args.token_file)
        limits = plan_limits(raise_nofile_limit(), args.max_connections)
    except (LabConfigError, OSError, ValueError) as e:
        print(f"hil serve: {e}", file=sys.stderr)
        return 2
    if (args.require_token or not is_loopback(args.host)) and not token:
        print("hil serve: a token is required when listening beyond loopback or with --require-token "
              "(set HIL_TOKEN or HIL_TOKEN_FILE, or bind 127.0.0.1)", file=sys.stderr)
        return 2
    # The folder lock comes before anything reads or writes the data folder
    # (saved configuration, SQLite, start-up recovery of "running" trials).
    try:
        lock = DataLock(args.data).acquire()
    except FolderLocked as e:
        print(f"hil serve: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"hil serve: data folder {args.data}: cannot take its lock: {describe_storage_error(e)}",
              file=sys.stderr)
        return 2
    started, settings = False, None
    try:
        try:
            settings = ServerSettings(cfg, args.data, args.host, token, True if args.require_token else None,
                                      config_path=args.config, port=args.port, allowed_hosts=args.allowed_host)
            settings.url = f"http://{args.host}:{args.port}"
        except (LabConfigError, OSError, ValueError) as e:
            print(f"hil serve: {e}", file=sys.stderr)
            return 2
        try:       # every device of the lab, before anything opens one (start-up recovery sends stop)
            settings.device_locks = DeviceLocks().acquire(lab_devices(settings.config))
        except DeviceLockError as e:
            print(f"hil serve: {e}", file=sys.stderr)
            return 2
        # A short GIL switch interval keeps the hardware loop's wake-ups prompt
        # while request handlers run.
        sys.setswitchinterval(0.001)
        try:
            app = create_app(settings)
        except StoreError as e:            # a full or read-only data folder: one line, nothing left behind
            print(f"hil serve: {e}", file=sys.stderr)
            return 2
        import signal
        # uvicorn shuts down gracefully (lifespan: every robot stopped) on SIGINT /
        # SIGTERM only; a closed terminal (SIGHUP) or SIGQUIT would kill the
        # server with robots driving.  Route them to the graceful path.
        for sig in (signal.SIGHUP, signal.SIGQUIT):
            signal.signal(sig, lambda *_: os.kill(os.getpid(), signal.SIGTERM))
        guard = ConnectionGuard(limits.max_connections, args.header_timeout, args.body_timeout)
        started = True
        uvicorn.run(app, host=args.host, port=args.port, log_level="warning", ws="auto",
                    http=guard.protocol_class(), backlog=limits.backlog, timeout_keep_alive=5,
                    loop="hil.server_conn:BoundedAcceptLoop")
        return 0
    finally:
        if settings is not None and settings.device_locks is not None:
            settings.device_locks.release()
        lock.release(remove_created=not started)
