"""The status page and the server's description."""
from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, Depends
from fastapi.responses import FileResponse

from ..lab_config import is_loopback
from .context import ServerContext
from .deps import context

STATIC = Path(__file__).resolve().parents[1] / "static"
router = APIRouter()


@router.get("/", include_in_schema=False)
async def index():
    return FileResponse(STATIC / "index.html")


@router.get("/api", summary="server information")
async def info(ctx: ServerContext = Depends(context)):
    from ..jsonable import jsonable as _jsonable
    s = ctx.settings
    return {"name": "grf-server", "version": "0.1.0", "token_required": s.require_token,
            "loopback_only": is_loopback(s.host), "modes": ["hardware", "fallback", "replay"],
            "recovery": _jsonable(ctx.recovery)}
