"""The configured robots: status, ping."""
from __future__ import annotations

import asyncio

from fastapi import APIRouter, Depends, HTTPException, Path as PathParam

from ..limits import MAX_NAME
from ..server_openapi import answers
from .context import ServerContext
from .deps import auth, context

router = APIRouter()


def robot_status(ctx: ServerContext, r) -> dict:
    """A configured robot: its link as the running hardware trial, the health
    panel's standby link or the last ping sees it."""
    from ..jsonable import jsonable as _jsonable
    manager = ctx.manager
    hw = manager.running_hardware()
    d = {"name": r.name, "protocol": r.protocol, "port": r.port,
         "tracking": r.tracking_name(), "in_trial": None, "link": None}
    if hw is not None and r.name in (hw.robot_names or []) and hw.io is not None:
        d["in_trial"] = hw.id
        try:
            d["link"] = _jsonable(hw.io.health().get(r.name))
        except Exception:
            pass
    elif manager.links.link_health(r.name) is not None:
        d["link"] = _jsonable(manager.links.link_health(r.name))   # the server's held link (standby)
        d["standby"] = True
    elif r.name in ctx.robot_pings:
        d["link"] = ctx.robot_pings[r.name]
    return d


def configured_robot(name: str = PathParam(..., max_length=MAX_NAME), ctx: ServerContext = Depends(context)):
    """The configured robot of the path (404 when the lab has none of that name)."""
    try:
        return ctx.config.robot(name)
    except KeyError:
        raise HTTPException(404, f"no configured robot {name!r}")


# Handlers that read the store or open links are plain functions: FastAPI
# runs them in its thread pool, so a slow query never holds up /estop on
# the event loop.
@router.get("/robots", summary="configured robots with link status, battery and latency")
def robots(ctx: ServerContext = Depends(context)):
    return [robot_status(ctx, r) for r in ctx.config.robots]


@router.get("/robots/{name}", summary="one robot's status")
def robot(r=Depends(configured_robot), ctx: ServerContext = Depends(context)):
    return robot_status(ctx, r)


@router.post("/robots/{name}/ping", dependencies=[Depends(auth)], responses=answers(409),
             summary="exchange stop and a battery poll on the robot's held link (or report the trial's link)")
async def ping(r=Depends(configured_robot), ctx: ServerContext = Depends(context)):
    from ..jsonable import jsonable as _jsonable
    st = robot_status(ctx, r)
    if st["in_trial"] is not None:
        return st
    if r.name in ctx.jobs.driven_robots():     # a ping's stop would cut into the job's driving
        raise HTTPException(409, "a robot calibration is driving this robot: its link is busy")
    from ..links import ping_robot
    try:
        h = await asyncio.to_thread(ping_robot, r)
    except Exception as e:
        h = {"reachable": False, "last_error": f"{type(e).__name__}: {e}"}
    ctx.robot_pings[r.name] = _jsonable(h)
    return robot_status(ctx, r)
