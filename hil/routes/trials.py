"""Trials: create, list, control, and their records and files."""
from __future__ import annotations

import asyncio

from fastapi import APIRouter, Depends, HTTPException, Query
from fastapi.responses import FileResponse

from ..api_models import Created, FailRequest, GoalRequest, Ok, TrialRequest
from ..server_openapi import answers
from .context import ServerContext
from .deps import auth, context, get_manager, path_id, trial_record

router = APIRouter()


@router.get("/scenarios", summary="named scenarios")
async def scenarios():
    from ..scenarios import list_scenarios
    return list_scenarios()


@router.get("/scenarios/{name}", summary="a named scenario's goal(s), robots and time limit "
                                         "(what the status page draws before a trial)")
async def scenario(name: str):
    from ..scenarios import ScenarioError, get_scenario, list_scenarios
    if name not in list_scenarios():
        raise HTTPException(404, f"no scenario {name!r}")
    try:
        scn = get_scenario(name)
    except ScenarioError as e:
        raise HTTPException(404, str(e))
    return {"name": scn.name, "description": scn.description, "goals": [list(g) for g in scn.goals],
            "n_robots": scn.n_robots, "max_time_s": scn.max_time_s,
            "arena": [scn.arena.width_m, scn.arena.height_m]}


@router.post("/trials", response_model=Created, status_code=201, dependencies=[Depends(auth)],
             responses=answers(409, 503), summary="create a trial (and start it with start: true)")
async def create_trial(req: TrialRequest, ctx: ServerContext = Depends(context)):
    gen = ctx.manager.estop_gen        # read on arrival (the event loop, as /estop): an e-stop after it stops it
    busy = ctx.jobs_busy() if req.mode == "hardware" else None
    if busy:
        raise HTTPException(409, busy)
    return Created(id=await asyncio.to_thread(ctx.manager.create, req, gen))


@router.get("/trials", summary="trials, newest first")
def list_trials(limit: int = Query(50, ge=1, le=1000), ctx: ServerContext = Depends(context)):
    from ..trial_errors import displayed_state
    out = []
    for t in ctx.store.trials(limit):
        h = ctx.manager.handles.get(t["id"])
        out.append({"id": t["id"], "mode": t["mode"],
                    "state": displayed_state(t["state"], h.state if h else None),
                    "created_at": t["created_at"], "started_at": t["started_at"],
                    "ended_at": t["ended_at"], "ended_by": t["ended_by"],
                    "campaign_id": t.get("campaign_id"), "campaign_run": t.get("campaign_run")})
    return out


@router.get("/trials/{trial_id}", summary="a trial's status (live while it runs)")
def trial_status(trial_id: int = path_id(), manager=Depends(get_manager)):
    from ..jsonable import jsonable as _jsonable
    return _jsonable(manager.status(trial_id))


@router.post("/trials/{trial_id}/start", response_model=Ok, dependencies=[Depends(auth)], responses=answers(409))
async def start_trial(trial_id: int = path_id(), manager=Depends(get_manager)):
    manager.start(trial_id, manager.estop_gen)
    return Ok()


@router.post("/trials/{trial_id}/stop", response_model=Ok, responses=answers(409),
             summary="stop a trial (no token needed)")
async def stop_trial(trial_id: int = path_id(), manager=Depends(get_manager)):
    manager.stop(trial_id)
    return Ok()


@router.post("/trials/{trial_id}/goal", response_model=Ok, dependencies=[Depends(auth)], responses=answers(409))
async def goal(req: GoalRequest, trial_id: int = path_id(), manager=Depends(get_manager)):
    manager.change_goal(trial_id, req.goal)
    return Ok()


@router.post("/trials/{trial_id}/fail", response_model=Ok, dependencies=[Depends(auth)], responses=answers(409),
             summary="make a robot fail (it stops for good)")
async def fail(req: FailRequest, trial_id: int = path_id(), manager=Depends(get_manager)):
    manager.fail_robot(trial_id, req.robot)
    return Ok()


@router.get("/trials/{trial_id}/metrics", summary="per-tick metrics")
def metrics(trial_id: int = path_id(), after: int = Query(-1, ge=-1, le=2**31 - 1),
            limit: int = Query(1000, ge=1, le=100000), rec: dict = Depends(trial_record),
            ctx: ServerContext = Depends(context)):
    return ctx.store.metrics(trial_id, after, limit)


@router.get("/trials/{trial_id}/events", summary="a trial's events")
def events(trial_id: int = path_id(), rec: dict = Depends(trial_record), ctx: ServerContext = Depends(context)):
    from ..jsonable import jsonable as _jsonable
    return _jsonable(ctx.store.events(trial_id))


@router.get("/trials/{trial_id}/summary", responses=answers(409), summary="a finished trial's summary")
def summary(trial_id: int = path_id(), rec: dict = Depends(trial_record)):
    if rec["summary"] is None:
        raise HTTPException(409, f"trial {trial_id} has no summary yet ({rec['state']})")
    return rec["summary"]


def _file(ctx: ServerContext, trial_id: int, name: str, media: str):
    root = (ctx.settings.data_dir / "trials").resolve()
    p = (root / str(int(trial_id)) / name).resolve()
    if root not in p.parents or not p.is_file():
        raise HTTPException(404, f"trial {trial_id} has no {name}")
    return FileResponse(p, media_type=media, filename=f"trial-{trial_id}-{name}")


@router.get("/trials/{trial_id}/poses.csv", summary="the trial's poses (Motive CSV, every tick)")
async def poses_csv(trial_id: int = path_id(), rec: dict = Depends(trial_record),
                    ctx: ServerContext = Depends(context)):
    return _file(ctx, trial_id, "poses.csv", "text/csv")


@router.get("/trials/{trial_id}/recording.rrd", summary="the trial's rerun recording")
async def recording(trial_id: int = path_id(), rec: dict = Depends(trial_record),
                    ctx: ServerContext = Depends(context)):
    return _file(ctx, trial_id, "trial.rrd", "application/octet-stream")
