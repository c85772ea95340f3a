"""Calibration runs (camera, arena, robots, selftest) and their images."""
from __future__ import annotations

import asyncio
import json

from fastapi import APIRouter, Body, Depends, HTTPException, Query, Request

from ..api_models import Created, JobRequest, Ok
from ..server_openapi import answers
from ..calibration_jobs import (DRIVES_ROBOTS, IMAGES_DIR, KINDS, ArenaParams, CameraParams, RobotsParams,
                                validate_params)
from .context import ServerContext
from .deps import auth, context, path_id
from .uploads import MAX_IMAGE_BYTES, check_image_name, receive_file

router = APIRouter()


@router.get("/calibrations/kinds", summary="calibration job kinds")
async def job_kinds():
    return sorted(KINDS)


async def _start_job(ctx: ServerContext, kind: str, params) -> Created:
    try:
        if kind in DRIVES_ROBOTS:   # checked and started under the trial slot's lock, off the event loop
            return Created(id=await asyncio.to_thread(
                ctx.manager.start_robot_job, lambda on_end: ctx.jobs.start(kind, params, on_end)))
        return Created(id=ctx.jobs.start(kind, params))
    except ValueError as e:
        raise HTTPException(422, str(e))


@router.post("/calibrations", response_model=Created, status_code=201, dependencies=[Depends(auth)],
             responses=answers(409), summary="start a calibration run (kind + that kind's parameters)")
async def start_job(req: JobRequest, ctx: ServerContext = Depends(context)):
    if req.kind not in KINDS:
        raise HTTPException(422, f"kind: unknown calibration kind {req.kind!r}; known: {sorted(KINDS)}")
    try:
        json.dumps(req.params, allow_nan=False)
        validate_params(req.kind, req.params)
    except (TypeError, ValueError) as e:
        raise HTTPException(422, str(e) if isinstance(e, ValueError) and "params." in str(e)
                            else "params: must be JSON")
    return await _start_job(ctx, req.kind, req.params)


@router.post("/calibrations/camera", response_model=Created, status_code=201, dependencies=[Depends(auth)],
             summary="camera intrinsics from uploaded board images or the configured camera")
async def start_camera(params: CameraParams = Body(default_factory=CameraParams),
                       ctx: ServerContext = Depends(context)):
    return await _start_job(ctx, "camera", params)


@router.post("/calibrations/arena", response_model=Created, status_code=201, dependencies=[Depends(auth)],
             summary="floor homography from the surveyed floor markers, seen by the configured camera")
async def start_arena(params: ArenaParams = Body(default_factory=ArenaParams),
                      ctx: ServerContext = Depends(context)):
    return await _start_job(ctx, "arena", params)


@router.post("/calibrations/robots", response_model=Created, status_code=201, dependencies=[Depends(auth)],
             responses=answers(409), summary="drive the configured robots one at a time and fit their calibration")
async def start_robots(params: RobotsParams = Body(default_factory=RobotsParams),
                       ctx: ServerContext = Depends(context)):
    return await _start_job(ctx, "robots", params)


@router.post("/calibrations/images", status_code=201, dependencies=[Depends(auth)], responses=answers(507),
             summary="upload a calibration image (raw body, at most 32 MiB) for the camera / arena kinds")
async def upload_image(request: Request, name: str = Query(..., max_length=69),
                       ctx: ServerContext = Depends(context)):
    check_image_name(name)
    size = await receive_file(request, ctx.settings.data_dir / IMAGES_DIR, name, MAX_IMAGE_BYTES, "image")
    return {"name": name, "bytes": size}


@router.get("/calibrations", summary="calibration runs")
def list_jobs(limit: int = Query(100, ge=1, le=1000), ctx: ServerContext = Depends(context)):
    from ..jsonable import jsonable as _jsonable
    return _jsonable(ctx.store.jobs(limit))


@router.get("/calibrations/{job_id:int}", summary="one calibration run (progress, result)")
def get_job(job_id: int = path_id(), ctx: ServerContext = Depends(context)):
    from ..jsonable import jsonable as _jsonable
    j = ctx.store.job(job_id)
    if j is None:
        raise HTTPException(404, f"no calibration run {job_id}")
    return _jsonable(j)


@router.post("/calibrations/{job_id:int}/cancel", response_model=Ok, dependencies=[Depends(auth)])
async def cancel_job(job_id: int = path_id(), ctx: ServerContext = Depends(context)):
    if ctx.store.job(job_id) is None:
        raise HTTPException(404, f"no calibration run {job_id}")
    return Ok(ok=ctx.jobs.cancel(job_id))
