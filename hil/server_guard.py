"""Request guards of the GRF server, as one ASGI middleware in front of the app.

* **Host allow-list** (DNS rebinding): a page on ``rebind.attacker.example``
  whose name resolves to 127.0.0.1 sends ``Host`` and ``Origin`` that match
  each other, so comparing them proves nothing.  Only the names the server is
  reached by are served: the loopback names with the server's port by
  default, more with ``hil serve --allowed-host``.  Other hosts get 421
  (WebSocket: closed before the handshake completes).
* **Origin**: every state change (POST/PUT/PATCH/DELETE) and the WebSocket
  must carry no ``Origin`` (curl, scripts) or one naming an allowed host.
* **Stop and e-stop** (``POST /estop``, ``POST /trials/{id}/stop``) pass
  whatever their Host, Origin, token or body framing (chunked, any size; the
  body is never read): they only make robots safer.  A rebinding page can
  stop a trial, never start one.
* **Body limits** for everything else (Content-Length up front; chunked
  refused with 411, too large with 413).
* **WebSocket token**: with a token required, ``/ws`` needs it too (header,
  or the subprotocol ``hil-token.<token>`` for browsers, which cannot set
  headers on a WebSocket).
* **Access log**: one line per state-changing request (and per refused
  WebSocket) to ``DATA/access.log`` and the ``hil.access`` logger: UTC
  time, peer, method, path, status, token valid/invalid/none, trial id.  The
  token itself, headers and query strings are never written.
"""
from __future__ import annotations

import hmac
import json
import logging
import re
import sys
import time
from pathlib import Path
from typing import Iterable
from urllib.parse import urlsplit

SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "[::1]")
TEST_CLIENT_HOST = "testserver"         # starlette's TestClient; accepted only in-process (no port known)
WS_TOKEN_PREFIX = "hil-token."
WS_SUBPROTOCOL = "hil"
_STOP_RE = re.compile(r"^/(estop|trials/[^/]{1,32}/stop)/?$")
_TRIAL_RE = re.compile(r"^/trials/(\d{1,10})(/|$)")

access_logger = logging.getLogger("hil.access")


def is_stop_request(method: str, path: str) -> bool:
    return method == "POST" and _STOP_RE.match(path) is not None


class HostPolicy:
    """Which ``Host`` (and ``Origin`` netloc) values this server answers to.

    ``allowed`` entries are ``name`` or ``name:port``; a bare name means the
    server's port.  ``port=None`` (an app used in-process, no listener known)
    accepts the loopback names on any port and the TestClient's name."""

    def __init__(self, port: int | None, allowed: Iterable[str] = ()):
        self.port = port
        self.any_port: set[str] = set()
        self.exact: set[str] = set()
        names = [*LOOPBACK_NAMES, *(a.strip().lower() for a in allowed if a and a.strip())]
        for n in names:
            name, p = split_host(n)
            if p is not None:
                self.exact.add(f"{name}:{p}")
            elif port is None:
                self.any_port.add(name)
            else:
                self.exact.add(f"{name}:{port}")
                if port == 80:
                    self.exact.add(name)
        if port is None:
            self.any_port.add(TEST_CLIENT_HOST)

    def allows(self, host: str | None) -> bool:
        if not host:
            return False
        host = host.strip().lower()
        if host in self.exact:
            return True
        name, _ = split_host(host)
        return name in self.any_port

    def describe(self) -> str:
        return ", ".join(sorted(self.exact | {f"{n}:*" for n in self.any_port}))


def split_host(value: str) -> tuple[str, int | None]:
    """``"[::1]:8000"`` -> ``("[::1]", 8000)``; ``"localhost"`` -> ``("localhost", None)``;
    anything malformed comes back whole (and so matches no allowed name)."""
    value = value.strip().lower()
    if value.startswith("["):
        end = value.find("]")
        if end < 0:
            return value, None
        name, rest = value[:end + 1], value[end + 1:]
    elif value.count(":") == 1:
        name, rest = value.split(":")
        rest = ":" + rest
    else:
        name, rest = value, ""
    if not rest:
        return name, None
    if rest.startswith(":") and rest[1:].isdigit() and 1 <= len(rest) - 1 <= 5:
        return name, int(rest[1:])
    return value, None


def origin_allowed(origin: str | None, policy: HostPolicy) -> bool:
    """No Origin (curl, scripts, the CLI) or an http(s) origin whose host is
    allowed.  ``null`` origins (sandboxed frames, files) are refused."""
    if origin is None:
        return True
    try:
        parts = urlsplit(origin.strip())
    except ValueError:
        return False
    if parts.scheme not in ("http", "https") or not parts.netloc:
        return False
    netloc = parts.netloc.lower()
    if ":" not in netloc.rsplit("]", 1)[-1]:         # default port of the scheme
        netloc += ":80" if parts.scheme == "http" else ":443"
    return policy.allows(netloc)


def presented_token(headers: dict[str, str]) -> str | None:
    h = headers.get("authorization") or ""
    if h.lower().startswith("bearer "):
        return h[7:].strip() or None
    if headers.get("x-hil-token"):
        return headers["x-hil-token"].strip() or None
    for proto in (headers.get("sec-websocket-protocol") or "").split(","):
        proto = proto.strip()
        if proto.startswith(WS_TOKEN_PREFIX):
            return proto[len(WS_TOKEN_PREFIX):] or None
    return None


def read_token_file(path: str | Path) -> str:
    """The token a file holds; ValueError (one line) when the file is readable
    or writable by group or others (``chmod 600 FILE``) or not a regular file."""
    import os
    import stat
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC | getattr(os, "O_NOFOLLOW", 0))
    except OSError as e:
        raise ValueError(f"token file {path}: cannot read it: {e.strerror or e}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ValueError(f"token file {path}: not a regular file")
        if st.st_mode & 0o077:
            raise ValueError(f"token file {path} is readable by group or others (mode "
                             f"{stat.S_IMODE(st.st_mode):04o}): chmod 600 {path}")
        with os.fdopen(os.dup(fd), "rb") as f:
            data = f.read(1 << 16)
    finally:
        os.close(fd)
    try:
        return data.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise ValueError(f"token file {path}: not UTF-8 text") from None


def token_ok(got: str | None, token: str | None) -> bool:
    return bool(got) and bool(token) and hmac.compare_digest(got.encode(), token.encode())


# on every HTTP answer (the status page above all): no other site may frame it (clickjacking)
NO_FRAMING = [(b"x-frame-options", b"DENY"), (b"content-security-policy", b"frame-ancestors 'none'")]


class AccessLog:
    """Appends one line per state-changing request; never raises."""

    def __init__(self, path: Path | None):
        self.path = path
        self._f = None
        self._failed = False

    def write(self, peer, method: str, path: str, status: int, token: str, trial: int | None) -> None:
        now = time.time()                  # one clock read: seconds and milliseconds of the same instant
        when = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(now)) + f".{int(now * 1000) % 1000:03d}Z"
        who = f"{peer[0]}:{peer[1]}" if peer else "-"
        line = (f"{when} {who} {method} {_printable(path)} {status} token={token} "
                f"trial={trial if trial is not None else '-'}")
        access_logger.info(line)
        if self.path is None or self._failed:
            return
        try:
            if self._f is None:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._f = open(self.path, "a", encoding="utf-8", buffering=1)
            self._f.write(line + "\n")
        except OSError as e:                 # a full disk must not take requests down
            self._failed = True
            print(f"hil serve: access log {self.path} not written: {e}", file=sys.stderr)

    def close(self) -> None:
        if self._f is not None:
            try:
                self._f.close()
            except OSError:
                pass
            self._f = None


def _printable(path: str) -> str:
    path = path[:200]
    return "".join(c if 32 < ord(c) < 127 else "%%%02X" % (ord(c) & 0xFF) for c in path)


class GuardMiddleware:
    """Pure ASGI middleware (no BaseHTTPMiddleware: streaming uploads and
    the e-stop go straight through)."""

    def __init__(self, app, *, policy: HostPolicy, require_token: bool, token: str | None,
                 access_log: AccessLog, max_body: int, max_upload: int,
                 upload_paths: tuple[str, ...] = ("/recordings",), max_websockets: int = 64):
        self.app = app
        self.policy, self.require_token, self.token = policy, require_token, token
        self.log, self.max_body, self.max_upload = access_log, max_body, max_upload
        self.upload_paths = frozenset(upload_paths)
        self.max_websockets = max_websockets
        self.websockets = 0

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http":
            return await self._http(scope, receive, send)
        if scope["type"] == "websocket":
            return await self._ws(scope, receive, send)
        return await self.app(scope, receive, send)

    # -------------------------------------------------------------- http
    async def _http(self, scope, receive, send):
        method, path = scope["method"], scope["path"]
        headers = _headers(scope)
        changing = method not in SAFE_METHODS
        status_box = {"status": 500, "trial": _trial_of(path)}
        token = "none"
        if changing:
            got = presented_token(headers)
            token = "none" if got is None else ("valid" if token_ok(got, self.token) else "invalid")

        async def sending(msg):
            if msg["type"] == "http.response.start":
                status_box["status"] = msg["status"]
                status_box["started"] = True
                msg = dict(msg, headers=list(msg.get("headers") or ()) + NO_FRAMING)   # never framed
            elif (msg["type"] == "http.response.body" and status_box["trial"] is None
                  and status_box["status"] == 201 and path.rstrip("/") == "/trials"):
                try:
                    status_box["trial"] = int(json.loads(msg.get("body", b"") or b"{}").get("id"))
                except (ValueError, TypeError, AttributeError):
                    pass
            await send(msg)

        try:
            refusal = None if is_stop_request(method, path) else self._refusal(method, path, headers)
            if refusal is not None:
                await _json(sending, *refusal)
                return
            try:
                await self.app(scope, receive, sending)
            except Exception as e:          # never a bare 500 page (and never after a response began)
                logging.getLogger("hil.server").exception("%s %s failed", method, _printable(path))
                if not status_box.get("started"):
                    await _json(sending, 500, f"internal error: {type(e).__name__}")
        finally:
            if changing:
                self.log.write(scope.get("client"), method, path, status_box["status"], token,
                               status_box["trial"])

    def _refusal(self, method, path, headers) -> tuple[int, str] | None:
        if not self.policy.allows(headers.get("host")):
            return 421, ("this server does not answer to that Host name "
                         "(hil serve --allowed-host NAME adds one)")
        if method in SAFE_METHODS:
            return None
        if not origin_allowed(headers.get("origin"), self.policy):
            # A page from another site in the lab PC's browser must not drive robots.
            return 403, "cross-origin request refused"
        limit = self.max_upload if path in self.upload_paths else self.max_body
        cl = headers.get("content-length")
        if cl is None and "chunked" in headers.get("transfer-encoding", "").lower():
            return 411, "send a Content-Length (chunked bodies are not accepted)"
        if cl is not None:
            if not cl.strip().isdigit():
                return 400, "bad Content-Length"
            if int(cl) > limit:
                return 413, f"request body over {limit} bytes"
        return None

    # --------------------------------------------------------- websocket
    async def _ws(self, scope, receive, send):
        headers = _headers(scope)
        reason = None
        if not self.policy.allows(headers.get("host")):
            reason = "host"
        elif not origin_allowed(headers.get("origin"), self.policy):
            reason = "origin"
        elif self.require_token and not token_ok(presented_token(headers), self.token):
            reason = "token"
        elif self.websockets >= self.max_websockets:
            reason = "too many websockets"
        if reason is not None:
            await receive()                                   # websocket.connect
            await send({"type": "websocket.close", "code": 1008, "reason": ""})
            got = presented_token(headers)
            self.log.write(scope.get("client"), "WS", scope["path"], 403,
                           "none" if got is None else ("valid" if token_ok(got, self.token) else "invalid"),
                           None)
            return
        self.websockets += 1
        try:
            await self.app(scope, receive, send)
        finally:
            self.websockets -= 1


def ws_subprotocol(offered: Iterable[str]) -> str | None:
    """The subprotocol to accept: ``hil`` when the client offered it (browsers
    that send their token as ``hil-token.<token>`` offer ``hil`` beside it)."""
    return WS_SUBPROTOCOL if WS_SUBPROTOCOL in list(offered or ()) else None


def _headers(scope) -> dict[str, str]:
    out: dict[str, str] = {}
    for k, v in scope.get("headers") or ():
        key = k.decode("latin-1").lower()
        val = v.decode("latin-1")
        out[key] = f"{out[key]}, {val}" if key in out and key != "host" else val
    return out


def _trial_of(path: str) -> int | None:
    m = _TRIAL_RE.match(path)
    return int(m.group(1)) if m else None


async def _json(send, status: int, detail: str) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})
