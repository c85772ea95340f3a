"""FastAPI dependencies of the server's routes: the server's parts, the
token check and "are the robots free?".  Those that only read memory are
``async``: FastAPI runs them on the event loop, not in its thread pool (an
e-stop storm then needs no thread at all)."""
from __future__ import annotations

from fastapi import Depends, HTTPException, Path as PathParam
from starlette.requests import HTTPConnection

from ..limits import MAX_ID
from .context import ServerContext


async def context(conn: HTTPConnection) -> ServerContext:
    return conn.app.state.ctx


async def get_manager(ctx: ServerContext = Depends(context)):
    return ctx.manager


async def get_store(ctx: ServerContext = Depends(context)):
    return ctx.store


async def get_jobs(ctx: ServerContext = Depends(context)):
    return ctx.jobs


async def auth(conn: HTTPConnection) -> None:
    """401 unless the request carries the server's token (when it requires one).
    Named ``auth``: the OpenAPI document marks the operations that depend on it."""
    from ..server_guard import presented_token, token_ok
    settings = conn.app.state.ctx.settings
    if not settings.require_token:
        return
    if not token_ok(presented_token(dict(conn.headers)), settings.token):
        raise HTTPException(401, "a valid token is required (Authorization: Bearer <token>)",
                            headers={"WWW-Authenticate": "Bearer"})


def robots_free(ctx: ServerContext = Depends(context)) -> None:
    """409 while a hardware trial or a robot calibration drives the robots."""
    busy = ctx.robots_busy()
    if busy:
        raise HTTPException(409, busy)


def path_id():
    """A path id: a positive 32-bit integer."""
    return PathParam(..., ge=1, le=MAX_ID)


def trial_record(trial_id: int = path_id(), store=Depends(get_store)) -> dict:
    """The stored row of the path's trial (404 when there is none)."""
    rec = store.trial(trial_id)
    if rec is None:
        raise HTTPException(404, f"no trial {trial_id}")
    return rec
