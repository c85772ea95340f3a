"""One trial the manager runs: its records (poses.csv, metrics, events,
state) as they happen, its live status, and its controls (stop, e-stop, goal,
failure) whether it runs in a thread (hardware) or a child process."""
from __future__ import annotations

import math
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .api_models import TrialRequest
from .jsonable import jsonable as _jsonable
from .store import Store, StoreError, describe_storage_error
from .trial_errors import FINAL_STATES

if TYPE_CHECKING:
    from .trial_manager import TrialManager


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
    def open_csv(self, bodies: list[str], period_s: float):
        """The trial's poses.csv: one row per tick (the stack's own recording:
        arena frame, the trial's robot names, so it replays with no map)."""
        from .sources.motive_csv import MotiveCsvWriter
        self.csv = MotiveCsvWriter(self.dir / "poses.csv", bodies + ["object"], take_name=f"trial-{self.id}",
                                   frame_rate_hz=1.0 / period_s, line_ending="\n", stack=True)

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
