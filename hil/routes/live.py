"""The live WebSocket: trial ticks and states, and (``health=1``) the status
page's health messages."""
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
    # health=1 (the status page): also a "health" message about every 0.25 s,
    # during a hardware trial right after one of its ticks (live_health.HealthCadence)
    from ..live_health import HealthCadence
    from ..server_guard import ws_subprotocol
    from ..jsonable import jsonable as _jsonable
    ctx = websocket.app.state.ctx
    manager, hub = ctx.manager, ctx.hub
    await websocket.accept(subprotocol=ws_subprotocol(websocket.scope.get("subprotocols")))
    q: asyncio.Queue = asyncio.Queue(maxsize=256)
    hub.subscribers.add(q)
    loop = asyncio.get_running_loop()
    recv = get = beat = None
    try:
        active = [{"id": h.id, "mode": h.mode, "state": h.state} for h in manager.handles.values()
                  if h.state in ("created", "starting", "running")]
        await websocket.send_json({"type": "hello", "active": active,
                                   "arena": _jsonable(ctx.config.arena.model_dump())})
        recv = asyncio.ensure_future(websocket.receive())
        get = asyncio.ensure_future(q.get())
        # beat: the health message being computed ("compute") or the timer before the next ("timer")
        beat = asyncio.ensure_future(asyncio.to_thread(_health_text, manager)) if health else None
        beat_kind, cadence = "compute", HealthCadence(loop.time())
        while True:
            done, _ = await asyncio.wait({t for t in (recv, get, beat) if t is not None},
                                         return_when=asyncio.FIRST_COMPLETED)
            if beat is not None and beat in done:
                if beat_kind == "compute":
                    await websocket.send_text(beat.result())
                    wait_s = cadence.sent(loop.time(), manager.running_hardware() is not None)
                    beat, beat_kind = asyncio.ensure_future(asyncio.sleep(wait_s)), "timer"
                else:
                    beat, beat_kind = asyncio.ensure_future(asyncio.to_thread(_health_text, manager)), "compute"
            if recv in done:
                m = recv.result()
                if m.get("type") == "websocket.disconnect":
                    break
                recv = asyncio.ensure_future(websocket.receive())
            if get in done:
                msg = get.result()
                get = asyncio.ensure_future(q.get())
                if trial is None or msg.get("trial") == trial:
                    await websocket.send_json(msg)
                if beat_kind == "timer" and cadence.after(msg, loop.time()):
                    beat.cancel()
                    beat, beat_kind = asyncio.ensure_future(asyncio.to_thread(_health_text, manager)), "compute"
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        hub.subscribers.discard(q)
        for t in (recv, get, beat):
            if t is not None:
                t.cancel()
