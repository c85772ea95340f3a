"""A hardware trial takes its world from the lab file, goal and waypoints
included: the request's goal / waypoints first, else the lab's, else the
named scenario's.  ``hil replay --config`` builds the same world (one
mapping, :func:`hil.scenarios.lab_world`)."""
from __future__ import annotations

import copy

from hil.lab_config import parse_lab_config
from hil.replay import lab_scenario
from hil.scenarios import get_scenario
from hil.trial_manager import TrialRequest, build_scenario

LAB = {"arena": {"width_m": 2.0, "height_m": 2.0, "obstacles": [[[0.5, 0.5], [0.7, 0.5], [0.6, 0.7]]]},
       "objects": [{"name": "object", "rigid_body": "object", "pose": [-0.45, 0.0, 0.0]}],
       "robots": [{"name": f"e{i}", "rigid_body": f"epuck{i}", "port": f"/dev/pts/{90 + i}"} for i in (1, 2, 3)],
       "pose_source": {"kind": "udp-json", "port": 5007}}


def lab(**arena):
    d = copy.deepcopy(LAB)
    d["arena"].update(arena)
    return parse_lab_config(d)


def hw(**req):
    return TrialRequest.model_validate({"mode": "hardware", **req})


def test_hardware_trial_without_a_goal_uses_the_lab_goal():
    scn = build_scenario(hw(), lab(goal=[0.3, -0.4]))
    assert scn.goals == ((0.3, -0.4),)


def test_hardware_trial_uses_the_lab_waypoints_before_its_goal():
    scn = build_scenario(hw(), lab(goal=[0.3, -0.4], waypoints=[[0.1, 0.1], [0.2, -0.2]]))
    assert scn.goals == ((0.1, 0.1), (0.2, -0.2))


def test_the_request_goal_comes_before_the_lab_goal():
    cfg = lab(goal=[0.3, -0.4], waypoints=[[0.1, 0.1]])
    assert build_scenario(hw(goal=[0.6, 0.0]), cfg).goals == ((0.6, 0.0),)
    assert build_scenario(hw(waypoints=[[0.5, 0.1], [0.6, 0.2]]), cfg).goals == ((0.5, 0.1), (0.6, 0.2))


def test_a_lab_without_a_goal_keeps_the_scenario_goal():
    assert build_scenario(hw(), lab()).goals == get_scenario("real-robot").goals


def test_replay_and_hardware_build_the_same_lab_world():
    cfg = lab(goal=[0.3, -0.4])
    names = [r.name for r in cfg.robots]
    a = build_scenario(hw(), cfg)
    b = lab_scenario(get_scenario("real-robot"), cfg, names)
    for f in ("object_pose", "mapping", "goals", "robot_spec"):
        assert getattr(a, f) == getattr(b, f), f
    assert repr(a.arena) == repr(b.arena) and repr(a.obj) == repr(b.obj)
    assert len(a.arena.obstacles) == 1 and a.n_robots == 3
