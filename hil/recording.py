"""Rerun recording of a trial: arena, robots coloured by state, the object,
sensed points, chosen velocities and the distance-to-goal plot.

The recording goes to an ``.rrd`` file and, when asked, also to a live gRPC
stream served by rerun itself (:class:`rerun.RelayServerSink`, called GrpcServerSink before 0.47) on loopback, so
a viewer can watch the trial while it runs::

    rerun --connect rerun+http://127.0.0.1:<port>/proxy

Both sinks are fed by the same ``log`` calls: the live stream carries exactly
the entities of the file.  The server buffers what was logged (up to
``LIVE_MEMORY_LIMIT``) so a viewer that connects late still gets the trial
from its start.  Logging never blocks the trial loop (rerun encodes and sends
in its own threads).

When rerun's threads do that work is chosen, not left to its batcher's own
timer: :meth:`TrialRecorder.tick` starts a flush itself right after a tick's
entities, at most every ``FLUSH_EVERY_S`` of wall time.  On a hardware trial
the encoding, the file writes, the live server's sends and a connected
viewer's reading then all happen while the loop is busy with its tick, not
while it sleeps towards the next deadline, when another busy thread on the
machine's few cores would delay its wake-up (the tick jitter).
"""
from __future__ import annotations

import logging
import os
import socket
import time
from datetime import timedelta
from pathlib import Path

import numpy as np

# rerun's native code allocates through its own mimalloc, which keeps the pages
# of a thread that has ended ("abandoned") until another thread reuses them.
# Every trial's stream ends its batcher, writer and gRPC server threads, so the
# idle server's RSS crept up ~100-150 KB per hardware trial (measured: /proc
# smaps, growth in mimalloc's 1 GiB arena; malloc_trim and MALLOC_ARENA_MAX do
# not reach it).  Purging abandoned pages returns them: read by mimalloc when
# rerun_bindings loads, so set before the import; a value the user set wins.
MIMALLOC_SETTINGS = {"MIMALLOC_ABANDONED_PAGE_PURGE": "1"}
for _k, _v in MIMALLOC_SETTINGS.items():
    os.environ.setdefault(_k, _v)
import rerun as rr  # noqa: E402

from .model import Arena, rectangle

# LED colour by state (spec, "Task logic"): searching / object in sight / touching / dead.
STATE_COLOURS = {
    "searching": (80, 140, 255),
    "sees_object": (255, 200, 0),
    "touching": (40, 200, 60),
    "dead": (120, 120, 120),
    "lost": (255, 0, 255),
}
STATE_ORDER = ("searching", "sees_object", "touching", "dead", "lost")
LIVE_MEMORY_LIMIT = "256MiB"     # what the live server keeps for late viewers (static data always)
FLUSH_EVERY_S = 0.2              # a flush after a tick, at most this often (rerun's own timer: 0.2 s)
BATCHER_SAFETY_TICK_S = 60.0     # rerun's timer, only for data logged outside ticks (set-up, events)
log = logging.getLogger(__name__)


def free_loopback_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _server_sink(rr):
    """rerun's gRPC server sink: ``RelayServerSink`` (0.47 on), ``GrpcServerSink``
    before (a deprecated alias since 0.47)."""
    return getattr(rr, "RelayServerSink", None) or rr.GrpcServerSink


def live_url(host: str, port: int) -> str:
    return f"rerun+http://{host}:{int(port)}/proxy"


class TrialRecorder:
    """Writes a trial to an ``.rrd`` file as it runs (flushed on close) and/or
    serves it live over gRPC on ``serve`` = (host, port).

    ``live_url`` is the URL a viewer connects to (None when not serving, or
    when the port could not be bound: the file is written all the same and
    ``live_error`` says why)."""

    def __init__(self, path: str | Path | None, name: str, recording_id: str | None = None,
                 serve: tuple[str, int] | None = None):
        self.path = Path(path) if path is not None else None
        self.live_url: str | None = None
        self.live_error: str | None = None
        # flushes come from tick() (see the module doc); rerun's timer is only a safety net
        self.rec = rr.RecordingStream("grf_hil", recording_id=recording_id, batcher_config=rr.ChunkBatcherConfig(
            flush_tick=timedelta(seconds=BATCHER_SAFETY_TICK_S), flush_num_bytes=2 << 20))
        self._flushed = -float("inf")
        sinks = []
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.path)))
        if serve is not None:
            host, port = serve
            for attempt in range(3):       # the port may have been taken since it was chosen
                try:
                    self.rec.set_sinks(*sinks, _server_sink(rr)(bind_ip=host, port=int(port),
                                                                server_memory_limit=LIVE_MEMORY_LIMIT))
                    self.live_url = live_url(host, port)
                    break
                except RuntimeError as e:
                    self.live_error = str(e)
                    port = free_loopback_port(host)
            if self.live_url is None:
                log.warning("live rerun stream not served: %s", self.live_error)
        if self.live_url is None:
            if sinks:
                self.rec.set_sinks(*sinks)
            else:                          # live only, and it failed: nowhere to go (never buffer)
                import os
                self.rec.set_sinks(rr.FileSink(os.devnull, write_footer=False))
        self.rec.log("info", rr.TextDocument(f"trial {name}"), static=True)

    def arena(self, arena: Arena, goals) -> None:
        walls = np.vstack([rectangle(arena.width_m, arena.height_m)] * 1)
        strips = [np.vstack([walls, walls[:1]])] + [np.vstack([o, o[:1]]) for o in arena.obstacles]
        self.rec.log("arena/walls", rr.LineStrips2D(strips, colors=[(200, 200, 200)]), static=True)
        self.goals(goals)

    def goals(self, goals) -> None:
        g = np.asarray(goals, float).reshape(-1, 2)
        self.rec.log("arena/goal", rr.Points2D(g, radii=0.1, colors=[(255, 60, 60, 90)]))

    def tick(self, t: float, positions, states, object_outline, object_points, obstacle_points,
             velocities, distance_to_goal: float, object_speed: float) -> None:
        rec = self.rec
        rec.set_time("sim_time", duration=float(t))
        colours = [STATE_COLOURS[s] for s in states]
        rec.log("robots", rr.Points2D(positions, radii=0.035, colors=colours,
                                      labels=[str(i) for i in range(len(positions))]))
        rec.log("object", rr.LineStrips2D([np.vstack([object_outline, object_outline[:1]])],
                                          colors=[(255, 120, 0)]))
        rec.log("sensing/object_points", rr.Points2D(object_points, radii=0.006, colors=[(255, 170, 60)]))
        rec.log("sensing/obstacle_points", rr.Points2D(obstacle_points, radii=0.006, colors=[(160, 160, 255)]))
        rec.log("robots/velocity", rr.Arrows2D(vectors=np.asarray(velocities) * 5.0, origins=positions))
        rec.log("plots/distance_to_goal_m", rr.Scalars(distance_to_goal))
        rec.log("plots/object_speed_mps", rr.Scalars(object_speed))
        now = time.monotonic()
        if now - self._flushed >= FLUSH_EVERY_S:
            self._flushed = now
            rec.flush(timeout_sec=0)         # started now, done by rerun's threads meanwhile

    def event(self, t: float, text: str) -> None:
        self.rec.set_time("sim_time", duration=float(t))
        self.rec.log("events", rr.TextLog(text))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
