"""Campaigns: an experiment's seeded runs on the lab's robots, unattended, with
a reset before every run (:mod:`hil.campaign_service`).  Every write needs the
server's token when it requires one; the e-stop (``POST /estop``, no token)
pauses a running campaign."""
from __future__ import annotations

import asyncio
import contextlib

from fastapi import APIRouter, Depends, HTTPException
from starlette.requests import HTTPConnection

from ..api_models import Created, Ok
from ..campaign_service import CampaignRequest, CampaignService
from ..server_openapi import answers
from .deps import auth, path_id


@contextlib.asynccontextmanager
async def lifespan(app):
    """After the server's own start-up (recovery): the campaigns service, and
    the campaigns a killed or stopped server left running resume."""
    ctx = app.state.ctx
    svc = app.state.campaigns = CampaignService(ctx, ctx.settings.data_dir / "trials.sqlite",
                                                ctx.settings.data_dir)
    await asyncio.to_thread(svc.resume_interrupted)
    try:
        yield
    finally:
        await asyncio.to_thread(svc.shutdown)


# every route needs the campaign service (503 until the lifespan made it)
router = APIRouter(lifespan=lifespan, tags=["campaigns"], responses=answers(503))
# the answer when the robots or the campaign are not free for the request
CONFLICT = answers(409, c409="the robots are busy, or the campaign is not in a state that allows this")


def campaigns(conn: HTTPConnection) -> CampaignService:
    svc = getattr(conn.app.state, "campaigns", None)
    if svc is None:
        raise HTTPException(503, "campaigns are not ready")
    return svc


@router.post("/campaigns", response_model=Created, status_code=201, dependencies=[Depends(auth)], responses=CONFLICT,
             summary="start a campaign: an experiment's seeded runs on the lab's robots, a reset before each")
async def create_campaign(req: CampaignRequest, svc: CampaignService = Depends(campaigns)):
    gen = svc.ctx.manager.estop_gen    # read on arrival (the event loop, as /estop): an e-stop after it wins
    return Created(id=await asyncio.to_thread(svc.create, req, gen))


@router.get("/campaigns", summary="campaigns, oldest first")
def list_campaigns(svc: CampaignService = Depends(campaigns)):
    return svc.list()


@router.get("/campaigns/{campaign_id}", summary="a campaign: runs done of total, phase, what it waits for, "
                                                "last results, events")
def campaign_status(campaign_id: int = path_id(), svc: CampaignService = Depends(campaigns)):
    return svc.status(campaign_id)


@router.post("/campaigns/{campaign_id}/pause", response_model=Ok, dependencies=[Depends(auth)], responses=CONFLICT,
             summary="pause (robots stopped)")
async def pause_campaign(campaign_id: int = path_id(), svc: CampaignService = Depends(campaigns)):
    await asyncio.to_thread(svc.pause, campaign_id)
    return Ok()


@router.post("/campaigns/{campaign_id}/resume", response_model=Ok, dependencies=[Depends(auth)], responses=CONFLICT,
             summary="resume from the next unfinished run")
async def resume_campaign(campaign_id: int = path_id(), svc: CampaignService = Depends(campaigns)):
    gen = svc.ctx.manager.estop_gen    # read on arrival, as for a trial's start
    await asyncio.to_thread(svc.resume, campaign_id, gen)
    return Ok()


@router.post("/campaigns/{campaign_id}/stop", response_model=Ok, dependencies=[Depends(auth)], responses=CONFLICT,
             summary="stop for good (robots stopped)")
async def stop_campaign(campaign_id: int = path_id(), svc: CampaignService = Depends(campaigns)):
    await asyncio.to_thread(svc.stop, campaign_id)
    return Ok()
