"""The e-stop: every robot stops now, whatever is running (no token needed).

Two doors, one answer.  The route below serves ``POST /estop`` through the
FastAPI app (in-process clients, ``/estop/``, a query string, proxied
requests).  ``hil serve`` answers a plain ``POST /estop`` at the connection
(:class:`EstopDoor`, called by :mod:`hil.server_conn` once h11 has parsed the
request head): the same e-stop (``TrialManager.estop_all``), the same JSON
body, the same headers (the guard's no-framing headers included) and the
same access-log line as the route behind :class:`~hil.server_guard.GuardMiddleware`,
without the app's routing and middleware, so an e-stop storm is answered in
a fraction of the time (bench/bench_estop_storm.py).
"""
from __future__ import annotations

import json
import logging

from fastapi import APIRouter, Depends
from pydantic import TypeAdapter

from ..api_models import EstopResult
from ..server_guard import NO_FRAMING, GuardMiddleware, _headers, presented_token, token_ok
from .deps import get_manager

router = APIRouter()

ESTOP_PATH = "/estop"


@router.post(ESTOP_PATH, response_model=EstopResult, summary="stop every robot now, whatever is running")
async def estop(manager=Depends(get_manager)):
    return manager.estop_all()


class EstopDoor:
    """``POST /estop`` answered without the app: what the route and the guard
    middleware would send.  ``answer`` runs on the event loop, as the route does."""

    def __init__(self, manager, access_log, token: str | None):
        self.manager, self.log, self.token = manager, access_log, token
        self._result = TypeAdapter(EstopResult)     # FastAPI's response_model serialisation
        self._tail = list(NO_FRAMING)

    def answer(self, client, headers) -> tuple[int, list[tuple[bytes, bytes]], bytes]:
        """E-stop now; (status, response headers, body).  ``headers``: the request's
        (name lower-case, value) pairs, for the access log's token=... field."""
        status = 500
        try:
            result = self.manager.estop_all()
            body = self._result.dump_json(self._result.validate_python(result), by_alias=True)
            status = 200
        except Exception as e:            # as GuardMiddleware answers an endpoint's exception
            logging.getLogger("hil.server").exception("POST /estop failed")
            body = json.dumps({"detail": f"internal error: {type(e).__name__}"}).encode()
        finally:
            self.log.write(client, "POST", ESTOP_PATH, status, self._token_seen(headers), None)
        return status, [(b"content-length", str(len(body)).encode()),
                        (b"content-type", b"application/json"), *self._tail], body

    def _token_seen(self, headers) -> str:
        got = presented_token(_headers({"headers": headers}))
        return "none" if got is None else ("valid" if token_ok(got, self.token) else "invalid")


def estop_door(app) -> EstopDoor | None:
    """The door for ``app`` (built by :func:`hil.grf_server.create_app`), with its
    guard middleware's access log and token; None when the app has no guard."""
    for m in getattr(app, "user_middleware", ()):
        if m.cls is GuardMiddleware:
            return EstopDoor(app.state.ctx.manager, m.kwargs["access_log"], m.kwargs["token"])
    return None
