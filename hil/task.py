"""Task logic around the controller: delivery within 0.1 m, waypoint
sequences, the goal-change event and robot failures (spec, "Task logic")."""
from __future__ import annotations

import numpy as np

from .scenarios import Failures, GoalChange

DELIVERY_RADIUS_M = 0.1


class Task:
    def __init__(self, goals, goal_change: GoalChange | None = None,
                 failures: Failures | None = None, n_robots: int = 0):
        self.goals = [np.asarray(g, float) for g in goals]
        self.index = 0
        self.goal_change = goal_change
        self.goal_changed_at: float | None = None
        self.failures = failures
        self.dead = np.zeros(n_robots, bool)
        self.delivered_at: float | None = None
        self.waypoints_reached: list[float] = []

    @property
    def goal(self) -> np.ndarray:
        return self.goals[min(self.index, len(self.goals) - 1)]

    @property
    def delivered(self) -> bool:
        return self.delivered_at is not None

    def set_goal(self, goal) -> None:
        """Replace the active goal (API goal change)."""
        self.goals[self.index] = np.asarray(goal, float)

    def update(self, t: float, object_xy: np.ndarray) -> None:
        if self.delivered:
            return
        d = float(np.hypot(*(object_xy - self.goal)))
        gc = self.goal_change
        if gc is not None and self.goal_changed_at is None and d < gc.trigger_distance_m:
            self.goals[self.index] = np.asarray(gc.new_goal, float)
            self.goal_changed_at = t
            d = float(np.hypot(*(object_xy - self.goal)))
        if d <= DELIVERY_RADIUS_M:
            if self.index + 1 < len(self.goals):
                self.waypoints_reached.append(t)
                self.index += 1
            else:
                self.waypoints_reached.append(t)
                self.delivered_at = t

    def fail_robots(self, pushing: np.ndarray, rng: np.random.Generator) -> list[int]:
        """Random failures of pushing robots (reference: p per tick, up to a maximum)."""
        f = self.failures
        if f is None:
            return []
        out = []
        draws = rng.random(len(pushing))
        for i in np.flatnonzero(pushing & ~self.dead):
            if self.dead.sum() >= f.max_failures:
                break
            if draws[i] < f.probability_per_tick:
                self.dead[i] = True
                out.append(int(i))
        return out
