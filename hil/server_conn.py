"""Connection limits for ``hil serve`` so that stop and e-stop stay reachable.

uvicorn's h11 protocol arms no timer while a request's head is being read:
a client that connects and sends half a request line holds its socket (and a
file descriptor) forever, and at the open-file limit ``accept`` fails with
EMFILE, which makes asyncio stop accepting for a second at a time: /estop
times out.  ``GuardedH11`` adds, per connection:

* a **header deadline**: the request head must be complete within
  ``header_timeout_s`` of the connection (or of the first byte of the next
  request on a kept-alive connection), however slowly it trickles in;
* a **body idle timeout**: while a body is being read, at most
  ``body_timeout_s`` between two reads;
* a **connection cap** kept below the open-file limit: a new connection
  beyond ``max_connections`` closes the oldest connection that is waiting for
  a request (half-open, or kept alive between requests), so a flood of idle
  sockets never locks out a new /estop; then the oldest connection still
  reading a request body (a body trickled just under the body timeout).  When every connection is busy a few
  reserve connections are still admitted, for stop and e-stop only (503 for
  anything else); beyond those a new connection gets 503 at once.

``raise_nofile_limit`` raises the soft RLIMIT_NOFILE to the hard one at
start, and ``plan_limits`` keeps the cap (plus what accept bursts can add)
below it; ``BoundedAcceptLoop`` bounds those bursts while the kernel's accept
queue stays deep.

**The e-stop door.**  With ``ConnectionGuard.estop`` set (``hil serve``: the
app's :class:`hil.routes.estop.EstopDoor`), a ``POST /estop`` is answered here
as soon as h11 has parsed its head, without the app's routing and middleware.
Its answer is queued behind every request already handed to the app (a
trial's start that came first is seen first, as with the route); meanwhile
the connection's further bytes wait in h11's buffer.  Then the e-stop runs,
one write sends the whole response, and those bytes are handled (a body is
skipped, as uvicorn skips a body the app did not read; pipelined requests
follow).  A request the app must see as it is (an Upgrade, proxy headers)
takes the app's route.
"""
from __future__ import annotations

import asyncio
import resource
import time
from dataclasses import dataclass

import h11
from h11._connection import DEFAULT_MAX_INCOMPLETE_EVENT_SIZE
from uvicorn.protocols.http.flow_control import CLOSE_HEADER
from uvicorn.protocols.http.h11_impl import STATUS_PHRASES, H11Protocol
from uvicorn.protocols.utils import get_client_addr

from .server_guard import is_stop_request

FD_RESERVE = 128          # descriptors kept for SQLite, links, pose sockets, child pipes, logs
RESERVE_CONNECTIONS = 16  # beyond the cap: stop / e-stop only
HEAD_GRACE_S = 0.5        # a connection waiting for its head this long is evicted before body readers
ACCEPT_BURST = 64         # sockets accepted per readiness event (asyncio takes `backlog` at once)
LISTEN_BACKLOG = 4096     # the kernel's queue of connections waiting for accept (no descriptor yet)


def raise_nofile_limit() -> int:
    """Soft RLIMIT_NOFILE -> hard limit (when allowed); returns the soft limit in force."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = hard if hard != resource.RLIM_INFINITY else max(soft, 65536)
    if want > soft:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))
            soft = want
        except (ValueError, OSError):
            pass
    return soft


@dataclass(frozen=True)
class Limits:
    max_connections: int
    backlog: int          # the kernel's accept queue


def plan_limits(nofile: int, want_connections: int) -> Limits:
    """A connection cap that fits in ``nofile`` descriptors with the reserve,
    two accept bursts and the other descriptors the server needs."""
    room = nofile - FD_RESERVE - RESERVE_CONNECTIONS - 2 * ACCEPT_BURST
    if room < 16:
        raise ValueError(f"open-file limit {nofile} is too low to serve (raise ulimit -n)")
    return Limits(max_connections=max(16, min(want_connections, room)), backlog=LISTEN_BACKLOG)


class BoundedAcceptLoop(asyncio.SelectorEventLoop):
    """asyncio accepts up to ``backlog`` sockets in one go: with a deep kernel
    queue (so a burst of connects never drops the e-stop's SYN) that could
    open thousands of descriptors at once and hit EMFILE, after which asyncio
    stops accepting for a second.  Accept at most ``ACCEPT_BURST`` per event
    (``uvicorn --loop hil.server_conn:BoundedAcceptLoop``)."""

    def _accept_connection(self, protocol_factory, sock, sslcontext=None, server=None, backlog=100,
                           *args, **kwargs):
        return super()._accept_connection(protocol_factory, sock, sslcontext, server,
                                          min(backlog, ACCEPT_BURST), *args, **kwargs)


class ConnectionGuard:
    def __init__(self, max_connections: int, header_timeout_s: float = 5.0, body_timeout_s: float = 10.0):
        self.max_connections = int(max_connections)
        self.header_timeout_s = float(header_timeout_s)
        self.body_timeout_s = float(body_timeout_s)
        self.waiting: dict["GuardedH11", None] = {}      # oldest first
        self.reading: dict["GuardedH11", None] = {}      # reading a request body, oldest first
        self.closing: set["GuardedH11"] = set()          # closed by us, connection_lost still to come
        self.estop = None      # an EstopDoor (hil.routes.estop): POST /estop answered at the connection
        self.evicted = 0
        self.evicted_bodies = 0
        self.refused = 0
        self.timed_out = 0

    def protocol_class(self) -> type:
        return type("GuardedH11Protocol", (GuardedH11,), {"guard": self})

    def live(self, connections) -> int:
        return len(connections) - len(self.closing)

    def close(self, proto: "GuardedH11") -> None:
        self.waiting.pop(proto, None)
        self.reading.pop(proto, None)
        if not proto.transport.is_closing():
            self.closing.add(proto)
            proto.transport.close()

    def admit(self, proto: "GuardedH11") -> str:
        """``ok``, ``reserve`` (stop / e-stop only) or ``refused``.  Evicted first:
        connections waiting for a request head longer than ``HEAD_GRACE_S``
        (half-open, idle kept-alive), then the oldest connections reading a body
        (a body trickled just under the body timeout must not hold its place
        forever), and only then younger waiting ones: a new e-stop whose head
        is still on its way is not cut by the connections that came after it."""
        over = self.live(proto.connections) - self.max_connections
        if over <= 0:
            return "ok"
        now = proto.loop.time()
        over = self._evict(self.waiting, over, proto, lambda t: now - t >= HEAD_GRACE_S, "evicted")
        over = self._evict(self.reading, over, proto, lambda t: True, "evicted_bodies")
        over = self._evict(self.waiting, over, proto, lambda t: True, "evicted")
        if over <= 0:
            return "ok"
        if over <= RESERVE_CONNECTIONS:
            return "reserve"
        self.refused += 1
        return "refused"


    def _evict(self, conns: dict, over: int, proto, old_enough, counter: str) -> int:
        while over > 0 and conns:
            victim, since = next(iter(conns.items()))
            if victim is not proto and not old_enough(since):
                break                              # the oldest is young: so are the rest
            conns.pop(victim, None)
            if victim is proto:
                continue
            if not _closing(victim):
                self.close(victim)
                setattr(self, counter, getattr(self, counter) + 1)
                over -= 1
        return over


def _closing(c) -> bool:
    t = getattr(c, "transport", None)
    return t is None or t.is_closing()


async def _stop_only(app, scope, receive, send):
    if scope["type"] == "http" and is_stop_request(scope["method"], scope["path"]):
        return await app(scope, receive, send)
    if scope["type"] == "websocket":
        await receive()
        await send({"type": "websocket.close", "code": 1013, "reason": ""})      # try again later
        return
    body = b'{"detail":"server busy: too many connections (stop and e-stop still served)"}'
    await send({"type": "http.response.start", "status": 503,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close")]})
    await send({"type": "http.response.body", "body": body})


_BUSY_BODY = b'{"detail":"server busy: too many connections, retry shortly"}'
_BUSY = (b"HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\nconnection: close\r\n"
         b"content-length: %d\r\n\r\n" % len(_BUSY_BODY)) + _BUSY_BODY


_APP_HEADERS = frozenset({b"upgrade", b"x-forwarded-for", b"x-forwarded-proto"})


class _EstopConnection(h11.Connection):
    """h11's server side with the e-stop door: a parsed ``POST /estop`` head is
    offered to ``door``; once taken (``held``) no further event is handed out
    until it is answered (bytes that come meanwhile wait in h11's buffer)."""
    door = None
    held = False

    def next_event(self):
        if self.held:
            return h11.NEED_DATA
        event = super().next_event()
        if (type(event) is h11.Request and event.target == b"/estop" and event.method == b"POST"
                and self.door is not None and self.door(event)):
            self.held = True
            return h11.NEED_DATA
        return event


class GuardedH11(H11Protocol):
    guard: ConnectionGuard

    def __init__(self, config, *args, **kwargs) -> None:
        super().__init__(config, *args, **kwargs)
        self._estop_headers: list | None = None     # an e-stop taken, its answer queued
        self._close_after_estop = False
        if self.guard.estop is not None:
            size = config.h11_max_incomplete_event_size
            self.conn = _EstopConnection(h11.SERVER, DEFAULT_MAX_INCOMPLETE_EVENT_SIZE if size is None else size)
            self.conn.door = self._take_estop

    def connection_made(self, transport) -> None:  # type: ignore[override]
        self._read_timer: asyncio.TimerHandle | None = None
        super().connection_made(transport)
        verdict = self.guard.admit(self)
        if verdict == "refused":
            transport.write(_BUSY)
            self.guard.close(self)
            return
        if verdict == "reserve":
            inner = self.app

            async def app(scope, receive, send):
                return await _stop_only(inner, scope, receive, send)
            self.app = app
            self._arm(min(self.guard.header_timeout_s, 2.0))
            return
        self.guard.waiting[self] = self.loop.time()
        self._arm(self.guard.header_timeout_s)

    def connection_lost(self, exc) -> None:
        self._disarm()
        self.guard.waiting.pop(self, None)
        self.guard.reading.pop(self, None)
        self.guard.closing.discard(self)
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        self._follow()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        self._follow()

    def shutdown(self) -> None:
        if self._estop_headers is not None:
            self._close_after_estop = True         # answered first, then closed
            return
        super().shutdown()

    def send_400_response(self, msg: str) -> None:
        if self.conn.our_state is not h11.SEND_RESPONSE:      # the e-stop was answered: a bad body after it
            self.guard.close(self)
            return
        super().send_400_response(msg)

    # ----------------------------------------------------- the e-stop door
    def _take_estop(self, event) -> bool:
        if self.transport.is_closing():
            return False
        headers = list(event.headers)        # names lower-case, as in the ASGI scope
        if any(name in _APP_HEADERS for name, _ in headers):
            return False
        self._estop_headers = headers
        self.loop.call_soon(self._answer_estop)     # behind the requests handed to the app before it
        return True

    def _answer_estop(self) -> None:
        headers, self._estop_headers = self._estop_headers, None
        self.conn.held = False
        status, extra, body = self.guard.estop.answer(self.client, headers)
        if self.transport.is_closing():              # closed meanwhile: the e-stop is done, nobody to tell
            return
        keep_alive = (time.monotonic() < self.deadline and CLOSE_HEADER not in headers
                      and not self._close_after_estop)
        out_headers = self.server_state.default_headers + extra + ([] if keep_alive else [CLOSE_HEADER])
        if self.access_log:
            self.access_logger.info('%s - "%s %s HTTP/%s" %d', get_client_addr({"client": self.client}),
                                    "POST", "/estop", self.conn.their_http_version.decode("ascii"), status)
        out = self.conn.send(h11.Response(status_code=status, headers=out_headers, reason=STATUS_PHRASES[status]))
        out += self.conn.send(h11.Data(data=body)) + self.conn.send(h11.EndOfMessage())
        self.transport.write(out)                    # one write: head and body
        if self.conn.our_state is h11.MUST_CLOSE or not keep_alive:
            self.conn.send(h11.ConnectionClosed())
            self.transport.close()
        H11Protocol.on_response_complete(self)       # keep-alive timer, reading resumed
        if not self.transport.is_closing():
            self.handle_events()                     # its body (skipped), pipelined requests
        self._follow()

    def handle_websocket_upgrade(self, event) -> None:
        self._upgraded = True          # the transport now belongs to the WebSocket protocol
        self._disarm()
        self.guard.waiting.pop(self, None)
        super().handle_websocket_upgrade(event)

    # ------------------------------------------------------------------
    def _follow(self) -> None:
        """Re-arm the read timer for the state the request is in."""
        if getattr(self, "_upgraded", False):
            return
        if self.transport.is_closing():
            self._disarm()
            return
        if self._estop_headers is not None:          # an e-stop about to be answered: not evictable
            self._disarm()
            self.guard.waiting.pop(self, None)
            self.guard.reading.pop(self, None)
            return
        st = self.conn.their_state
        idle = self.cycle is None or self.cycle.response_complete
        if st is h11.IDLE and idle:
            if self not in self.guard.waiting:
                self.guard.waiting[self] = self.loop.time()
            if self._read_timer is None and self.timeout_keep_alive_task is None:
                self._arm(self.guard.header_timeout_s)   # bytes of the next request head: a deadline
        elif st is h11.SEND_BODY:
            self.guard.waiting.pop(self, None)
            if self not in self.guard.reading:
                self.guard.reading[self] = self.loop.time()   # evictable (oldest first) at the cap
            self._arm(self.guard.body_timeout_s)          # idle time between body reads
        else:
            self.guard.waiting.pop(self, None)
            self.guard.reading.pop(self, None)
            self._disarm()

    def _arm(self, delay: float) -> None:
        self._disarm()
        self._read_timer = self.loop.call_later(delay, self._timed_out)

    def _disarm(self) -> None:
        t = getattr(self, "_read_timer", None)
        if t is not None:
            t.cancel()
            self._read_timer = None

    def _timed_out(self) -> None:
        self._read_timer = None
        if not self.transport.is_closing():
            self.guard.timed_out += 1
            self.guard.close(self)
