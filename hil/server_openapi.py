"""The OpenAPI document of the GRF server, completed with what the routes
alone do not say: the security schemes (bearer token or ``X-HIL-Token``) on
the operations that need them, and every error the server answers, each with
the body it really sends (``{"detail": "..."}``)."""
from __future__ import annotations

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from .limits import UPLOAD_NAME_PATTERN
from .server_guard import SAFE_METHODS, is_stop_request

ERROR_SCHEMA = {"title": "Error", "type": "object", "required": ["detail"],
                "properties": {"detail": {"type": "string", "title": "Detail"}}}
SECURITY_SCHEMES = {
    "bearer": {"type": "http", "scheme": "bearer", "description": "the server's token (HIL_TOKEN)"},
    "hilToken": {"type": "apiKey", "in": "header", "name": "X-HIL-Token",
                 "description": "the server's token (HIL_TOKEN)"},
}
WHY = {
    400: "malformed request (e.g. a bad Content-Length)",
    401: "a valid token is required",
    403: "cross-origin request refused",
    404: "no such resource",
    409: "the resource is not in a state that allows this",
    411: "chunked body refused (send a Content-Length)",
    413: "request body too large",
    421: "the Host header names no host this server answers to",
    422: "invalid request: the detail names the field",
    503: "the server cannot do this now (storage, or a part not ready)",
    507: "storage full or failing: nothing was kept",
}
NOT_FOUND_WITHOUT_PARAM = {("post", "/trials")}         # replay_of names a trial


def answers(*codes: int, **why: str) -> dict:
    """The ``responses=`` of a route for the errors its handler (or a dependency
    of it) raises beyond the generic ones ``complete`` adds to every operation:
    each with the body the server sends.  ``why`` overrides a description
    (``answers(409, c409="...")``)."""
    return {c: {"description": why.get(f"c{c}", WHY[c]),
                "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Error"}}}}
            for c in codes}


def install_openapi(app: FastAPI, token_required: bool) -> None:
    """Replace ``app.openapi`` with one that completes the generated document."""
    def openapi():
        if app.openapi_schema is None:
            doc = get_openapi(title=app.title, version=app.version, description=app.description,
                              routes=app.routes)
            app.openapi_schema = complete(doc, app, token_required)
        return app.openapi_schema
    app.openapi = openapi


def flat_routes(routes):
    """Every route of ``routes``, those of included routers too (FastAPI >= 0.16x
    keeps an included router as one entry holding the router; older versions copy
    its routes in: both are handled)."""
    for r in routes:
        inner = getattr(r, "original_router", None)
        if inner is not None:
            yield from flat_routes(inner.routes)
        else:
            yield r


def _needs_auth(app: FastAPI) -> set[tuple[str, str]]:
    out = set()
    for r in flat_routes(app.routes):
        deps = getattr(r, "dependant", None)
        if deps is None:
            continue
        if any(getattr(d.call, "__name__", "") == "auth" for d in deps.dependencies):
            for m in r.methods:             # path_format: {job_id:int} as the document's {job_id}
                out.add((m.lower(), r.path_format))
    return out


def complete(doc: dict, app: FastAPI, token_required: bool) -> dict:
    comps = doc.setdefault("components", {})
    schemas = comps.setdefault("schemas", {})
    schemas["Error"] = ERROR_SCHEMA
    for k in ("HTTPValidationError", "ValidationError"):
        schemas.pop(k, None)
    comps["securitySchemes"] = SECURITY_SCHEMES
    authed = _needs_auth(app)
    _refine_inputs(doc)
    _set_content(doc, "/trials/{trial_id}/poses.csv", "text/csv", "binary")
    _set_content(doc, "/trials/{trial_id}/recording.rrd", "application/octet-stream", "binary")
    for path, item in doc.get("paths", {}).items():
        for method, op in item.items():
            if method not in ("get", "put", "post", "delete", "patch", "head", "options"):
                continue
            codes = {421}
            stop = is_stop_request(method.upper(), path.replace("{trial_id}", "1"))
            has_input = bool(op.get("parameters")) or "requestBody" in op
            if has_input:
                codes.add(422)
            if method.upper() not in SAFE_METHODS and not stop:
                codes |= {400, 403, 411, 413}
            if "{" in path or (method, path) in NOT_FOUND_WITHOUT_PARAM:
                codes.add(404)
            if (method, path) in authed:
                op["description"] = (op.get("description", "") + "\n\nNeeds the server's token "
                                     "when it requires one (beyond loopback, or --require-token).").strip()
                if token_required:
                    op["security"] = [{"bearer": []}, {"hilToken": []}]
                    codes.add(401)
            op.setdefault("responses", {}).update({str(c): r for c, r in answers(*sorted(codes)).items()})
    return doc


def allowed_methods(app: FastAPI, scope) -> list[str]:
    """Every method the routes of ``scope``'s path accept (for a 405's Allow)."""
    from starlette.routing import Match
    hits = [r for r in flat_routes(app.router.routes) if getattr(r, "methods", None)
            and r.matches({**scope, "type": "http"})[0] in (Match.FULL, Match.PARTIAL)]
    literal = [r for r in hits if "{" not in r.path]      # /calibrations/arena, not /calibrations/{job_id}
    return sorted({m for r in (literal or hits) for m in r.methods})


def _set_content(doc: dict, path: str, media: str, fmt: str) -> None:
    op = doc.get("paths", {}).get(path, {}).get("get")
    if op:
        op.setdefault("responses", {})["200"] = {
            "description": "the file", "content": {media: {"schema": {"type": "string", "format": fmt}}}}


def _refine_inputs(doc: dict) -> None:
    """Say in the document what the handlers check beyond their parameter types."""
    from .calibration_jobs import KINDS
    schemas = doc.get("components", {}).get("schemas", {})
    kind = schemas.get("JobRequest", {}).get("properties", {}).get("kind")
    if kind is not None:
        kind["enum"] = sorted(KINDS)
    up = doc.get("paths", {}).get("/recordings", {}).get("post")
    if up:
        for prm in up.get("parameters", []):
            if prm.get("name") == "name":
                prm["schema"]["pattern"] = UPLOAD_NAME_PATTERN
        up["requestBody"] = {"required": True, "description": "a Motive CSV export (at most 64 MiB)",
                             "content": {"text/csv": {"schema": {"type": "string", "minLength": 1}}}}
    if "LabConfig" in schemas:
        for path, method in (("/config", "put"),):   # not /config/validate: it answers 200 {valid: false}
            op = doc.get("paths", {}).get(path, {}).get(method)
            if op and "requestBody" in op:
                op["requestBody"]["content"] = {
                    "application/json": {"schema": {"$ref": "#/components/schemas/LabConfig"}}}
