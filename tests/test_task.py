import numpy as np
import pytest

from hil.scenarios import Failures, GoalChange
from hil.task import Task


def test_delivery_within_10_cm():
    t = Task([(1.0, 0.0)])
    t.update(1.0, np.array([0.85, 0.0]))
    assert not t.delivered
    t.update(2.0, np.array([0.91, 0.0]))
    assert t.delivered and t.delivered_at == 2.0


def test_waypoints_in_sequence():
    t = Task([(1, 0), (1, 1), (0, 1)])
    t.update(1.0, np.array([1.0, 0.05]))
    assert t.index == 1 and not t.delivered
    t.update(2.0, np.array([1.0, 0.0]))           # back near the old waypoint: nothing
    assert t.index == 1
    t.update(3.0, np.array([1.0, 0.95]))
    t.update(4.0, np.array([0.0, 1.0]))
    assert t.delivered and t.waypoints_reached == [1.0, 3.0, 4.0]


def test_goal_change_once_when_close():
    t = Task([(2.6, 0)], goal_change=GoalChange(1.3, (1.3, 1.3)))
    t.update(1.0, np.array([1.0, 0.0]))
    assert t.goal.tolist() == [2.6, 0.0]
    t.update(2.0, np.array([1.31, 0.0]))
    assert t.goal.tolist() == [1.3, 1.3] and t.goal_changed_at == 2.0
    t.update(3.0, np.array([1.3, 0.1]))
    assert t.goal.tolist() == [1.3, 1.3]


def test_failures_at_most_max_and_only_pushing():
    t = Task([(1, 0)], failures=Failures(4, 1.0), n_robots=10)
    pushing = np.zeros(10, bool)
    pushing[:6] = True
    failed = t.fail_robots(pushing, np.random.default_rng(0))
    assert len(failed) == 4 and set(failed) <= set(range(6))
    assert t.fail_robots(pushing, np.random.default_rng(1)) == []
