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
  uploaded Motive CSV), its commands to virtual robots over the byte path, in
  a child process as well.

Every trial is built by :mod:`hil.builder` (the child's by
:mod:`hil.trial_child`); the request's scenario comes from
:mod:`hil.trial_requests`, each trial's records and controls are its
:class:`~hil.trial_handle.TrialHandle`.

Every tick: the pose row goes to the trial's ``poses.csv`` (MotiveCsvWriter,
flushed per row), the metrics row is committed to SQLite, then the status is
published (WebSocket); what a client has seen is already on disk.  In hardware
mode a writer thread does this (:mod:`hil.tick_writer`), so a stalled store
never delays the robots' commands.
"""
from __future__ import annotations

import multiprocessing as mp
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Callable

from .builder import FINISHED
from .jsonable import jsonable as _jsonable
from .lab_config import LabConfig
from .limits import robot_names
from .live_hub import Hub
from .store import Store, StoreError, describe_storage_error
from .trial_errors import FINAL_STATES, Conflict, Invalid, ManagerError, NotFound, Unavailable, displayed_state
from .trial_handle import TrialHandle, _percentiles_ms
from .trial_requests import build_scenario, live_rerun_target, request_goals
from .trial_runs import run_child, run_hardware
from .twin import wait_reset_seen

# what other modules and tests took from here before the split (one module per job now)
from .api_models import TrialRequest  # noqa: E402
from .clock import PacedSimClock  # noqa: E402
from .trial_child import child_main  # noqa: E402

__all__ = ["TrialManager", "TrialRequest", "build_scenario", "displayed_state", "wait_reset_seen", "child_main",
           "PacedSimClock", "Hub", "ManagerError", "NotFound", "Conflict", "Invalid", "Unavailable",
           "FINAL_STATES", "TrialHandle", "_jsonable", "_percentiles_ms", "live_rerun_target"]

MODES = ("hardware", "fallback", "replay")
MAX_CHILD_TRIALS = 3          # fallback / replay processes at once (2-core lab PCs)


class TrialManager:
    def __init__(self, store: Store, data_dir: Path, get_config: Callable[[], LabConfig], hub: Hub | None = None,
                 robots_busy: Callable[[], str | None] | None = None,
                 estop_hooks: tuple[Callable[[], tuple[list, set]], ...] = ()):
        self.store, self.data_dir, self.get_config = store, Path(data_dir), get_config
        self.hub = hub or Hub()
        self.handles: dict[int, TrialHandle] = {}
        self._lock = threading.Lock()
        self._ctx = mp.get_context("spawn")
        from .held_links import HeldLinks
        from .live_health import StandbyMonitor
        # the configured robots' links, opened once and held (hil/held_links.py): e-stop, ping, health,
        # calibration jobs and hardware trials all use them
        self.links = HeldLinks(get_config)
        self.standby = StandbyMonitor(get_config, self.links)   # + the pose source for the health panel
        # bumped by every e-stop, under the lock: a start whose request came before an e-stop
        # (it read an older generation) never drives (issue 21 item 6)
        self.estop_gen = 0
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
            robots = self.get_config().robots
            out["stopped"] = self.links.stop_all() if robots else {}    # the held links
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
        hs = [h for h in list(self.handles.values()) if h.state in ("created", "starting", "running")]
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
        self.links.close()                          # stop to every robot, then close the ports

    # ---------------------------------------------------------------- API
    def create(self, req: TrialRequest, estop_gen: int | None = None) -> int:
        """A new trial (started with ``req.start``).  ``estop_gen``: the e-stop
        generation when the request arrived (:meth:`start`)."""
        gen = self.estop_gen if estop_gen is None else estop_gen
        cfg = self.get_config()
        scn = build_scenario(req, cfg)
        names = None
        replay_csv = plan = None
        if req.mode == "hardware":
            names = req.robot_names or [r.name for r in cfg.robots]
        elif req.mode == "fallback":
            names = robot_names(scn.n_robots)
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
            from .builder import plan_recording
            from .replay import ReplayError
            from .sources.motive_csv import MotiveCsvError
            # the same checks and world as `hil replay` (names, roles, poses inside the arena; with a
            # configured lab: its arena, object, goal, floor transform and body map)
            lab = cfg if cfg is not None and cfg.robots else None
            try:
                plan, scn = plan_recording(replay_csv, scn, lab, req.body_map, identity="all")
            except (ReplayError, MotiveCsvError) as e:
                raise Invalid(f"replay: {e}".replace(str(replay_csv.parent) + "/", "")) from None
            goals = request_goals(req)      # the request's goal before the lab's
            if lab is not None and goals:
                if not all(scn.arena.contains(*g) for g in goals):
                    raise Invalid(f"goal: {goals} lies outside the lab's arena")
                scn = replace(scn, goals=goals)
            names = plan.robots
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
        h.extra["replay"] = plan if replay_csv else None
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
                self.start(tid, gen)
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
            busy = self.robots_busy()       # first: a campaign's run is a hardware trial too, and the reason
            if busy:
                raise Conflict(busy)
            other = self.running_hardware()
            if other is not None:
                raise Conflict(f"hardware trial {other.id} is {other.state}: "
                               "only one hardware trial may run at a time")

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

    def start(self, trial_id: int, estop_gen: int | None = None) -> None:
        """Start a created trial.  ``estop_gen``: the e-stop generation when the
        start request arrived; an e-stop since then (checked under the lock
        every e-stop bumps it under) ends the trial ``estopped`` before it drives."""
        h = self.handle(trial_id)
        with self._lock:
            if h.state != "created":
                raise Conflict(f"trial {trial_id} is {h.state}, not created")
            estopped = estop_gen is not None and estop_gen != self.estop_gen
            if not estopped:
                self._check_slot(h.mode)
            h.state = "estopped" if estopped else "starting"
        if estopped:
            h.estop_requested.set()
            h.set_state("estopped", ended_at=time.time(), ended_by="estop")
            h.event("E-STOP before start: the trial never drove")
            self._release(h)
            return
        if h.mode == "hardware":
            self.standby.release()    # the trial opens the pose source itself; resumed in _finish
        h.set_state("starting", started_at=time.time())
        target = run_hardware if h.mode == "hardware" else run_child
        h.thread = threading.Thread(target=target, args=(self, h), name=f"trial-{trial_id}", daemon=True)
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
        with self._lock:                      # a start after this sees the new generation
            self.estop_gen += 1
            active = [h for h in self.handles.values() if h.state in ("starting", "running")]
        hit = []
        for h in active:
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
        # one latched stop on every held link (trial, job or idle alike): each link's worker sends
        # it, latest wins, so concurrent e-stops are one stop sweep; no thread, no port opened
        if self.links.group is None and self.get_config().robots:
            self.links.open()                 # not open yet (opened once, then held)
        sent = bool(self.links.estop())       # every held link, whatever the hooks held
        idle_stop = bool(held) or sent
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
               "robot_names": h.robot_names if h else (rec["summary"] or {}).get("robot_names"),
               "live": None,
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
        elif ended_by in FINISHED:
            state = "finished"
        else:
            state = "stopped"
        if summary is not None:
            summary = dict(summary)
            summary["ticks_recorded"] = h.ticks
            if h.robot_names:
                summary["robot_names"] = list(h.robot_names)   # the handle is released when the trial ends
            if h.clock is not None and hasattr(h.clock, "jitter_s"):
                summary["tick_jitter"] = _percentiles_ms(list(h.clock.jitter_s))
            if "estop_wall" in h.extra:
                summary["estop_at_tick"] = h.extra["estop_at_tick"]
        try:
            h.publish_status()       # the last tick, whatever the throttling
        except Exception:
            pass
        # set_state and event never raise: the slot is freed whatever the disk
        if state == "estopped" and not ended_by:
            ended_by = "estop"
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
        self._release(h)

    def _release(self, h: TrialHandle) -> None:
        """An ended trial's handle goes (its runner, recorder threads, pose reader
        with it): the store has its record.  Kept only when the store refused
        its final row (the handle then holds what the row lacks)."""
        if h.store_error is not None:
            return
        with self._lock:
            if self.handles.get(h.id) is h:
                del self.handles[h.id]
        rec = getattr(h.runner, "recorder", None)
        if rec is not None:      # the rerun stream's threads end when the stream goes (it was closed by the run)
            h.runner.recorder = None
            rec.rec = None
        h.runner = h.io = h.latest = h.clock = h.csv = None
        h.proc = h.ctrl = None
        h.extra.pop("pose_source_stats", None)
        if rec is not None:
            _release_rerun_streams()

    def _announce_live(self, h: TrialHandle, url: str | None) -> None:
        if url:
            h.extra["live_rerun_url"] = url
            h.event(f"live rerun stream: rerun --connect {url}")
            self.hub.publish({"type": "live", "trial": h.id, "live_rerun_url": url})


def _release_rerun_streams() -> None:
    """End the threads of rerun streams nobody holds any more (rerun keeps a
    dropped stream's batcher and writer threads until asked: two per trial)."""
    try:
        import rerun_bindings
        rerun_bindings.flush_and_cleanup_orphaned_recordings()
    except Exception:
        pass
