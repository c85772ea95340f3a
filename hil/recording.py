"""Rerun ``.rrd`` recording of a trial: arena, robots coloured by state, the
object, sensed points, chosen velocities and the distance-to-goal plot."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr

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


class TrialRecorder:
    """Writes a trial to an ``.rrd`` file as it runs (flushed on close)."""

    def __init__(self, path: str | Path, name: str, recording_id: str | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream("grf_hil", recording_id=recording_id)
        self.rec.save(str(self.path))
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

    def event(self, t: float, text: str) -> None:
        self.rec.set_time("sim_time", duration=float(t))
        self.rec.log("events", rr.TextLog(text))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
