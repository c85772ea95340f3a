"""The live WebSocket: trial ticks and states, and (``health=1``) the status
page's health messages; every message is built and encoded once for all
clients (:mod:`hil.live_hub`), a slow client drops its oldest messages."""
from __future__ import annotations

import asyncio
import json
from typing import Optional

from fastapi import APIRouter, WebSocket
from starlette.websockets import WebSocketDisconnect

router = APIRouter()


def _health_text(manager) -> str:          # in a worker thread: figures and their JSON
    from ..jsonable import jsonable as _jsonable
    try:
        return json.dumps(_jsonable(manager.health()), separators=(",", ":"))
    except Exception as e:           # a health figure failed: say so, keep going
        return json.dumps({"type": "health", "error": f"{type(e).__name__}: {e}"})


@router.websocket("/ws")
async def ws(websocket: WebSocket, trial: Optional[int] = None, health: bool = False):
    # Host, Origin and token were checked by GuardMiddleware.
    # health=1 (the status page): also the "health" message, built once per beat for every page
    # (about every 0.25 s; during a hardware trial right after one of its ticks: hil.live_hub.Hub.health_loop)
    from ..jsonable import jsonable as _jsonable
    from ..live_hub import HEALTH
    from ..server_guard import ws_subprotocol
    ctx = websocket.app.state.ctx
    manager, hub = ctx.manager, ctx.hub
    await websocket.accept(subprotocol=ws_subprotocol(websocket.scope.get("subprotocols")))
    if health and hub.health_source is None:
        hub.health_source = lambda: (_health_text(manager), manager.running_hardware() is not None)
    q = hub.subscribe(health)
    recv = get = None
    try:
        active = [{"id": h.id, "mode": h.mode, "state": h.state} for h in list(manager.handles.values())
                  if h.state in ("created", "starting", "running")]
        await websocket.send_json({"type": "hello", "active": active,
                                   "arena": _jsonable(ctx.config.arena.model_dump())})
        recv = asyncio.ensure_future(websocket.receive())
        get = asyncio.ensure_future(q.get())
        while True:
            done, _ = await asyncio.wait({recv, get}, return_when=asyncio.FIRST_COMPLETED)
            if recv in done:
                m = recv.result()
                if m.get("type") == "websocket.disconnect":
                    break
                recv = asyncio.ensure_future(websocket.receive())
            if get in done:
                of, text = get.result()
                get = asyncio.ensure_future(q.get())
                if trial is None or of is HEALTH or of == trial:
                    await websocket.send_text(text)     # encoded once for every client (hil.live_hub)
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        hub.unsubscribe(q)
        for t in (recv, get):
            if t is not None:
                t.cancel()
