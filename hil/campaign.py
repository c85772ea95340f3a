"""Campaigns: an experiment's seeded runs on the lab's robots, unattended,
with a reset before every run (:mod:`hil.reset`).

Each run is a trial on the same parts a hardware trial runs on (a rig of
:mod:`hil.campaign_rigs`: pose source, robot links, wall clock), started from
the run's seeded start poses: the ones the fallback run of the same
(experiment, condition, run) starts from (:func:`start_poses`).  Its record
is a ``runs.jsonl`` row as a fallback sweep writes (``mode: "hardware"``, the
``reset`` measured before it, the start poses), keyed by (campaign, run
index) in SQLite (:mod:`hil.campaign_store`) first, so a run is never
counted twice, whatever crashes when.

A campaign pauses, never fails: on e-stop, a lost link, stale poses, a low
battery (below the robot's ``battery_min_v``) or a reset that does not reach
its tolerance.  The run it was in is not recorded; on resume it starts again
from its reset.  Link, pose and battery pauses resume by themselves once the
fault has been clear for ``clear_for_s``; e-stop and reset pauses wait for
``resume()`` (the CLI: run the same command again).
"""
from __future__ import annotations

import dataclasses
import math
import os
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .campaign_store import CampaignStore
from .reset import RESET_BY, Reset, ResetFailed, ResetSettings

HARDWARE = {"campaign": {"mode": "hardware"}}
AUTO_RESUME = ("link", "poses", "battery")     # fault kinds that clear by themselves
_RANK = {"pause": 0, "estop": 1, "halt": 2, "stop": 3}   # a control never weakens one already asked


class CampaignPaused(Exception):
    def __init__(self, kind: str, reason: str):
        super().__init__(reason)
        self.kind, self.reason = kind, reason


@dataclass(frozen=True)
class CampaignSpec:
    experiment: str
    runs: int
    settings: dict = field(default_factory=dict)      # --set sections (controller / plant / trial)
    reset_by: str = "swarm"
    out_dir: str = "out/campaign"
    robot_names: tuple[str, ...] | None = None
    reset_speed_mps: float = 0.07
    object_timeout_s: float = 600.0
    robots_timeout_s: float = 180.0
    record_rrd: bool = True            # in the server: each run's trial.rrd, as a hardware trial's

    def __post_init__(self):
        from .experiments.spec import get_experiment
        get_experiment(self.experiment)
        if not 1 <= int(self.runs) <= 1000:
            raise ValueError("runs must be in [1, 1000]")
        if self.reset_by not in RESET_BY:
            raise ValueError(f"reset by must be one of {', '.join(RESET_BY)}")
        if not (math.isfinite(self.reset_speed_mps) and 0.01 <= self.reset_speed_mps <= 0.12):
            raise ValueError("reset_speed_mps must be in [0.01, 0.12] m/s")
        for k in ("object_timeout_s", "robots_timeout_s"):
            v = getattr(self, k)
            if not (math.isfinite(v) and 1.0 <= v <= 7200.0):
                raise ValueError(f"{k} must be in [1, 7200] s")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["robot_names"] = list(self.robot_names) if self.robot_names else None
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "CampaignSpec":
        d = dict(d)
        d["robot_names"] = tuple(d["robot_names"]) if d.get("robot_names") else None
        return cls(**d)

    def jobs(self):
        from .experiments.runner import plan_jobs
        return plan_jobs(self.experiment, self.runs, self.settings)

    def hardware_settings(self) -> dict:
        from .experiments.spec import merge_settings
        return merge_settings(self.settings, HARDWARE)

    def reset_settings(self) -> ResetSettings:
        from .goto_pose import GotoParams
        return ResetSettings(by=self.reset_by, object_timeout_s=self.object_timeout_s,
                             robots_timeout_s=self.robots_timeout_s,
                             goto=GotoParams(max_speed_mps=self.reset_speed_mps))


def start_poses(condition: str, seed: int) -> tuple[np.ndarray, tuple[float, float, float]]:
    """The robots' (N, 3) and the object's start poses of a run: those the
    fallback run of the same seed starts from (hil.fallback.build_plant)."""
    from .scenarios import get_scenario, place_robots
    scn = get_scenario(condition)
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(3)[0])
    return place_robots(scn, rng), tuple(float(v) for v in scn.object_pose)


def _finite(x):
    return float(x) if x is not None and np.isfinite(x) else None


class Campaign:
    """Runs one stored campaign on a rig (``open_rig()``) until it ends or pauses."""

    def __init__(self, store: CampaignStore, cid: int, open_rig: Callable[[], object],
                 on_status: Callable[[dict], None] | None = None, clear_for_s: float = 3.0):
        self.store, self.cid, self.open_rig = store, int(cid), open_rig
        rec = store.get(cid)
        if rec is None:
            raise KeyError(f"no campaign {cid}")
        self.spec = CampaignSpec.from_dict(rec["spec"])
        self.on_status = on_status or (lambda st: None)
        self.clear_for_s = clear_for_s
        self.rig = None
        self._fault: tuple[str, str] | None = None
        self._request: tuple[str, str] | None = None    # ("pause" | "estop" | "halt" | "stop", why)
        self._resume_asked = False
        self._ctl = threading.Lock()     # every change of _request / _resume_asked / _wake, and their reads in a pause
        self._wake = threading.Event()   # a control arrived: the pause's wait looks at once
        self._active = None      # the Reset or TrialRunner running now
        self.status: dict = {"state": rec["state"], "phase": rec["phase"]}
        self._last_battery_t = -math.inf

    # ------------------------------------------------------------ controls
    def _ask(self, kind: str, why: str) -> None:
        """Record a control (a stronger one already asked is kept: a stop is
        never turned into a pause) and wake a pause's wait."""
        with self._ctl:
            cur = self._request
            if cur is None or _RANK[kind] >= _RANK[cur[0]]:
                self._request = (kind, why)
            self._wake.set()

    def pause(self, why: str = "paused by request") -> None:
        self._ask("pause", why)
        self._stop_active(why)

    def stop(self) -> None:
        self._ask("stop", "stopped by request")
        self._stop_active("stopped")

    def estop(self) -> None:
        self._ask("estop", "e-stop")
        rig, act = self.rig, self._active
        if act is not None and hasattr(act, "estop"):
            act.estop()
        if rig is not None:
            rig.estop()
        self._stop_active("estop")

    def resume(self) -> None:
        with self._ctl:
            self._resume_asked = True
            self._wake.set()

    def halt(self, why: str = "server shutdown") -> None:
        """End this process's run of the campaign, robots stopped, leaving it
        ``running`` in the store: the next start (a restarted server) resumes it."""
        self._ask("halt", why)
        self._stop_active(why)

    def _stop_active(self, why: str) -> None:
        act = self._active
        if act is not None:
            act.stop(why)

    def _stopping(self) -> bool:
        return self._request is not None or self._fault is not None

    # -------------------------------------------------------------- status
    def _set(self, **st) -> None:
        self.status.update(st)
        keep = {k: st[k] for k in ("state", "reason", "phase", "waiting_for", "current_run") if k in st}
        if keep:
            self.store.update(self.cid, **keep)
        self.on_status(dict(self.status, campaign=self.cid))

    def _event(self, kind: str, text: str) -> None:
        self.store.event(self.cid, kind, text)
        self.on_status({"campaign": self.cid, "event": {"kind": kind, "text": text}})

    # --------------------------------------------------------------- faults
    def faults(self) -> tuple[str, str] | None:
        """The first fault that pauses the campaign now: (kind, reason)."""
        rig = self.rig
        lost = [n for n, ls in zip(rig.names, rig.lost()) if ls]
        if lost:
            return "link", f"lost link: {', '.join(lost)}"
        low = [f"{n} {v:.2f} V < {rig.battery_min_v.get(n, 0):.2f} V" for n, v in rig.battery_v().items()
               if v is not None and v < rig.battery_min_v.get(n, 0)]
        if low:
            return "battery", f"low battery: {', '.join(low)}"
        f = rig.frames()
        missing = [n for n in [*rig.names, "object"]
                   if f is None or n not in f.bodies or not f.bodies[n].valid]
        if missing:
            return "poses", f"stale poses: {', '.join(missing)}"
        return None

    def _watch(self, status: dict) -> None:
        """Each tick of a reset or a trial: a link or pose event, or (every
        second of the phase's time) a low battery, pauses the campaign."""
        for e in status.get("events") or ():
            if e.get("kind") in ("link_lost", "pose_stale"):
                kind = "link" if e["kind"] == "link_lost" else "poses"
                what = "lost link" if kind == "link" else "stale poses"
                self._fault = (kind, f"{what}: {', '.join(e.get('robots') or ())}")
        rig = self.rig
        if rig is not None and self._fault is None:
            lost = [n for n, ls in zip(rig.names, rig.lost()) if ls]
            if lost:
                self._fault = ("link", f"lost link: {', '.join(lost)}")
        t = status.get("t")
        if isinstance(t, (int, float)) and (t - self._last_battery_t >= 1.0 or t < self._last_battery_t):
            self._last_battery_t = t
            f = self.faults()
            if f is not None and f[0] == "battery":
                self._fault = f
        if self._fault is not None:
            self._stop_active(self._fault[1])

    # ----------------------------------------------------------------- loop
    def run(self) -> str:
        """Run the campaign's unfinished runs; its state at the end:
        ``finished``, ``paused`` (needs ``resume()``: it waits for it unless
        ``wait=False`` was asked by returning) or ``stopped``."""
        jobs = self.spec.jobs()
        self._sync_results()
        self._set(state="running", reason=None)
        self._event("running", f"running: {len(self.store.done(self.cid))} of {len(jobs)} runs done")
        try:
            while True:
                done = self.store.done(self.cid)
                todo = [k for k in range(len(jobs)) if k not in done]
                if not todo:
                    break
                try:
                    self._check_request()
                    if self.rig is None:
                        self._set(phase="waiting", waiting_for="the robots and the pose source (opening)")
                        try:
                            self.rig = self.open_rig()
                        except (RuntimeError, OSError) as e:
                            raise CampaignPaused("open", f"cannot open the lab: {e}") from None
                        self._check_request()      # a control that came while the links opened
                    self._one_run(todo[0], jobs[todo[0]], len(jobs))
                except CampaignPaused as p:
                    if not self._paused(p):
                        return self.status["state"]
            self._finish(jobs)
            return "finished"
        except KeyboardInterrupt:
            self._halt_robots()
            self._set(state="paused", reason="interrupted (Ctrl-C): robots stopped", phase="waiting",
                      waiting_for="resume (run the same command again)")
            self._event("paused", "interrupted (Ctrl-C): robots stopped")
            raise
        finally:
            self._close_rig()

    def _check_request(self) -> None:
        req, f = self._request, self._fault
        if req is not None:
            raise CampaignPaused(req[0], req[1])
        if f is not None:
            raise CampaignPaused(*f)
        if self.rig is not None:
            f = self.faults()
            if f is not None:
                raise CampaignPaused(*f)

    def _halt_robots(self) -> None:
        rig = self.rig
        if rig is not None:
            try:
                rig.io.stop_all()
            except Exception:
                pass

    def _close_rig(self) -> None:
        rig, self.rig = self.rig, None
        if rig is not None:
            rig.close()

    def _take(self, p: CampaignPaused) -> CampaignPaused:
        """The pause to handle now: a stop or halt asked meanwhile wins over
        ``p``.  The controls are cleared here, before the pause is published,
        so that one arriving after it (a stop while the e-stopped links close)
        is seen by the wait, never wiped."""
        with self._ctl:
            req = self._request
            if req is not None and _RANK[req[0]] > _RANK.get(p.kind, -1):
                p = CampaignPaused(*req)
            self._request, self._fault, self._resume_asked = None, None, False
            self._wake.clear()
        return p

    def _paused(self, p: CampaignPaused) -> bool:
        """Record the pause, wait for it to clear; True: go on, False: return.
        A control that comes during the wait (a stop, an e-stop, a pause of an
        auto-resuming pause) is handled as a pause of its own."""
        while True:
            p = self._take(p)
            self._halt_robots()
            if p.kind == "halt":
                self._set(state="running", reason=None, phase="waiting", waiting_for=f"a restart ({p.reason})")
                self._event("halted", f"halted: {p.reason}; resumes when the server starts again")
                return False
            if p.kind == "stop":
                self._set(state="stopped", reason=p.reason, phase=None, waiting_for=None)
                self._event("stopped", p.reason)
                return False
            auto = p.kind in AUTO_RESUME
            waiting = ("the fault to clear (or resume)" if auto else "resume")
            self._set(state="paused", reason=p.reason, phase="waiting", waiting_for=waiting)
            self._event("paused", f"paused: {p.reason}")
            if p.kind == "estop":
                self._close_rig()         # links latched; opened afresh on resume
            nxt = self._wait_clear(auto)
            if nxt is None:
                self._set(state="running", reason=None, waiting_for=None)
                self._event("resumed", "resumed")
                return True
            if nxt is False:
                return False
            p = nxt

    def _wait_clear(self, auto: bool):
        """Wait in a pause: None when it may go on (resume asked, or an auto
        pause's fault clear for ``clear_for_s``), a new control as a
        CampaignPaused, False when the CLI returns instead of waiting."""
        clear_since = None
        while True:
            self._wake.wait(0.2)
            with self._ctl:
                self._wake.clear()
                if self._request is not None:
                    return CampaignPaused(*self._request)
                if self._resume_asked:
                    return None
            if auto and self.rig is not None:
                f = self.faults()
                if f is not None and f[1] != self.status.get("reason"):
                    self._set(reason=f[1])
                clear_since = None if f is not None else (clear_since or time.monotonic())
                if clear_since is not None and time.monotonic() - clear_since >= self.clear_for_s:
                    return None
            if not auto and self._resume_asked_by_return():
                return False

    return_on_pause = False       # the CLI returns on a pause that needs a person (it resumes by re-running)

    def _resume_asked_by_return(self) -> bool:
        return self.return_on_pause

    # ------------------------------------------------------------- one run
    def _one_run(self, k: int, job, total: int) -> None:
        rig = self.rig
        robots0, obj0 = start_poses(job.condition, job.seed)
        if len(robots0) != len(rig.names):
            raise CampaignPaused("lab", f"{job.condition} runs {len(robots0)} robots; the lab has "
                                        f"{len(rig.names)} ({', '.join(rig.names)})")
        trial_set = self.spec.settings.get("trial") or {}
        scn = rig.scenario(job.condition, self.spec.settings, trial_set.get("max_time_s"))
        self._set(phase="reset", current_run=k, waiting_for=None)
        self._event("reset", f"run {k + 1}/{total} (seed {job.seed}): reset, object by {self.spec.reset_by}")
        reset = Reset(rig.frames, rig.io, rig.new_clock, scn, rig.names, self.spec.reset_settings(),
                      rig.calibration, rig.stale_after_s, on_status=self._reset_status, stopping=self._stopping)
        self._active = reset
        try:
            rec = reset.run(obj0, robots0, seed=(job.seed + 1) % 2 ** 32)
        except ResetFailed as e:
            self._check_request()           # a stop, pause or fault is the real reason
            raise CampaignPaused("reset", e.reason) from None
        finally:
            self._active = None
        self._check_request()
        self._event("reset_done", f"run {k + 1}: reset in {rec['duration_s']:.0f} s (robots within "
                                  f"{rec['robots_max_error_m'] * 100:.1f} cm / {rec['robots_max_heading_error_deg']:.0f} deg, "
                                  f"object {rec['object_error_m'] * 100:.1f} cm)")
        self._set(phase="trial", waiting_for=None)
        result = self._trial(k, scn, job, trial_set)
        if result.ended_by not in ("delivered", "timeout"):
            self._check_request()
            raise CampaignPaused("trial", f"run {k + 1} ended by {result.ended_by}")
        row = self._row(k, job, result, rec, robots0, obj0, scn, rig.names)
        self._record(k, row, result)
        self._event("run", f"run {k + 1}/{total}: {'delivered in %.0f s' % row['transport_time_s'] if row['delivered'] else 'not delivered (' + row['ended_by'] + ')'}")
        self._set(last=_brief(row))

    def _reset_status(self, st: dict) -> None:
        self._watch(st)
        if st.get("waiting_for"):
            self._set(phase="waiting", waiting_for=st["waiting_for"])
        elif st.get("step") and st["step"] != self.status.get("step"):
            self._set(phase="reset", step=st["step"], waiting_for=None)

    trials = None      # the server: (run index, job, scenario, rig) -> the run's CampaignTrial (hil/campaign_trials.py)

    def _trial(self, k: int, scn, job, trial_set: dict):
        """The run's trial on the rig; in the server, a trial of the trials table
        recorded as every hardware trial is (``trials``)."""
        from .builder import make_runner
        from .trial import TrialOptions
        rig = self.rig
        extra = {k: v for k, v in trial_set.items() if k in ("neighbour_velocities", "stop_on_delivery")}
        rec = self.trials(k, job, scn, rig) if self.trials is not None else None
        opts = TrialOptions(seed=job.seed, max_time_s=scn.max_time_s, stale_after_s=rig.stale_after_s,
                            record_path=rec.record_path if rec is not None else None, **extra)
        clock = rig.new_clock()
        result = error = None
        try:
            runner = make_runner(scn, rig.frames, rig.io, clock, opts, rig.names, rig.calibration)
            if rec is not None:
                rec.attach(runner, clock)
            shown = {"t": -math.inf}

            def tick(st):
                if rec is not None:
                    rec.tick(st)
                self._watch(st)
                if st["t"] - shown["t"] >= 1.0:
                    shown["t"] = st["t"]
                    self.on_status({"campaign": self.cid, "phase": "trial", "t": st["t"],
                                    "distance_to_goal_m": st.get("distance_to_goal_m")})
            runner.on_tick = tick
            self._active = runner
            if self._stopping():
                runner.stop("stopped")
            runner.warm_up()                 # a wall clock starts at its first reading, after this
            result = runner.run()
            if rec is not None:
                result.trial_id = rec.id
            return result
        except Exception as e:
            error = f"{type(e).__name__}: {e}"
            raise
        finally:
            self._active = None
            if rec is not None:
                rec.end(result, error)

    def _row(self, k, job, result, rec, robots0, obj0, scn, names) -> dict:
        from .experiments.spec import canonical, variant_hash
        s = result.summary()
        hw = self.spec.hardware_settings()
        return {"experiment": job.experiment, "condition": job.condition, "run": job.run, "seed": job.seed,
                "variant_hash": variant_hash(hw), "variant": canonical(hw), "mode": "hardware",
                "campaign": self.cid, "campaign_run": k,
                "delivered": bool(s["delivered"]), "transport_time_s": s["transport_time_s"],
                "time_to_first_contact_s": s["time_to_first_contact_s"], "sim_time_s": s["sim_time_s"],
                "wall_time_s": round(s["wall_time_s"], 4), "ended_by": s["ended_by"],
                "final_distance_m": _finite(s["final_distance_m"]), "robots": s["robots"],
                "waypoints_reached_s": s["waypoints_reached_s"], "failed_robots": s["failed_robots"],
                "goal_changed_at_s": s["goal_changed_at_s"], "max_time_s": scn.max_time_s,
                "reset": rec, "start_poses": np.round(robots0, 6).tolist(), "object_start": list(obj0),
                "robot_names": list(names), "host": socket.gethostname(), "pid": os.getpid(),
                "trial_id": getattr(result, "trial_id", None)}

    def _record(self, k: int, row: dict, result) -> None:
        """The trace file, then the run in SQLite (once), then runs.jsonl."""
        import io as _io

        from .experiments.runner import ResultStore, downsample_ticks
        out = ResultStore(self.spec.out_dir)
        rel = out.trace_relpath(row)
        path = out.dir / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        buf = _io.BytesIO()
        np.savez_compressed(buf, **downsample_ticks(result.ticks))
        tmp = path.with_suffix(".npz.tmp")
        tmp.write_bytes(buf.getvalue())
        os.replace(tmp, path)
        row["trace"] = str(rel)
        self.store.put_run(self.cid, k, row)
        self._sync_results()

    def _sync_results(self) -> None:
        """Every run of the campaign in SQLite is in runs.jsonl (once)."""
        from .experiments.runner import ResultStore, row_key
        out = ResultStore(self.spec.out_dir)
        have = out.done_keys()
        for row in self.store.runs(self.cid):
            if row_key(row) not in have:
                out.append(row, None)

    # ----------------------------------------------------------- the end
    def _finish(self, jobs) -> None:
        from .campaign_report import run_fallback_pairs, write_campaign_report
        self._close_rig()
        self._set(phase="report", waiting_for="the fallback runs of the same seeds")
        self._event("report", "all runs done: fallback runs of the same seeds, then the report")
        err = run_fallback_pairs(self.spec)
        if err:
            self._event("report", f"fallback runs failed: {err}")
        path = write_campaign_report(self.spec, self.store.runs(self.cid))
        self._set(state="finished", reason=None, phase=None, waiting_for=None)
        self._event("finished", f"finished: {len(jobs)} runs; report {path}")


def _brief(row: dict) -> dict:
    r = row.get("reset") or {}
    return {"run": row["campaign_run"], "seed": row["seed"], "delivered": row["delivered"],
            "transport_time_s": row["transport_time_s"], "ended_by": row["ended_by"],
            "reset_s": r.get("duration_s"), "reset_robots_max_error_m": r.get("robots_max_error_m"),
            "reset_object_error_m": r.get("object_error_m")}
