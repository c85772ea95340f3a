"""The live fan-out: what trials publish (ticks, states) to every WebSocket
subscriber, from any thread."""
from __future__ import annotations


class Hub:
    """Thread-safe publish -> asyncio subscribers (the WebSocket fan-out)."""

    def __init__(self):
        self.loop = None
        self.subscribers: set = set()

    def publish(self, msg: dict) -> None:
        loop = self.loop
        if loop is None or not self.subscribers:
            return
        try:
            loop.call_soon_threadsafe(self._fan, msg)
        except RuntimeError:
            pass

    def _fan(self, msg):
        for q in list(self.subscribers):
            if q.full():
                try:
                    q.get_nowait()
                except Exception:
                    pass
            q.put_nowait(msg)
