"""The trial manager: trials in background threads (hardware) or child
processes (fallback, replay), their records in the store as they happen, and
the controls (start, stop, e-stop, goal change, robot failure).

* **hardware**: wall clock at the lab's tick rate, the configured pose source
  (:mod:`hil.sources.factory`) and one e-puck link per configured robot, in a thread
  of the server process.  At most one at a time.
* **fallback**: the pymunk plant in simulated time (or paced to wall time by
  ``realtime_factor``) in a ``spawn`` child process, so it never holds the
  server's GIL while a hardware trial ticks; its ticks come back through a
  queue and its controls go down a pipe.  The child e-stops itself when the
  pipe breaks (server killed).
* **replay**: the controller against the poses of a recorded trial (or an
  uploaded Motive CSV), commands to nowhere, in a child process as well.

Every tick: the pose row goes to the trial's ``poses.csv`` (MotiveCsvWriter,
flushed per row), the metrics row is committed to SQLite, then the status is
published (WebSocket); what a client has seen is already on disk.  In hardware
mode a writer thread does this (:mod:`hil.tick_writer`), so a stalled store
never delays the robots' commands.
"""
from __future__ import annotations

import math
import multiprocessing as mp
import queue
import threading
import time
import traceback
from dataclasses import fields as dc_fields, replace
from pathlib import Path
from typing import Callable

import numpy as np

from .lab_config import LabConfig
from .store import Store, StoreError, describe_storage_error
from .tick_writer import TickWriter

MODES = ("hardware", "fallback", "replay")
MAX_CHILD_TRIALS = 3          # fallback / replay processes at once (2-core lab PCs)
WRITER_DRAIN_S = 30.0         # how long a hardware trial's end waits for its queued tick rows
FINAL_STATES = ("finished", "stopped", "estopped", "failed", "aborted")
MAX_SLEEP_SLICE_S = 0.05      # a paced tick sleeps in slices this long, watching for stop


def displayed_state(row_state: str, live_state: str | None) -> str:
    """A trial's state for clients: the stored row's once it is final (it then
    holds the summary and error too), else the live handle's, which may be a
    step ahead ("starting").  Read ``live_state`` before the row: the handle
    changes only after its row is written."""
    return row_state if live_state is None or row_state in FINAL_STATES else live_state


class ManagerError(Exception):
    status = 400

    def __init__(self, message: str):
        super().__init__(message)
        self.message = message


class NotFound(ManagerError):
    status = 404


class Conflict(ManagerError):
    status = 409


class Invalid(ManagerError):
    status = 422


class Unavailable(ManagerError):
    status = 503


# ----------------------------------------------------------------- requests
# the request models live with the server's other models (hil.api_models)
from .api_models import ControllerRequest, ObjectRequest, TrialRequest, XY  # noqa: E402,F401


def build_scenario(req: TrialRequest, cfg: LabConfig | None):
    """The :class:`~hil.scenarios.Scenario` of a request (Invalid on bad input)."""
    from .grf_controller import GRFParams
    from .model import ObjectSpec
    from .scenarios import ScenarioError, get_scenario, lab_world, list_scenarios

    name = req.scenario or "real-robot"
    if name not in list_scenarios():
        raise Invalid(f"scenario: unknown scenario {name!r}; known: {', '.join(list_scenarios())}")
    try:
        scn = get_scenario(name)
        kw: dict = {}
        if req.mode == "hardware":
            if cfg is None or not cfg.robots:
                raise Invalid("mode hardware: the lab configuration has no robots")
            if cfg.pose_source.kind == "none":
                raise Invalid("mode hardware: the lab configuration has no pose source")
            names = req.robot_names or [r.name for r in cfg.robots]
            known = {r.name for r in cfg.robots}
            bad = [n for n in names if n not in known]
            if bad or len(set(names)) != len(names):
                raise Invalid(f"robot_names: {bad or names} are not distinct configured robots "
                              f"(configured: {sorted(known)})")
            # the lab's arena, object, mapping, robot spec and goal / waypoints
            # (the request's goal / waypoints, below, come first)
            kw.update(lab_world(cfg, names))
            kw["n_robots"] = len(names)
        elif req.robots is not None:
            kw["n_robots"] = req.robots
        if req.object is not None:
            ob = req.object
            kw["obj"] = ObjectSpec.make(ob.shape, _size(ob.shape, ob.size), ob.mass_kg, ob.friction,
                                        ob.vertices)
            kw["object_pose"] = tuple(ob.pose)
        if req.waypoints:
            kw["goals"] = tuple((float(x), float(y)) for x, y in req.waypoints)
        elif req.goal is not None:
            kw["goals"] = ((float(req.goal[0]), float(req.goal[1])),)
        ctrl = req.controller.overrides()
        if cfg is not None and cfg.controller.profile is not None:
            ctrl.setdefault("profile", cfg.controller.profile)     # the lab's default profile
        if ctrl:
            known_p = {f.name for f in dc_fields(GRFParams)}
            for k in ctrl:
                if k not in known_p:
                    raise Invalid(f"controller.{k}: not a controller parameter (known: {sorted(known_p)})")
            try:
                kw["params"] = scn.params.with_(**ctrl)             # a profile brings its constants
            except (TypeError, ValueError) as e:
                raise Invalid(f"controller: {e}") from None
        if req.max_time_s is not None:
            kw["max_time_s"] = float(req.max_time_s)
        scn = replace(scn, **kw)
    except (ScenarioError, ValueError, TypeError) as e:
        if isinstance(e, ManagerError):
            raise
        raise Invalid(f"scenario: {e}") from None
    if scn.params.keep_index > scn.params.n_proposals:
        raise Invalid(f"controller.keep_from: {scn.params.keep_from} keeps no sample of a chain of "
                      f"{scn.params.n_proposals + 1}")
    outline = np.asarray(scn.obj.outline, float)
    if not np.isfinite(outline).all() or _area(outline) < 1e-6:
        raise Invalid("object: the outline must have a positive area (at least 1e-6 m^2)")
    for g in scn.goals:
        if not all(map(math.isfinite, g)) or not scn.arena.contains(*g):
            raise Invalid(f"goal: {g} lies outside the {scn.arena.width_m} x {scn.arena.height_m} m arena")
    x, y, yaw = scn.object_pose
    if not all(map(math.isfinite, (x, y, yaw))) or not scn.arena.contains(x, y):
        raise Invalid(f"object.pose: {scn.object_pose} lies outside the arena")
    return scn


def _area(outline: np.ndarray) -> float:
    x, y = outline[:, 0], outline[:, 1]
    return abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))) / 2.0


def _size(shape, size):
    if size is None:
        if shape == "polygon":
            return None
        raise Invalid("object.size: required for shape " + shape)
    if any(not (0 < s <= 100) for s in size):
        raise Invalid("object.size: sizes must be in (0, 100] m")
    if shape == "rectangle":
        if len(size) != 2:
            raise Invalid("object.size: a rectangle needs [width, height]")
        return size
    return size[0]


# --------------------------------------------------------------------- hub
class Hub:
    """Thread-safe publish -> asyncio subscribers (the WebSocket fan-out)."""

    def __init__(self):
        self.loop = None
        self.subscribers: set = set()

    def publish(self, msg: dict) -> None:
        loop = self.loop
        if loop is None or not self.subscribers:
            return
        try:
            loop.call_soon_threadsafe(self._fan, msg)
        except RuntimeError:
            pass

    def _fan(self, msg):
        for q in list(self.subscribers):
            if q.full():
                try:
                    q.get_nowait()
                except Exception:
                    pass
            q.put_nowait(msg)


# ------------------------------------------------------------- the handles
def _percentiles_ms(xs) -> dict:
    if not xs:
        return {"n": 0, "p50_ms": None, "p99_ms": None, "max_ms": None}
    a = np.asarray(xs) * 1e3
    return {"n": int(a.size), "p50_ms": float(np.percentile(a, 50)),
            "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}


class TrialHandle:
    def __init__(self, manager: "TrialManager", trial_id: int, req: TrialRequest, scn, cfg, out_dir: Path,
                 robot_names: list[str]):
        self.m, self.id, self.req, self.scn, self.cfg = manager, trial_id, req, scn, cfg
        self.mode = req.mode
        self.dir = out_dir
        self.robot_names = robot_names
        self.state = "created"
        self.ticks = 0
        self.status: dict = {}
        self.csv = None
        self.runner = None
        self.io = None
        self.clock = None
        self.thread: threading.Thread | None = None
        self.proc = None
        self.ctrl = None
        self._prev_obj = None
        self._last_pub = 0.0
        self.estop_requested = threading.Event()
        self.extra: dict = {}
        self.lock = threading.Lock()
        self.store_error: str | None = None   # the first write the store refused
        self.final: dict | None = None        # ended_by / error / summary once ended (the row may lack them)
        self.latest = None           # hardware: the pose reader (for the health panel)

    # records ------------------------------------------------------------
    def open_csv(self, bodies: list[str]):
        from .sources.motive_csv import MotiveCsvWriter
        self.csv = MotiveCsvWriter(self.dir / "poses.csv", bodies + ["object"], take_name=f"trial-{self.id}",
                                   frame_rate_hz=10.0, line_ending="\n")

    def record_ticks(self, items: list[tuple[dict, object]], publish_every_s: float = 0.0) -> None:
        """Write each (status, frame) to the CSV and the store, then publish."""
        rows = []
        for status, frame in items:
            if frame is not None and self.csv is not None:
                try:
                    self.csv.write_frame(frame)
                except OSError as e:
                    raise StoreError(f"poses.csv: {describe_storage_error(e)}") from None
            ob = status.get("object")
            speed = None
            if ob is not None:
                if self._prev_obj is not None and status["t"] > self._prev_obj[0]:
                    p = self._prev_obj
                    speed = math.hypot(ob[0] - p[1], ob[1] - p[2]) / (status["t"] - p[0])
                self._prev_obj = (status["t"], ob[0], ob[1])
            rows.append(Store.metric_row(self.id, self.ticks, status, speed))
            self.ticks += 1
        self.m.store.add_metrics(rows)
        from .trial import TrialRunner
        for status, _ in items:              # link / pose / hold events of the tick (hil/trial.py)
            for e in status.get("events") or ():
                self.m.store.event(self.id, TrialRunner.event_text(e), e.get("t"))
        if items:
            st = dict(items[-1][0])
            st["tick"] = self.ticks - 1
            self.status = st
            now = time.monotonic()
            if now - self._last_pub >= publish_every_s:
                self._last_pub = now
                self.publish_status()

    def publish_status(self) -> None:
        st = self.status
        if st and self.m.hub.subscribers:
                msg = {"type": "tick", "trial": self.id, "mode": self.mode, **_jsonable(st)}
                ob = st.get("object")
                if ob is not None and all(v is not None and math.isfinite(v) for v in ob):
                    from .model import transform
                    msg["outline"] = transform(self.scn.obj.outline, *ob).round(4).tolist()
                msg["arena"] = [self.scn.arena.width_m, self.scn.arena.height_m]
                msg["scene"] = self.scene()
                self.m.hub.publish(msg)

    _scene = None

    def scene(self) -> dict:
        """What the status page draws beside the ticks: waypoints and obstacles."""
        if self._scene is None:
            self._scene = {"waypoints": [list(map(float, g)) for g in self.scn.goals],
                           "obstacles": [np.round(o, 4).tolist() for o in self.scn.arena.obstacles],
                           "robot_names": list(self.robot_names or [])}
        return self._scene

    def set_state(self, state: str, **f) -> None:
        """The row first: a reader that sees the new state here finds its
        summary and error in the row (TrialManager.status).  Never raises: a
        store that refuses the write (disk full) must not keep the trial
        "running" in memory; the handle keeps what the row could not."""
        if state in FINAL_STATES:
            self.final = {k: f.get(k) for k in ("ended_by", "error", "summary")}
        try:
            self.m.store.set_state(self.id, state, **f)
        except StoreError as e:
            self._store_failed(e)
        self.state = state
        self.m.hub.publish({"type": "state", "trial": self.id, "state": state})

    def event(self, text: str) -> None:
        """Log an event; never raises (a full disk must not block a stop)."""
        try:
            self.m.store.event(self.id, text, self.status.get("t"))
        except StoreError as e:
            self._store_failed(e)

    def _store_failed(self, e: Exception) -> None:
        if self.store_error is None:
            self.store_error = str(e)
            import logging
            logging.getLogger(__name__).error("trial %s: %s", self.id, e)

    # controls -----------------------------------------------------------
    def stop(self, reason="stopped"):
        if self.runner is not None:
            self.runner.stop(reason)
        if self.ctrl is not None:
            self._send(("stop", reason))
        self.extra.setdefault("stop_requested", reason)

    def estop(self):
        self.estop_requested.set()
        t0 = time.monotonic()
        if self.io is not None and hasattr(self.io, "estop"):
            self.io.estop()          # latched stop on every link, returns at once
        if self.runner is not None:
            self.runner.stop("estop")
        if self.ctrl is not None:
            self._send(("estop", None))
        self.extra["estop_at_tick"] = self.ticks
        self.extra["estop_wall"] = t0

    def change_goal(self, goal):
        if self.runner is not None:
            self.runner.change_goal(goal)
        elif self.ctrl is not None:
            self._send(("goal", tuple(goal)))

    def fail_robot(self, i):
        if self.runner is not None:
            self.runner.fail_robot(i)
        elif self.ctrl is not None:
            self._send(("fail", int(i)))

    def _send(self, msg):
        with self.lock:
            try:
                self.ctrl.send(msg)
            except (OSError, ValueError, BrokenPipeError):
                pass

    def live(self) -> dict:
        d = {"tick": self.ticks, "status": _jsonable(self.status)}
        if self.clock is not None and hasattr(self.clock, "jitter_s"):
            d["tick_jitter"] = _percentiles_ms(list(self.clock.jitter_s))
        if self.io is not None and hasattr(self.io, "health"):
            try:
                d["links"] = _jsonable(self.io.health())
            except Exception:
                pass
        return d


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    return x


# ------------------------------------------------------- child (fallback)
class PacedSimClock:
    """Simulated time in lockstep with the plant, paced to wall time x factor."""

    def __init__(self, period_s, advance, factor: float | None,
                 interrupted: Callable[[], bool] | None = None):
        from .clock import SimClock
        self._sim = SimClock(period_s, advance)
        self.period_s = period_s
        self.factor = factor
        # polled while a tick sleeps: a stop ends the wait at once, so the
        # loop sees it within one slice whatever the factor
        self.interrupted = interrupted or (lambda: False)
        self._t0 = time.monotonic()

    simulated = True

    def now(self):
        return self._sim.now()

    def tick(self):
        self._sim.tick()
        if self.factor:
            deadline = self._t0 + self._sim.now() / self.factor
            while not self.interrupted():
                delay = deadline - time.monotonic()
                if delay <= 0:
                    break
                time.sleep(min(delay, MAX_SLEEP_SLICE_S))


class NullIO:
    """Replay: commands go nowhere (kept for the record)."""

    def __init__(self, n):
        self.n = n
        self.last = np.zeros((n, 2))

    def command(self, steps):
        self.last = np.asarray(steps)

    def stop_all(self):
        self.last = np.zeros((self.n, 2))

    def lost(self):
        return np.zeros(self.n, bool)

    def close(self):
        pass


def live_rerun_target(req: TrialRequest) -> tuple[str, int] | None:
    """Where a trial serves its live rerun stream: loopback, a free port; None when off."""
    on = req.live_rerun if req.live_rerun is not None else (req.mode == "hardware" or bool(req.realtime_factor))
    if not on:
        return None
    from .recording import free_loopback_port
    return ("127.0.0.1", free_loopback_port())


def _frame_msg(frame):
    return (frame.t, frame.index, {k: (b.x, b.y, b.yaw, b.valid) for k, b in frame.bodies.items()})


def watch_parent(parent_pid: int | None, on_gone: Callable[[], None], every_s: float = 0.2,
                 grace_s: float = 5.0) -> threading.Thread | None:
    """In a child process: when ``parent_pid`` is no longer the parent (it
    died; the child was re-parented), call ``on_gone`` and, if the process is
    still alive ``grace_s`` later, exit it."""
    import os
    if not parent_pid:
        return None

    def run():
        while os.getppid() == parent_pid:
            time.sleep(every_s)
        try:
            on_gone()
        finally:
            time.sleep(grace_s)
            os._exit(3)
    t = threading.Thread(target=run, name="watch-parent", daemon=True)
    t.start()
    return t


def child_main(spec: dict, out_q, ctrl) -> None:
    """Entry point of a fallback / replay child process (spawn)."""
    from .trial import TrialOptions, TrialRunner
    try:
        scn = spec["scenario"]
        opts = TrialOptions(seed=spec["seed"], max_time_s=spec.get("max_time_s"),
                            record_path=Path(spec["record_path"]) if spec.get("record_path") else None,
                            live_rerun=tuple(spec["live_rerun"]) if spec.get("live_rerun") else None)
        closers = []
        plant = None
        if spec["mode"] == "fallback":
            from sim_fallback.plant import PlantSettings

            from .fallback import DirectPlantIO, build_plant, with_constants
            scn, settings = with_constants(scn, PlantSettings(), spec.get("plant") or {})
            plant = build_plant(scn, spec["seed"], settings)
            if spec["link"] == "direct":
                io = DirectPlantIO(plant)
            else:
                from .link_io import open_fallback_links
                io = open_fallback_links(plant, "loopback", "epuck1-binary", lockstep=True)
            closers.append(io.close)
            from .fallback import control_period_s
            clock = PacedSimClock(control_period_s(scn), plant.step, spec.get("realtime_factor"))
            names = [f"r{i}" for i in range(scn.n_robots)]
            last = {}

            def frames():
                f = plant.frame(names)
                last["f"] = f
                return f
        else:
            from .sources.motive_csv import MotiveCsvSource
            from .sources.base import BodyMap
            bm = spec.get("body_map")
            src = MotiveCsvSource(spec["replay_csv"], include_bones=bool(bm))
            closers.append(src.close)
            it = iter(src) if not bm else map(BodyMap.from_dict(bm).apply, src)
            names = spec["robot_names"]
            io = NullIO(len(names))
            clock = PacedSimClock(0.1, None, spec.get("realtime_factor"))
            last = {}
            state = {"t0": None, "next": None, "end": False}
            runner_ref = {}

            def frames():
                now = clock.now()
                f = last.get("f")
                while True:
                    nxt = state["next"] or next(it, None)
                    state["next"] = None
                    if nxt is None:
                        if not state["end"] and "r" in runner_ref:
                            state["end"] = True
                            runner_ref["r"].stop("end of recording")
                        break
                    if state["t0"] is None:
                        state["t0"] = nxt.t
                    if nxt.t - state["t0"] > now + 1e-9:
                        state["next"] = nxt
                        break
                    f = nxt
                if f is None:
                    from .model import Frame
                    f = Frame(now, {})
                last["f"] = f
                return f
        runner = TrialRunner(scn, frames, io, clock, opts, robot_names=names)
        clock.interrupted = runner.stopping
        if spec["mode"] == "replay":
            runner_ref["r"] = runner
        if runner.live_rerun_url:
            out_q.put(("live", runner.live_rerun_url, None))
        info = {}

        def on_tick(status):
            out_q.put(("tick", status, _frame_msg(last["f"])))
        runner.on_tick = on_tick

        def control():
            while True:
                try:
                    op, arg = ctrl.recv()
                except (EOFError, OSError):
                    op, arg = "estop", "server gone"
                if op == "estop":
                    info["estop_plant_t"] = plant.time_s if plant is not None else clock.now()
                    info["estop_tick_t"] = clock.now()
                    runner.stop("estop")
                    if isinstance(io, (NullIO,)) or type(io).__name__ == "DirectPlantIO":
                        io.stop_all()
                    return
                if op == "stop":
                    runner.stop(arg or "stopped")
                    return
                if op == "goal":
                    runner.change_goal(arg)
                elif op == "fail":
                    try:
                        runner.fail_robot(arg)
                    except ValueError:
                        pass
        threading.Thread(target=control, daemon=True).start()

        def parent_gone():
            # the server died without closing the pipe (or it is held open):
            # stop the robots and end; never outlive the server for long
            info["parent_gone"] = True
            runner.stop("estop")
            try:
                io.stop_all()
            except Exception:
                pass
        watch_parent(spec.get("parent_pid"), parent_gone)
        out_q.put(("running", None, None))
        try:
            result = runner.run()
        finally:
            for c in closers:
                try:
                    c()
                except Exception:
                    pass
        summary = result.summary()
        if plant is not None:
            info["final_plant_t"] = plant.time_s
            info["final_commands_zero"] = bool(np.all(plant._commands == 0))
            if "estop_plant_t" in info:
                info["estop_latency_ticks"] = round((plant.time_s - info["estop_plant_t"]) / 0.1, 3)
        summary["process"] = info
        if spec.get("plant"):
            summary["plant"] = spec["plant"]
        out_q.put(("done", _jsonable(summary), None))
    except BaseException as e:
        out_q.put(("error", f"{type(e).__name__}: {e}", traceback.format_exc()))


def _error_text(e: Exception) -> str:
    if isinstance(e, StoreError):
        return f"recording failed: {e}"
    return f"{type(e).__name__}: {e}"


def _end_child(proc, out_q, timeout_s: float = 5.0) -> None:
    """Wait for a trial child to exit, reading its queue meanwhile (a child
    cannot exit while its queue's pipe is full), then terminate / kill it."""
    deadline = time.monotonic() + timeout_s
    while proc.is_alive() and time.monotonic() < deadline:
        try:
            out_q.get(timeout=0.05)
        except (queue.Empty, OSError, EOFError, ValueError):
            pass
        except Exception:
            pass
    for end in (proc.terminate, proc.kill):
        if not proc.is_alive():
            break
        end()
        proc.join(2.0)
    proc.join(0.1)


# ------------------------------------------------------------------ manager
RESET_SEEN_TIMEOUT_S = 5.0    # after a twin reset: how long a trial waits for a frame showing it
RESET_SEEN_TOLERANCE_M = 0.05


def wait_reset_seen(latest, reset: dict, kind: str = "pose",
                    timeout_s: float = RESET_SEEN_TIMEOUT_S, tol_m: float = RESET_SEEN_TOLERANCE_M):
    """After a lab-twin reset, the frame a trial may start from: one whose object
    is within ``tol_m`` of where the twin's answer says it put it.  A frame from
    before the reset (a camera frame rendered before it, a datagram still on its
    way) shows the object where the last trial left it, e.g. at the goal: the
    trial would "deliver" in 0.0 s.  RuntimeError when no such frame comes in
    ``timeout_s``; a twin whose answer gives no object pose is not checked."""
    obj = reset.get("object") if isinstance(reset, dict) else None
    try:
        ox, oy = float(obj[0]), float(obj[1])
    except (TypeError, ValueError, IndexError, KeyError):
        return latest.newest()
    if not (math.isfinite(ox) and math.isfinite(oy)):
        return latest.newest()

    def off(f):
        b = f.bodies.get("object")
        if b is None or not b.valid or not (math.isfinite(b.x) and math.isfinite(b.y)):
            return None
        return math.hypot(b.x - ox, b.y - oy)

    f = latest.wait_for(lambda f: (off(f) is not None and off(f) <= tol_m), timeout_s)
    if f is not None:
        return f
    last = latest.newest()
    d = off(last) if last is not None else None
    where = (f"{d:.2f} m from where the twin put it ({ox:.2f}, {oy:.2f})" if d is not None
             else "no object at all")
    raise RuntimeError(f"the {kind} source still shows {where} {timeout_s:.0f} s after the lab twin reset: "
                       "a pose from before the reset, not starting the trial")


class TrialManager:
    def __init__(self, store: Store, data_dir: Path, get_config: Callable[[], LabConfig], hub: Hub | None = None,
                 robots_busy: Callable[[], str | None] | None = None,
                 estop_hooks: tuple[Callable[[], tuple[list, set]], ...] = ()):
        self.store, self.data_dir, self.get_config = store, Path(data_dir), get_config
        self.hub = hub or Hub()
        self.handles: dict[int, TrialHandle] = {}
        self._lock = threading.Lock()
        self._ctx = mp.get_context("spawn")
        from .live_health import StandbyMonitor
        self.standby = StandbyMonitor(get_config)   # links + pose source for the health panel while idle
        # Robots driven outside trials (the server's calibration jobs):
        # ``robots_busy()`` says why a hardware trial may not start now (None:
        # it may); each e-stop hook latches a stop on the links it drives
        # through and returns (what it hit, the robot names it holds).
        self.robots_busy: Callable[[], str | None] = robots_busy or (lambda: None)
        self.estop_hooks: tuple[Callable[[], tuple[list, set]], ...] = tuple(estop_hooks)

    def health(self) -> dict:
        """The status page's ``health`` message (:mod:`hil.live_health`)."""
        from .live_health import health_message
        return health_message(self)

    def trial_dir(self, trial_id: int) -> Path:
        return self.data_dir / "trials" / str(int(trial_id))

    def uploads_dir(self) -> Path:
        return self.data_dir / "uploads"

    # ---------------------------------------------------------- lifecycle
    def recover(self) -> dict:
        """After a crash: abort trials and jobs left running; stop every
        configured robot when any was (a calibration job drives robots too,
        and the firmware has no watchdog: a robot keeps its last command)."""
        jobs_left: list = []
        try:
            jobs_left = self.store.active_jobs()
            left = self.store.abort_left_running()
        except StoreError as e:
            # the records cannot be fixed now; the robots can still be stopped
            left, err = None, str(e)
        out = {"aborted": [t["id"] for t in left or ()], "aborted_jobs": [j["id"] for j in jobs_left],
               "stopped": {}}
        if left is None:
            out["error"] = err
        if left or jobs_left or left is None:
            from .links import stop_robots
            robots = self.get_config().robots
            out["stopped"] = stop_robots(robots) if robots else {}
            for t in left or ():
                try:
                    self.store.event(t["id"], f"stop sent to configured robots: {out['stopped']}")
                except StoreError:
                    pass
            for j in jobs_left:
                try:
                    self.store.update_job(j["id"], message="server restarted: aborted; stop sent to "
                                                           f"configured robots: {out['stopped']}")
                except StoreError:
                    pass
        return out

    def shutdown(self, timeout_s: float = 5.0) -> None:
        self.standby.close()
        hs = [h for h in self.handles.values() if h.state in ("created", "starting", "running")]
        for h in hs:
            h.stop("server shutdown")
        deadline = time.monotonic() + timeout_s
        for h in hs:
            if h.thread is not None:
                h.thread.join(max(0.1, deadline - time.monotonic()))
        for h in list(self.handles.values()):      # no trial child outlives the server
            if h.proc is not None:
                h.proc.join(max(0.1, deadline - time.monotonic()))
                for end in (h.proc.terminate, h.proc.kill):
                    if not h.proc.is_alive():
                        break
                    end()
                    h.proc.join(2.0)

    # ---------------------------------------------------------------- API
    def create(self, req: TrialRequest) -> int:
        cfg = self.get_config()
        scn = build_scenario(req, cfg)
        names = None
        replay_csv = None
        if req.mode == "hardware":
            names = req.robot_names or [r.name for r in cfg.robots]
        elif req.mode == "fallback":
            names = [f"r{i}" for i in range(scn.n_robots)]
        else:
            if (req.replay_of is None) == (req.recording is None):
                raise Invalid("replay: give exactly one of replay_of (a trial id) or recording (an upload)")
            if req.replay_of is not None:
                src = self.store.trial(req.replay_of)
                if src is None:
                    raise Invalid(f"replay_of: no trial {req.replay_of}")
                replay_csv = self.trial_dir(req.replay_of) / "poses.csv"
            else:
                replay_csv = self.uploads_dir() / req.recording
            if not replay_csv.is_file():
                raise Invalid(f"replay: no pose recording at {replay_csv.name}")
            from .replay import ReplayError, plan_replay
            from .sources.motive_csv import MotiveCsvError
            try:   # the same checks as `hil replay --map` (names, roles, poses inside the arena)
                plan = plan_replay(replay_csv, req.body_map, scn.arena, identity="all")
            except (ReplayError, MotiveCsvError) as e:
                raise Invalid(f"replay: {e}".replace(str(replay_csv.parent) + "/", "")) from None
            names = plan.robots
            scn = replace(scn, n_robots=len(names))
        record = req.model_dump(mode="json")
        if req.start:
            with self._lock:
                self._check_slot(req.mode)      # refused before any row is written
        try:
            tid = self.store.create_trial(req.mode, record)
        except StoreError as e:
            raise Unavailable(f"cannot record a new trial: {e}") from None
        d = self.trial_dir(tid)
        h = TrialHandle(self, tid, req, scn, cfg, d, names)
        h.extra["replay_csv"] = str(replay_csv) if replay_csv else None
        try:
            d.mkdir(parents=True, exist_ok=True)
            self.store.event(tid, f"created ({req.mode}, scenario {scn.name}, {scn.n_robots} robots)")
        except (OSError, StoreError) as e:
            self._forget(tid)
            raise Unavailable(f"cannot record a new trial: {describe_storage_error(e)}") from None
        with self._lock:
            self.handles[tid] = h
        if req.start:
            try:
                self.start(tid)
            except Conflict:
                # another request took the slot since the check: leave no row
                with self._lock:
                    self.handles.pop(tid, None)
                self._forget(tid)
                raise
        return tid

    def _forget(self, tid: int) -> None:
        try:
            self.store.delete_trial(tid)
        except StoreError:
            pass
        import shutil
        shutil.rmtree(self.trial_dir(tid), ignore_errors=True)

    def _check_slot(self, mode: str) -> None:
        """Conflict unless a trial of ``mode`` may start now (caller holds the lock)."""
        if mode != "hardware":
            n = sum(1 for o in self.handles.values() if o.mode != "hardware" and o.state in ("starting", "running"))
            if n >= MAX_CHILD_TRIALS:
                raise Conflict(f"{n} fallback/replay trials are running (at most {MAX_CHILD_TRIALS})")
        else:
            other = self.running_hardware()
            if other is not None:
                raise Conflict(f"hardware trial {other.id} is {other.state}: "
                               "only one hardware trial may run at a time")
            busy = self.robots_busy()
            if busy:
                raise Conflict(busy)

    def start_robot_job(self, start: Callable[[Callable[[], None]], int]) -> int:
        """Start something that drives the configured robots outside a trial
        (``start(on_end)``, e.g. a robots calibration job), unless a hardware
        trial runs or is starting or the robots are busy: checked under the
        lock a trial's start holds while it claims the slot, so the two never
        both get the robots.  The health panel's standby links let go of the
        ports first, for the job's whole run (``on_end`` gives them back)."""
        self.standby.release()
        try:
            with self._lock:
                hw = self.running_hardware()
                if hw is not None:
                    raise Conflict(f"hardware trial {hw.id} is {hw.state}: the robots are busy")
                busy = self.robots_busy()
                if busy:
                    raise Conflict(busy)
                return start(self.standby.resume)
        except BaseException:
            self.standby.resume()
            raise

    def handle(self, trial_id: int) -> TrialHandle:
        h = self.handles.get(trial_id)
        if h is None:
            if self.store.trial(trial_id) is None:
                raise NotFound(f"no trial {trial_id}")
            raise Conflict(f"trial {trial_id} is not active (ended, or from before a restart)")
        return h

    def running_hardware(self) -> TrialHandle | None:
        for h in self.handles.values():
            if h.mode == "hardware" and h.state in ("starting", "running"):
                return h
        return None

    def start(self, trial_id: int) -> None:
        h = self.handle(trial_id)
        with self._lock:
            if h.state != "created":
                raise Conflict(f"trial {trial_id} is {h.state}, not created")
            self._check_slot(h.mode)
            h.state = "starting"
        if h.mode == "hardware":
            self.standby.release()    # the trial opens the ports itself; resumed in _finish
        h.set_state("starting", started_at=time.time())
        target = self._run_hardware if h.mode == "hardware" else self._run_child
        h.thread = threading.Thread(target=target, args=(h,), name=f"trial-{trial_id}", daemon=True)
        h.thread.start()

    def _active(self, trial_id) -> TrialHandle:
        h = self.handle(trial_id)
        if h.state not in ("starting", "running"):
            raise Conflict(f"trial {trial_id} is {h.state}, not running")
        return h

    def stop(self, trial_id: int) -> None:
        h = self.handle(trial_id)
        if h.state == "created":
            h.set_state("stopped", ended_at=time.time(), ended_by="stopped before start")
            return
        if h.state not in ("starting", "running"):
            raise Conflict(f"trial {trial_id} is {h.state}, not running")
        h.stop("stopped")              # first: the event below may wait on a slow disk
        h.event("stop requested")

    def change_goal(self, trial_id: int, goal) -> None:
        h = self._active(trial_id)
        if not h.scn.arena.contains(*goal):
            raise Invalid(f"goal: {tuple(goal)} lies outside the arena")
        h.event(f"goal change requested: {tuple(goal)}")
        h.change_goal(goal)

    def fail_robot(self, trial_id: int, i: int) -> None:
        h = self._active(trial_id)
        if not 0 <= i < h.scn.n_robots:
            raise Invalid(f"robot: index {i} out of range 0..{h.scn.n_robots - 1}")
        h.event(f"robot {i} failure requested")
        h.fail_robot(i)

    def estop_all(self) -> dict:
        """E-stop every active trial at once (hardware: latched stop on every link)."""
        t0 = time.monotonic()
        hit = []
        for h in list(self.handles.values()):
            if h.state in ("starting", "running"):
                h.estop()
                hit.append(h.id)
        jobs, held = [], set()
        for hook in list(self.estop_hooks):   # calibration jobs: cancelled, stop latched on their links
            try:
                j, names = hook()
            except Exception:
                continue
            jobs += list(j)
            held |= set(names)
        for h in list(self.handles.values()):
            if h.id in hit:
                h.event("E-STOP")      # never raises: the e-stop answers whatever the disk
        idle_stop = bool(held)
        if self.running_hardware() is None:
            self.standby.estop()      # latched stop on the health panel's open links, at once
            # a job's robots are stopped by its own latched links: a second
            # connection to their ports would race those links' replies
            robots = [r for r in self.get_config().robots if r.name not in held]
            if robots:
                from .links import stop_robots

                def stop_idle():
                    self.standby.release()     # free the ports, then stop every robot afresh
                    try:
                        stop_robots(robots)
                    finally:
                        self.standby.resume()
                threading.Thread(target=stop_idle, daemon=True).start()
                idle_stop = True
        return {"trials": hit, "calibrations": jobs, "configured_robots_stop_sent": idle_stop,
                "handled_in_ms": (time.monotonic() - t0) * 1e3}

    def status(self, trial_id: int) -> dict:
        h = self.handles.get(trial_id)
        live_state = h.state if h is not None else None   # before the row: set_state writes the row first
        rec = self.store.trial(trial_id)
        if rec is None:
            raise NotFound(f"no trial {trial_id}")
        out = {"id": rec["id"], "mode": rec["mode"], "state": displayed_state(rec["state"], live_state),
               "created_at": rec["created_at"],
               "started_at": rec["started_at"], "ended_at": rec["ended_at"], "ended_by": rec["ended_by"],
               "error": rec["error"], "request": rec["request"], "summary": rec["summary"],
               "ticks": self.store.tick_count(trial_id) if h is None else h.ticks,
               "robot_names": h.robot_names if h else None, "live": None,
               "files": {k: (self.trial_dir(trial_id) / f).is_file()
                         for k, f in (("poses_csv", "poses.csv"), ("recording_rrd", "trial.rrd"))}}
        if h is not None:
            out["live"] = h.live()
            if live_state in FINAL_STATES and rec["state"] not in FINAL_STATES and h.final is not None:
                out.update(h.final)     # the store refused the final row: the handle has it
            if h.store_error:
                out["store_error"] = h.store_error
            stats = h.extra.get("pose_source_stats")
            if callable(stats):
                out["pose_source"] = stats()
        out["live_rerun_url"] = (h.extra.get("live_rerun_url")
                                 if h is not None and out["state"] in ("starting", "running") else None)
        return out

    # ------------------------------------------------------------ runners
    def _finish(self, h: TrialHandle, summary: dict | None, error: str | None = None) -> None:
        if h.csv is not None:
            try:
                h.csv.close()
            except Exception:
                pass
        ended_by = (summary or {}).get("ended_by")
        if error:
            state = "failed"
        elif ended_by == "estop" or h.estop_requested.is_set():
            state = "estopped"
        elif ended_by in ("delivered", "timeout", "end of recording"):
            state = "finished"
        else:
            state = "stopped"
        if summary is not None:
            summary = dict(summary)
            summary["ticks_recorded"] = h.ticks
            if h.clock is not None and hasattr(h.clock, "jitter_s"):
                summary["tick_jitter"] = _percentiles_ms(list(h.clock.jitter_s))
            if "estop_wall" in h.extra:
                summary["estop_at_tick"] = h.extra["estop_at_tick"]
        try:
            h.publish_status()       # the last tick, whatever the throttling
        except Exception:
            pass
        # set_state and event never raise: the slot is freed whatever the disk
        h.set_state(state, ended_at=time.time(), ended_by=ended_by or ("error" if error else state),
                    summary=_jsonable(summary) if summary else None, error=error)
        h.event(f"ended: {state} ({ended_by or error})")
        if h.mode == "hardware":
            self.standby.resume()
        if summary is not None:
            import json
            try:
                (h.dir / "summary.json").write_text(json.dumps(_jsonable(summary), indent=2) + "\n")
            except OSError as e:
                h._store_failed(StoreError(f"summary.json: {describe_storage_error(e)}"))

    def _announce_live(self, h: TrialHandle, url: str | None) -> None:
        if url:
            h.extra["live_rerun_url"] = url
            h.event(f"live rerun stream: rerun --connect {url}")
            self.hub.publish({"type": "live", "trial": h.id, "live_rerun_url": url})

    def _run_hardware(self, h: TrialHandle) -> None:
        from .links import open_robot_links
        from .link_io import LinkIO
        from .clock import WallClock
        from .lab_config import wheel_calibrations
        from .sources.factory import open_lab_frames
        from .trial import TrialOptions, TrialRunner
        from .twin import reset_twin
        cfg, names = h.cfg, h.robot_names
        latest = group = io = writer = None
        summary = error = None
        try:
            robots = [cfg.robot(n) for n in names]
            reset = reset_twin(cfg)
            if reset is not None:
                h.event("lab twin reset: robots and object at their start poses")
            latest = open_lab_frames(cfg)      # opened after the reset; marker mounts applied
            latest.source.on_alert = h.event   # refused senders, a second sender: the trial's events
            h.extra["pose_source_stats"] = getattr(latest.source, "stats", None)  # rate, latency (NatNet)
            h.latest = latest
            group = open_robot_links(robots)
            io = LinkIO(group, names, lockstep=False)
            h.io = io
            if h.estop_requested.is_set():
                io.estop()
                raise RuntimeError("e-stopped while starting")
            if "stop_requested" in h.extra:
                raise RuntimeError(f"stopped while starting ({h.extra['stop_requested']})")
            if not latest.wait_first(2.0):
                rejected = getattr(latest.source, "rejected_datagrams", 0)
                why = (f" ({rejected} datagrams rejected: unsigned, wrongly signed or replayed; "
                       "check pose_source.key_file)" if rejected else "")
                raise RuntimeError(f"no poses from the {cfg.pose_source.kind} source on "
                                   f"{cfg.pose_source.host}:{cfg.pose_source.port}{why}")
            if reset is not None:
                wait_reset_seen(latest, reset, cfg.pose_source.kind)
                h.event("poses show the reset: the object is at its start pose")
            last = {}

            def frames():
                f = latest()
                last["f"] = f
                return f
            cal = wheel_calibrations(cfg, names)     # None when no robot is calibrated
            h.open_csv(names)
            opts = TrialOptions(seed=h.req.seed, max_time_s=h.scn.max_time_s,
                                stale_after_s=cfg.pose_source.stale_after_s,
                                record_path=(h.dir / "trial.rrd") if h.req.record_rrd else None,
                                live_rerun=live_rerun_target(h.req))
            runner = TrialRunner(h.scn, frames, io, None, opts, robot_names=names, calibration=cal)
            self._announce_live(h, runner.live_rerun_url)
            # rows are written by a writer thread: a stalled disk or database
            # delays the record, not the commands (hil/tick_writer.py)
            writer = TickWriter(h.record_ticks, lambda e: runner.stop(f"recording failed: {e}"),
                                name=f"trial-{h.id}-writer")
            runner.on_tick = lambda st: writer.put(st, last.get("f"))
            h.runner = runner
            if h.estop_requested.is_set():
                runner.stop("estop")
            elif "stop_requested" in h.extra:       # stopped while links were opening
                runner.stop(h.extra["stop_requested"])
            h.set_state("running")
            h.event("running")
            runner.warm_up()               # compiled kernels loaded before the clock starts
            # the wall clock starts now (the recorder's set-up above takes a while)
            runner.clock = h.clock = WallClock(1.0 / cfg.tick_rate_hz)
            result = runner.run()
            summary = result.summary()
        except Exception as e:
            error = _error_text(e)
            res = getattr(h.runner, "result", None)
            if res is not None:
                summary = res.summary()
        finally:
            if io is not None:
                io.close()            # stop to every robot, then close
            elif group is not None:
                group.close()
            if latest is not None:
                latest.close()
            if writer is not None:
                if not writer.close(WRITER_DRAIN_S):
                    error = error or f"tick recording still stalled {WRITER_DRAIN_S:.0f} s after the trial ended"
                elif writer.error:
                    error = error or f"recording failed: {writer.error}"
            self._finish(h, summary, error)

    def _run_child(self, h: TrialHandle) -> None:
        import os
        summary = error = None
        proc = None
        out_q = self._ctx.Queue()
        parent, child = self._ctx.Pipe()
        spec = {"mode": h.mode, "scenario": h.scn, "seed": h.req.seed, "max_time_s": h.scn.max_time_s,
                "parent_pid": os.getpid(),
                "record_path": str(h.dir / "trial.rrd") if h.req.record_rrd else None,
                "link": h.req.link, "realtime_factor": h.req.realtime_factor,
                "replay_csv": h.extra.get("replay_csv"), "robot_names": h.robot_names,
                "body_map": h.req.body_map,
                # the lab's fitted plant constants (``hil sim2real --fit --config``)
                "plant": h.cfg.plant.constants() if h.cfg is not None and h.cfg.plant else {},
                "live_rerun": live_rerun_target(h.req)}
        try:
            h.open_csv(h.robot_names)
            proc = self._ctx.Process(target=child_main, args=(spec, out_q, child), daemon=True,
                                     name=f"trial-{h.id}-{h.mode}")
            proc.start()
            child.close()
            h.proc, h.ctrl = proc, parent
            if h.estop_requested.is_set():
                h._send(("estop", None))
            from .model import BodyPose, Frame
            publish_every = 0.0 if h.req.realtime_factor else 0.05
            while True:
                try:
                    first = out_q.get(timeout=0.5)
                except queue.Empty:
                    if not proc.is_alive():
                        error = f"trial process exited with code {proc.exitcode}"
                        break
                    continue
                batch = [first]
                while len(batch) < 500:
                    try:
                        batch.append(out_q.get_nowait())
                    except queue.Empty:
                        break
                ticks = []
                end = None
                for kind, a, b in batch:
                    if kind == "tick":
                        t, idx, bodies = b
                        ticks.append((a, Frame(t, {k: BodyPose(*v) for k, v in bodies.items()}, idx)))
                    elif kind == "running":
                        h.set_state("running")
                        h.event("running")
                    elif kind == "live":
                        self._announce_live(h, a)
                    else:
                        end = (kind, a, b)
                h.record_ticks(ticks, publish_every)
                if end is not None:
                    if end[0] == "done":
                        summary = end[1]
                    else:
                        error = end[1]
                        h.extra["traceback"] = end[2]
                    break
        except Exception as e:
            error = _error_text(e)
        finally:
            if proc is not None:
                if error is not None:
                    h._send(("estop", None))     # the trial failed here: its robots stop now
                _end_child(proc, out_q)
            try:
                parent.close()
            except Exception:
                pass
            self._finish(h, summary, error)
