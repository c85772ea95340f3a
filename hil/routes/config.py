"""The lab configuration: read, replace, validate."""
from __future__ import annotations

import asyncio
from typing import Any

from fastapi import APIRouter, Body, Depends, HTTPException

from ..api_models import ValidateResult
from ..lab_config import LabConfig, LabConfigError, parse_lab_config
from ..server_openapi import answers
from .context import ServerContext
from .deps import auth, context, robots_free

router = APIRouter()


@router.get("/config", response_model=LabConfig, summary="the lab configuration")
async def get_config(ctx: ServerContext = Depends(context)):
    return ctx.config


@router.put("/config", response_model=LabConfig, dependencies=[Depends(auth), Depends(robots_free)],
            responses=answers(409, 507), summary="replace the lab configuration")
async def put_config(cfg: dict[str, Any] = Body(...), ctx: ServerContext = Depends(context)):
    from ..device_lock import DeviceLockError
    try:
        new = parse_lab_config(cfg, ctx.folders())
    except LabConfigError as e:
        raise HTTPException(422, str(e))
    try:
        return await asyncio.to_thread(ctx.update_config, lambda _: new)
    except DeviceLockError as e:
        raise HTTPException(409, str(e))
    except OSError as e:
        raise HTTPException(507, f"cannot write the lab configuration: {e.strerror or e}")


@router.post("/config/validate", response_model=ValidateResult, summary="check a lab configuration")
async def validate_config(cfg: dict[str, Any] = Body(...), ctx: ServerContext = Depends(context)):
    try:
        parse_lab_config(cfg, ctx.folders())
        return ValidateResult(valid=True)
    except LabConfigError as e:
        return ValidateResult(valid=False, errors=str(e))
