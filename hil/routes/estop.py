"""The e-stop: every robot stops now, whatever is running (no token needed)."""
from __future__ import annotations

from fastapi import APIRouter, Depends

from ..api_models import EstopResult
from .deps import get_manager

router = APIRouter()


@router.post("/estop", response_model=EstopResult, summary="stop every robot now, whatever is running")
async def estop(manager=Depends(get_manager)):
    return manager.estop_all()
