"""Campaigns in the server: the small interface ``/campaigns`` calls.

One campaign at a time drives the lab's robots, in a thread of the server
(the rig opens the lab's links and pose source as a hardware trial does; no
physics in the server process: the fallback runs of the same seeds run in a
child process).  While it runs the robots are busy for trials and
calibrations (the trial manager's ``robots_busy``), the health panel's standby
links let the ports go (``start_robot_job``), and the server's e-stop reaches
it (an e-stop hook: latched stop on its links, campaign paused).  Records:
the tables of :mod:`hil.campaign_store` in the server's SQLite file.  After a
restart, campaigns left running resume (:meth:`CampaignService.resume_interrupted`).
"""
from __future__ import annotations

import threading
from pathlib import Path
from typing import Annotated, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictFloat, StrictInt

from .campaign import Campaign, CampaignSpec
from .campaign_store import CampaignStore

SetItem = Annotated[str, Field(min_length=3, max_length=120, pattern=r"^[A-Za-z0-9_.]+=[A-Za-z0-9_.+-]+$")]
from .api_models import Name  # noqa: E402 (one request-name type)


class CampaignRequest(BaseModel):
    """A campaign to run on the lab's robots: an experiment's seeded runs with a reset before each."""
    model_config = ConfigDict(extra="forbid", strict=True)
    experiment: str = Field(..., min_length=1, max_length=64, description="an experiment name (hil experiment --list)")
    runs: StrictInt = Field(..., ge=1, le=1000, description="runs per condition")
    reset_by: Literal["swarm", "operator"] = Field("swarm", description="who brings the object back")
    set: Optional[list[SetItem]] = Field(None, max_length=32, description="--set KEY=VALUE items")
    reset_speed_mps: StrictFloat = Field(0.07, ge=0.01, le=0.12, description="robots' top speed in the reset")
    object_timeout_s: StrictFloat = Field(600.0, ge=1, le=7200, description="most time for the object's return")
    robots_timeout_s: StrictFloat = Field(180.0, ge=1, le=7200, description="most time for the robots' drive")
    robot_names: Optional[list[Name]] = Field(None, min_length=1, max_length=64,
                                              description="configured robots to use (default all)")
    record_rrd: StrictBool = Field(True, description="write each run's rerun recording (its trial's trial.rrd)")


class CampaignService:
    def __init__(self, ctx, db_path: Path, data_dir: Path):
        self.ctx, self.data_dir = ctx, Path(data_dir)
        self.store = CampaignStore(db_path)
        self.running: dict[int, Campaign] = {}
        self.threads: dict[int, threading.Thread] = {}
        self.live: dict[int, dict] = {}
        self._lock = threading.Lock()
        mgr = ctx.manager
        before = mgr.robots_busy
        mgr.robots_busy = lambda: self.busy() or before()
        mgr.estop_hooks = (*mgr.estop_hooks, self._estop_hook)
        # the health panel: the campaign's robots whatever its phase (hil.live_health.health_message)
        mgr.health_hooks = (*getattr(mgr, "health_hooks", ()), self._health)
        self._views: dict[int, object] = {}

    # ---------------------------------------------------------------- state
    def busy(self) -> str | None:
        for cid, th in list(self.threads.items()):
            if th.is_alive():
                return f"campaign {cid} is running: the robots are busy"
        return None

    def _estop_hook(self):
        hit, names = [], set()
        for cid, c in list(self.running.items()):
            c.estop()
            hit.append(cid)
            if c.rig is not None:
                names |= set(c.rig.names)
        return hit, names

    def _health(self, hw, cfg) -> dict | None:
        """The health panel's figures while a campaign holds the robots: its run's
        trial's (a hardware trial's own), else its rig's links and pose reader."""
        from .live_health import trial_health
        for cid, c in list(self.running.items()):
            rig = c.rig
            if hw is not None and hw.extra.get("campaign") == cid:
                body = trial_health(hw, hw.cfg or cfg)
            elif rig is not None and hasattr(rig, "io"):
                v = self._views.get(cid)
                if v is None or v.rig is not rig:
                    v = self._views[cid] = _RigView(rig)
                body = trial_health(v, cfg)
            else:
                continue
            phase = c.status.get("phase")
            body.update(source="campaign", campaign=cid, phase=phase)
            for e in body["robots"]:
                e["in_campaign"] = cid
                if not e.get("trial_state"):
                    e["trial_state"] = phase           # reset / waiting: what the robot is in
            return body
        return None

    # ------------------------------------------------------------------ API
    def _after_estop(self, estop_gen: int | None) -> None:
        """Refuse a request that arrived before an e-stop (``estop_gen``: the manager's
        e-stop generation read on the request's arrival; None: no check)."""
        from .trial_manager import Conflict
        if estop_gen is not None and estop_gen != self.ctx.manager.estop_gen:
            raise Conflict("an e-stop came after this request: the campaign was not started")

    def create(self, req: CampaignRequest, estop_gen: int | None = None) -> int:
        from .experiments.spec import ExperimentError, parse_settings
        from .trial_manager import Invalid
        cfg = self.ctx.config_now()
        if not cfg.robots or cfg.pose_source.kind == "none":
            raise Invalid("campaign: the lab configuration has no robots or no pose source")
        if req.robot_names:
            bad = sorted(set(req.robot_names) - {r.name for r in cfg.robots})
            if bad or len(set(req.robot_names)) != len(req.robot_names):
                raise Invalid(f"robot_names: {bad or req.robot_names} are not distinct configured robots")
        from .experiments.spec import get_experiment
        from .scenarios import get_scenario
        try:
            n = len(req.robot_names or cfg.robots)
            wrong = [c for c in get_experiment(req.experiment).conditions if get_scenario(c).n_robots != n]
        except ExperimentError as e:
            raise Invalid(f"campaign: {e}") from None
        if wrong:
            raise Invalid(f"campaign: {wrong[0]} runs {get_scenario(wrong[0]).n_robots} robots; the lab has {n}")
        try:
            settings = parse_settings(req.set or [])
            with self._lock:
                n = len(self.store.list()) + 1
                spec = CampaignSpec(req.experiment, req.runs, settings, reset_by=req.reset_by,
                                    out_dir=str(self.data_dir / "campaigns" / str(n)),
                                    robot_names=tuple(req.robot_names) if req.robot_names else None,
                                    reset_speed_mps=req.reset_speed_mps, object_timeout_s=req.object_timeout_s,
                                    robots_timeout_s=req.robots_timeout_s, record_rrd=req.record_rrd)
                self._check_free()
                cid = self.store.create(spec.to_dict())
        except (ExperimentError, ValueError) as e:
            raise Invalid(f"campaign: {e}") from None
        self.start(cid, estop_gen=estop_gen)
        return cid

    def _check_free(self) -> None:
        from .trial_manager import Conflict
        busy = self.busy() or self.ctx.manager.robots_busy()
        if busy:
            raise Conflict(busy)

    def start(self, cid: int, note: str | None = None, estop_gen: int | None = None) -> None:
        from .trial_manager import Conflict
        rec = self._get(cid)
        if rec["state"] in ("finished", "stopped"):
            raise Conflict(f"campaign {cid} is {rec['state']}")
        if note:
            self.store.event(cid, "restart", note)

        def begin(on_end):               # under the manager's lock, as estop_all's generation
            self._after_estop(estop_gen)
            with self._lock:
                if self.busy():
                    raise Conflict(self.busy())
                spec = CampaignSpec.from_dict(rec["spec"])
                cfg = self.ctx.config_now()

                def open_rig():
                    from .campaign_rigs import LabRig
                    return LabRig(cfg, list(spec.robot_names) if spec.robot_names else None)
                c = Campaign(self.store, cid, open_rig, on_status=lambda st: self._publish(cid, st))
                c.trials = self._trials(cid, spec, cfg)
                th = threading.Thread(target=self._run, args=(cid, c, on_end), name=f"campaign-{cid}", daemon=True)
                self.running[cid], self.threads[cid] = c, th
                th.start()
                return cid
        self.ctx.manager.start_robot_job(begin)

    def _trials(self, cid: int, spec: CampaignSpec, cfg):
        """Each run's trial, a trial of the server (hil/campaign_trials.py)."""
        def begin(k, job, scn, rig):
            from .campaign_trials import CampaignTrial
            return CampaignTrial(self.ctx.manager, cfg, cid, k, job, scn, rig.names, rig.frames, rig.io,
                                 getattr(rig, "latest", None), spec.record_rrd)
        return begin

    def _run(self, cid: int, c: Campaign, on_end) -> None:
        try:
            c.run()
        except Exception as e:              # never a campaign left "running" by a bug
            self.store.update(cid, state="paused", reason=f"error: {type(e).__name__}: {e}", phase="waiting",
                              waiting_for="resume")
            self.store.event(cid, "paused", f"paused: error: {type(e).__name__}: {e}")
        finally:
            self.running.pop(cid, None)
            self._views.pop(cid, None)
            on_end()

    def _publish(self, cid: int, st: dict) -> None:
        if "event" not in st:
            self.live.setdefault(cid, {}).update({k: v for k, v in st.items() if k != "campaign"})
        self.ctx.hub.publish({"type": "campaign", "campaign": cid, **{k: v for k, v in st.items()
                                                                      if k != "campaign"}})

    def _get(self, cid: int) -> dict:
        from .trial_manager import NotFound
        rec = self.store.get(cid)
        if rec is None:
            raise NotFound(f"no campaign {cid}")
        return rec

    def status(self, cid: int) -> dict:
        rec = self._get(cid)
        spec = CampaignSpec.from_dict(rec["spec"])
        runs = self.store.runs(cid)
        from .campaign import _brief
        return {"id": cid, "state": rec["state"], "reason": rec["reason"], "phase": rec["phase"],
                "waiting_for": rec["waiting_for"], "current_run": rec["current_run"],
                "runs_done": len(runs), "runs_total": len(spec.jobs()), "spec": rec["spec"],
                "last_results": [_brief(r) for r in runs[-5:]], "events": self.store.events(cid, 30),
                "live": self.live.get(cid), "created_at": rec["created_at"], "updated_at": rec["updated_at"]}

    def list(self) -> list[dict]:
        return [{"id": r["id"], "state": r["state"], "experiment": r["spec"]["experiment"],
                 "runs_done": len(self.store.done(r["id"])), "reason": r["reason"]} for r in self.store.list()]

    def _active(self, cid: int) -> Campaign:
        from .trial_manager import Conflict
        self._get(cid)
        c = self.running.get(cid)
        if c is None:
            raise Conflict(f"campaign {cid} is not running in this server")
        return c

    def pause(self, cid: int) -> None:
        self._active(cid).pause("paused by request")

    def resume(self, cid: int, estop_gen: int | None = None) -> None:
        c = self.running.get(cid)
        if c is not None:
            self._after_estop(estop_gen)
            c.resume()
        else:
            self.start(cid, note="resumed by request", estop_gen=estop_gen)

    def stop(self, cid: int) -> None:
        c = self.running.get(cid)
        if c is not None:
            c.stop()
        else:
            rec = self._get(cid)
            if rec["state"] not in ("finished", "stopped"):
                self.store.update(cid, state="stopped", reason="stopped by request", phase=None, waiting_for=None)
                self.store.event(cid, "stopped", "stopped by request")

    # ------------------------------------------------------------ lifecycle
    def resume_interrupted(self) -> list[int]:
        """After a restart: campaigns left running start again from their next unfinished run."""
        out = []
        for cid in self.store.interrupted():
            try:
                self.start(cid, note="server restarted: resuming from the next unfinished run")
                out.append(cid)
            except Exception as e:
                self.store.event(cid, "restart", f"server restarted: could not resume: {e}")
        return out

    def shutdown(self, timeout_s: float = 10.0) -> None:
        """Robots stopped; campaigns that were running stay ``running`` in the
        store, so the next start resumes them."""
        for cid, c in list(self.running.items()):
            c.halt("server shutdown")
        for cid, th in list(self.threads.items()):
            th.join(timeout_s)
        self.store.close()


class _RigView:
    """A campaign's rig as :func:`hil.live_health.trial_health` reads a trial's
    handle (links, pose reader, robot names; no trial of its own)."""

    def __init__(self, rig):
        self.rig, self.io, self.latest = rig, rig.io, getattr(rig, "latest", None)
        self.robot_names = list(rig.names)
        self.id = self.runner = None
        self.status: dict = {}
