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
import time
import json
import os
import re
import sys
from contextlib import asynccontextmanager
from pathlib import Path


from fastapi import FastAPI
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException

from .atomic_file import write_text_atomic
from .cli_args import in_file, number
from .device_lock import DeviceLockError, DeviceLocks, lab_devices
from .lab_config import LabConfig, LabConfigError, is_loopback, lab_folders, parse_lab_config, save_lab_config
from .routes.info import STATIC
from .routes.uploads import MAX_BODY_BYTES, MAX_IMAGE_BYTES, MAX_UPLOAD_BYTES  # noqa: F401 (the server's limits)
from .store import StoreError, describe_storage_error, private_data_folder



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
        from .routes.uploads import UploadQuota
        self.uploads_quota = UploadQuota()               # per uploads folder (--uploads-max-files/-bytes)

    def save_config(self, cfg: LabConfig) -> Path:
        """Persist ``cfg``: the --config file in place, else the data folder's copy
        (``lab_config.json``); both written atomically, the previous file kept as ``.bak``."""
        if self.config_path is not None:
            return save_lab_config(cfg, self.config_path)
        return write_text_atomic(self.data_dir / "lab_config.json", cfg.model_dump_json(indent=2))


def robot_missing(port: str, timeout_s: float = 0.5) -> str | None:
    """Why the robot on ``port`` is not there (None: found): a device path must
    be a serial (tty) device, a socket:// or rfc2217:// robot must accept a TCP
    connection (closed at once, nothing sent); the loopback robot is always there."""
    import socket
    from .device_policy import LOOPBACK_PORT, PolicyError, check_port_at_open, _URL
    if port == LOOPBACK_PORT:
        return None
    m = _URL.match(port) if "://" in port else None
    if m is None:
        try:
            check_port_at_open(port)
            return None
        except PolicyError as e:
            return str(e).replace(f"port {port!r}: ", "")
    try:
        with socket.create_connection((m["host"].strip("[]"), int(m["port"])), timeout=timeout_s):
            return None
    except OSError as e:
        return f"no answer ({e.strerror or e})"


def _held_link_connected(links, name: str, wait_s: float) -> bool:
    """True once the server's held link to ``name`` is connected (within ``wait_s``)."""
    deadline = time.monotonic() + wait_s
    while True:
        h = links.link_health(name) if links is not None else None
        if h is not None and h.get("state") == "connected":
            return True
        if h is None or time.monotonic() >= deadline:
            return False
        time.sleep(0.05)


def find_robots(cfg: LabConfig, links=None, wait_s: float = 2.0) -> list[tuple[str, str, str | None]]:
    """(name, port, why missing or None) for every configured robot, probed in parallel.
    A robot whose held link (``links``: the server's :class:`hil.held_links.HeldLinks`)
    connects within ``wait_s`` is found without a probe: a TCP probe closed before any
    command wedges an e-puck2's WiFi socket task (socket_e-puck2.c:182) while the held
    link waits in its backlog."""
    from concurrent.futures import ThreadPoolExecutor
    if not cfg.robots:
        return []

    def why(r):
        if _held_link_connected(links, r.name, wait_s):
            return None
        return robot_missing(r.port)
    with ThreadPoolExecutor(max_workers=min(16, len(cfg.robots))) as ex:
        found = list(ex.map(why, cfg.robots))
    return [(r.name, r.port, w) for r, w in zip(cfg.robots, found)]


def ready_message(settings: ServerSettings, robots: list[tuple[str, str, str | None]] | None = None) -> str:
    """What ``hil serve`` prints once it is ready: URL, data folder, lab file, the
    robots found and those missing (``robots``: :func:`find_robots`'s answer)."""
    cfg = settings.config
    robots = find_robots(cfg) if robots is None else robots
    found = [f"{n} ({p})" for n, p, w in robots if w is None]
    missing = [f"{n} ({p}: {w})" for n, p, w in robots if w is not None]
    where = str(settings.config_path) if settings.config_path else "none (PUT /config to set one)"
    lines = [f"hil serve: ready at {settings.url or 'http://' + settings.host}",
             f"  data folder: {settings.data_dir.resolve()}",
             f"  lab configuration: {where}"]
    if not robots:
        lines.append("  robots: none configured")
    else:
        lines.append(f"  robots found: {len(found)} of {len(robots)}" + (": " + ", ".join(found) if found else ""))
        if missing:
            lines.append(f"  robots missing: {len(missing)}: " + ", ".join(missing))
    lines.append(f"  pose source: {cfg.pose_source.kind}" + (f"; lab twin: {cfg.twin.reset_url}" if cfg.twin else ""))
    return "\n".join(lines)


def read_token(token_file: str | None = None) -> str | None:
    tok = os.environ.get("HIL_TOKEN")
    path = token_file or os.environ.get("HIL_TOKEN_FILE")
    if not tok and path:
        from .server_guard import read_token_file
        tok = read_token_file(path)          # refused when group or others may read it
    return tok or None


# --------------------------------------------------------------------- app
def _install_error_handlers(app: FastAPI) -> None:
    """Every error is JSON ``{"detail": ...}``: never a bare text/plain 500; a 405
    names every method of the path (Allow); a manager error carries its status."""
    from .server_openapi import allowed_methods
    from .trial_errors import ManagerError

    @app.exception_handler(Exception)
    async def _internal_error(request, exc: Exception):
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


def create_app(settings: ServerSettings) -> FastAPI:
    """The server: its parts (:class:`hil.routes.context.ServerContext`), the
    guard middleware, the error handlers and one router per resource (:mod:`hil.routes`)."""
    from .calibration_jobs import JobManager
    from .routes import ROUTERS
    from .routes.context import ServerContext
    from .server_guard import AccessLog, GuardMiddleware, HostPolicy
    from .server_docs import install_docs
    from .server_openapi import install_openapi
    from .store import Store
    from .live_hub import Hub
    from .trial_manager import TrialManager
    access_log = AccessLog(settings.data_dir / "access.log" if settings.access_log else None)
    store = Store(settings.data_dir / "trials.sqlite")
    hub = Hub()
    # a robots calibration and a hardware trial never both drive the robots;
    # POST /estop cancels the jobs and latches a stop on their own links
    ctx = ServerContext(
        settings, store, hub,
        manager_factory=lambda get_config, robots_busy, jobs_estop: TrialManager(
            store, settings.data_dir, get_config, hub, robots_busy=robots_busy, estop_hooks=(jobs_estop,)),
        jobs_factory=lambda get_config, update_config: JobManager(store, settings.data_dir, get_config,
                                                                  update_config))
    manager, jobs = ctx.manager, ctx.jobs

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        hub.loop = asyncio.get_running_loop()
        from .held_links import hold
        hold(manager.links)          # the robots' links: opened once, here, and held (hil/held_links.py)
        await asyncio.to_thread(manager.links.open)
        ctx.recovery = app.state.recovery = await asyncio.to_thread(manager.recover)
        if settings.url:
            robots = await asyncio.to_thread(find_robots, settings.config, manager.links)
            print(ready_message(settings, robots), flush=True)
        try:
            yield
        finally:
            await asyncio.to_thread(jobs.shutdown)
            await asyncio.to_thread(manager.shutdown)
            hold(None)
            # uvicorn re-raises SIGTERM / SIGINT once the lifespan is over: the
            # process then dies without atexit hooks, so any link still open
            # (a job or ping that outlived its timeout) is stopped and closed here
            from .epuck_link import _close_open_links
            await asyncio.to_thread(_close_open_links)
            store.close()
            access_log.close()

    app = FastAPI(title="GRF server", version="0.1.0", lifespan=lifespan, docs_url=None, redoc_url=None,
                  description="Run GRF cooperative-transport trials on e-pucks (hardware), "
                              "in the pymunk fallback, or as replays of recorded poses.")
    app.state.ctx = ctx
    app.state.manager, app.state.store, app.state.hub, app.state.jobs = manager, store, hub, jobs

    _install_error_handlers(app)
    app.add_middleware(GuardMiddleware, policy=HostPolicy(settings.port, settings.allowed_hosts),
                       require_token=settings.require_token, token=settings.token, access_log=access_log,
                       max_body=MAX_BODY_BYTES, max_upload=MAX_UPLOAD_BYTES,
                       upload_paths=("/recordings", "/calibrations/images"))
    install_openapi(app, settings.require_token)
    install_docs(app)                                  # /docs, /redoc: bundled scripts, no CDN
    app.mount("/static", StaticFiles(directory=str(STATIC)), name="static")
    for router in ROUTERS:
        app.include_router(router)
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
    s.add_argument("--uploads-max-files", type=number(1, 10**7, integer=True), default=None,
                   help="files at most in each uploads folder (recordings, calibration images; default 1000)")
    s.add_argument("--uploads-max-bytes", type=number(1, 2**50, integer=True), default=None,
                   help="bytes at most in each uploads folder (default 4 GiB)")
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
        private_data_folder(args.data)      # files 0600, folders 0700 from here on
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
            from .routes.uploads import UploadQuota
            q = settings.uploads_quota
            settings.uploads_quota = UploadQuota(args.uploads_max_files or q.max_files,
                                                 args.uploads_max_bytes or q.max_bytes)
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
        from .routes.estop import estop_door
        guard.estop = estop_door(app)      # POST /estop answered at the connection (hil/server_conn.py)
        started = True
        uvicorn.run(app, host=args.host, port=args.port, log_level="warning", ws="auto",
                    http=guard.protocol_class(), backlog=limits.backlog, timeout_keep_alive=5,
                    loop="hil.server_conn:BoundedAcceptLoop")
        return 0
    finally:
        if settings is not None and settings.device_locks is not None:
            settings.device_locks.release()
        lock.release(remove_created=not started)
