"""The live fan-out: what trials publish (ticks, states) to every WebSocket
subscriber, from any thread, and the status page's health messages.

Every message is encoded once, in the publishing thread, and the same text
goes to every subscriber's queue; a subscriber whose queue is full loses its
oldest message (a slow client drops messages and stalls nothing).  The
``health`` message is built once per beat for all health subscribers by one
task (:meth:`Hub.health_loop`), never per client (issue 21 item 8)."""
from __future__ import annotations

import asyncio
import json

QUEUE_SIZE = 256
HEALTH = object()            # the "trial" of a health item: every health subscriber gets it


def encode(msg: dict) -> str:
    try:
        return json.dumps(msg, separators=(",", ":"))
    except (TypeError, ValueError):
        from .jsonable import jsonable
        return json.dumps(jsonable(msg), separators=(",", ":"))


class Hub:
    """Thread-safe publish -> asyncio subscribers (the WebSocket fan-out).

    A subscriber is an :class:`asyncio.Queue` of ``(trial id or HEALTH, text)``."""

    def __init__(self):
        self.loop = None
        self.subscribers: set = set()
        self.health_subscribers: set = set()
        self.health_source = None    # () -> (health text, a hardware trial runs): run in a worker thread
        self.health_built = 0        # health messages built (one per beat, whatever the clients)
        self._health_task = None
        self._wake: asyncio.Event | None = None
        self._cadence = None

    # ------------------------------------------------------------- publish
    def publish(self, msg: dict) -> None:
        loop = self.loop
        if loop is None or not self.subscribers:
            return
        item = (msg.get("trial"), encode(msg))           # once, here, for every subscriber
        hw_tick = msg.get("type") == "tick" and msg.get("mode") == "hardware"
        try:
            loop.call_soon_threadsafe(self._fan, item, hw_tick)
        except RuntimeError:
            pass

    @staticmethod
    def _put(q, item) -> None:
        if q.full():
            try:
                q.get_nowait()
            except Exception:
                pass
        q.put_nowait(item)

    def _fan(self, item, hw_tick: bool = False):
        for q in list(self.subscribers):
            self._put(q, item)
        c = self._cadence
        if hw_tick and c is not None and self._wake is not None and c.after({"type": "tick", "mode": "hardware"},
                                                                             self.loop.time()):
            self._wake.set()

    # ----------------------------------------------------------- subscribe
    def subscribe(self, health: bool = False) -> asyncio.Queue:
        """A new subscriber's queue (on the event loop); with ``health`` it also gets the health messages."""
        q: asyncio.Queue = asyncio.Queue(maxsize=QUEUE_SIZE)
        self.subscribers.add(q)
        if health:
            self.health_subscribers.add(q)
            if self._health_task is None or self._health_task.done():
                self._wake = asyncio.Event()
                self._health_task = asyncio.ensure_future(self.health_loop())
            else:
                self._wake.set()             # a new page: a health message now
        return q

    def unsubscribe(self, q) -> None:
        self.subscribers.discard(q)
        self.health_subscribers.discard(q)

    async def health_loop(self) -> None:
        """One health message per beat (:class:`hil.live_health.HealthCadence`) for every health subscriber."""
        from .live_health import HealthCadence
        loop = asyncio.get_running_loop()
        self._cadence = cadence = HealthCadence(loop.time())
        try:
            while self.health_subscribers and self.health_source is not None:
                self._wake.clear()
                text, hw = await asyncio.to_thread(self.health_source)
                self.health_built += 1
                for q in list(self.health_subscribers):
                    self._put(q, (HEALTH, text))
                wait_s = cadence.sent(loop.time(), hw)
                try:
                    await asyncio.wait_for(self._wake.wait(), wait_s)
                except asyncio.TimeoutError:
                    pass
        finally:
            self._cadence = None
