"""A campaign run's trial as a trial of the server: a row of the trials table
(mode ``hardware``, with its campaign id and run number), recorded by the
path every hardware trial is recorded by: a :class:`~hil.trial_handle.TrialHandle`
in the manager (``poses.csv``, per-tick metrics rows, link / pose events, the
live status on the WebSocket, ``GET /trials/{id}``), its ticks written by a
:class:`~hil.tick_writer.TickWriter` off the control thread, ``trial.rrd``
when asked, and :meth:`TrialManager._finish` (state, summary, ``summary.json``).

Only the parts differ from ``POST /trials``: the run drives the campaign's
rig (links and pose source it already holds), not links opened for the trial.
While it runs, the manager's ``running_hardware()`` is this trial: the e-stop
reaches it as any hardware trial, and the health panel shows its robots.
"""
from __future__ import annotations

import time


class CampaignTrial:
    """One campaign run's trial (see module doc); ``begin`` before the runner is
    built (its ``record_path``), ``attach(runner)``, ``tick(status)`` each tick,
    ``end(result, error)`` once."""

    def __init__(self, manager, cfg, cid: int, k: int, job, scn, names: list[str], frames, io, latest,
                 record_rrd: bool = True):
        from .api_models import TrialRequest
        from .trial_handle import TrialHandle
        self.m = m = manager
        req = TrialRequest(mode="hardware", scenario=job.condition, robot_names=list(names),
                           max_time_s=float(scn.max_time_s), record_rrd=record_rrd, live_rerun=False)
        req = req.model_copy(update={"seed": int(job.seed)})   # an experiment's seed may pass 2**31 (a request's bound)
        record = dict(req.model_dump(mode="json"), campaign=cid, campaign_run=k)
        tid = m.store.create_trial("hardware", record, campaign_id=cid, campaign_run=k)
        self.id = tid
        h = self.h = TrialHandle(m, tid, req, scn, cfg, m.trial_dir(tid), list(names))
        h.dir.mkdir(parents=True, exist_ok=True)
        h.io, h.latest = io, latest
        h.extra["campaign"], h.extra["campaign_run"] = cid, k
        self.frames = frames
        self.writer = None
        m.store.event(tid, f"created (hardware, campaign {cid} run {k + 1}, scenario {scn.name}, "
                           f"{len(names)} robots)")
        with m._lock:
            m.handles[tid] = h
        m.standby.release()            # as a hardware trial's start: given back by _finish
        h.set_state("starting", started_at=time.time())

    @property
    def record_path(self):
        return (self.h.dir / "trial.rrd") if self.h.req.record_rrd else None

    def attach(self, runner, clock) -> None:
        from .tick_writer import TickWriter
        h = self.h
        h.open_csv(h.robot_names, float(clock.period_s))
        h.clock = clock
        self.writer = TickWriter(h.record_ticks, lambda e: runner.stop(f"recording failed: {e}"),
                                 name=f"trial-{h.id}-writer")
        h.runner = runner
        if h.estop_requested.is_set():
            runner.stop("estop")
        h.set_state("running")
        h.event("running")

    def tick(self, status: dict) -> None:
        if self.writer is not None:
            self.writer.put(status, getattr(self.frames, "last", None))

    def end(self, result, error: str | None) -> None:
        """Drain the tick rows, then end the trial as the manager ends every trial."""
        h = self.h
        summary = result.summary() if result is not None else None
        if summary is None and h.runner is not None and getattr(h.runner, "result", None) is not None:
            summary = h.runner.result.summary()
        if self.writer is not None:
            error = self.writer.finish(error)
        self.m._finish(h, summary, error)
