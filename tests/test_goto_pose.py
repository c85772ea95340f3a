"""The go-to-pose controller (hil/goto_pose.py): bounded commands, no two
bodies closer than their radii under it, convergence in the pymunk plant, and
its loop's fail-safe ends (stop on every way out, held on stale poses)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings, strategies as st

from hil.clock import SimClock
from hil.fallback import DirectPlantIO, build_plant
from hil.goto_pose import (GotoParams, NavGrid, closest_on_segments, drive_to_poses, goto_step,
                           goto_wheel_steps, wheel_limit_steps, world_segments)
from hil.model import EPUCK1, BodyPose, Frame, transform, wrap_angle
from hil.scenarios import get_scenario, place_robots

SCN = get_scenario("real-robot")
R = SCN.robot_spec.radius_m
P = GotoParams()
GRID = NavGrid.for_arena(SCN.arena, P.cell_m)


def _segments(obj_pose=SCN.object_pose):
    return world_segments(SCN.arena, transform(SCN.obj.outline, *obj_pose))


def _clear_poses(seed: int, n: int) -> np.ndarray:
    scn = SCN if n == SCN.n_robots else __import__("dataclasses").replace(SCN, n_robots=n)
    return place_robots(scn, np.random.default_rng(seed), clearance_m=0.0)


def _gaps(pos, segs):
    d = np.hypot(*(pos[:, None] - pos[None]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    cp = closest_on_segments(pos, segs)
    ds = np.hypot(*(pos[:, None] - cp).transpose(2, 0, 1))
    return d.min() - 2 * R, ds.min() - R


@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.integers(1, 7), st.integers(0, 2 ** 31 - 1), st.integers(0, 2 ** 31 - 1),
       st.lists(st.floats(-math.pi, math.pi), min_size=7, max_size=7))
def test_commands_never_go_beyond_their_bounds(n, seed_a, seed_b, yaws):
    pos = _clear_poses(seed_a, n)
    tg = _clear_poses(seed_b, n)
    yaw = np.array(yaws[:n])
    s = goto_step(pos[:, :2], yaw, tg, R, _segments(), 0.1, P, GRID)
    assert np.isfinite(s.linear_mps).all() and np.isfinite(s.angular_rad_s).all()
    assert (s.linear_mps >= 0).all() and (s.linear_mps <= P.max_speed_mps + 1e-12).all()
    assert (np.abs(s.angular_rad_s) <= P.max_turn_rad_s + 1e-12).all()
    steps = goto_wheel_steps(s.linear_mps, s.angular_rad_s, EPUCK1, P)
    assert steps.dtype.kind == "i" and steps.shape == (n, 2)
    assert np.abs(steps).max(initial=0) <= wheel_limit_steps(EPUCK1, P) <= EPUCK1.max_steps_per_s


def _unicycle(pos, yaw, lin, ang, dt):
    """Exact arc of a differential-drive robot over dt."""
    th = yaw + ang * dt
    small = np.abs(ang) < 1e-9
    safe = np.where(small, 1.0, ang)
    dx = np.where(small, lin * dt * np.cos(yaw), lin / safe * (np.sin(th) - np.sin(yaw)))
    dy = np.where(small, lin * dt * np.sin(yaw), -lin / safe * (np.cos(th) - np.cos(yaw)))
    return pos + np.stack([dx, dy], axis=1), wrap_angle(th)


@settings(max_examples=25, deadline=None, derandomize=True)
@given(st.integers(2, 6), st.integers(0, 2 ** 31 - 1), st.integers(0, 2 ** 31 - 1),
       st.floats(0.05, 0.2))
def test_no_two_bodies_come_closer_than_their_radii(n, seed_a, seed_b, dt):
    """Robots packed with no clearance at all (touching is allowed at the
    start), each driving to a random target: in every step of the exact
    unicycle motion no gap between two robots, or a robot and a wall or the
    object, shrinks below min(its start, the clearance)."""
    pos = _clear_poses(seed_a, n)[:, :2]
    yaw = np.random.default_rng(seed_b).uniform(-math.pi, math.pi, n)
    tg = _clear_poses(seed_b, n)
    segs = _segments()
    g_rob0, g_seg0 = _gaps(pos, segs)
    assume(g_rob0 >= 0 and g_seg0 >= 0)
    floor_rob, floor_seg = min(g_rob0, P.clearance_m), min(g_seg0, P.clearance_m)
    for _ in range(60):
        s = goto_step(pos, yaw, tg, R, segs, dt, P, GRID)
        pos, yaw = _unicycle(pos, yaw, s.linear_mps, s.angular_rad_s, dt)
        g_rob, g_seg = _gaps(pos, segs)
        assert g_rob >= floor_rob - 1e-9
        assert g_seg >= floor_seg - 1e-9


@settings(max_examples=4, deadline=None, derandomize=True)
@given(st.integers(0, 2 ** 31 - 1))
def test_converges_in_the_plant_from_random_starts(seed):
    """5 e-pucks in the pymunk plant from one seed's start poses to another's,
    round the 550 g object: all within 3 cm and 10 deg in 120 s of simulated
    time, and the object not pushed."""
    plant = build_plant(SCN, seed)
    tg = place_robots(SCN, np.random.default_rng(seed + 1))
    names = [f"r{i}" for i in range(plant.n)]
    io = DirectPlantIO(plant)
    clock = SimClock(0.1, advance=plant.step)
    out = drive_to_poses(lambda: plant.frame(names), io, clock, names, tg, SCN.arena, SCN.obj.outline,
                         "object", SCN.robot_spec, timeout_s=120.0)
    assert out.reached, out
    assert out.max_position_error_m <= 0.03 and out.max_heading_error_deg <= 10.0
    ox, oy, _ = plant.object_state()
    assert math.hypot(ox - SCN.object_pose[0], oy - SCN.object_pose[1]) < 0.01
    assert (np.abs(plant.robot_velocities()) < 1e-6).all() or all(
        plant.commanded(i) == (0, 0) for i in range(plant.n))


class _RecordingIO:
    def __init__(self, n):
        self.n, self.sent, self.stops = n, [], 0

    def command(self, steps):
        self.sent.append(np.asarray(steps).copy())

    def stop_all(self):
        self.stops += 1

    def lost(self):
        return np.zeros(self.n, bool)


def test_a_robot_missing_from_the_poses_holds_everyone_then_gives_up_stopped():
    names = ["a", "b"]
    tg = np.array([[0.5, 0.5, 0.0], [-0.5, 0.5, 0.0]])
    clock = SimClock(0.1)
    k = {"t": 0}

    def frames():
        k["t"] += 1
        return Frame(k["t"] * 0.1, {"a": BodyPose(0.0, -0.5, 0.0), "object": BodyPose(*SCN.object_pose)})
    io = _RecordingIO(2)
    out = drive_to_poses(frames, io, clock, names, tg, SCN.arena, SCN.obj.outline, "object", EPUCK1,
                         timeout_s=60.0, hold_limit_s=2.0)
    assert out.reason == "stale poses" and not out.reached
    assert io.sent and all((s == 0).all() for s in io.sent)
    assert io.stops == 1
    assert out.duration_s == pytest.approx(2.0, abs=0.11)


def test_every_way_out_stops_the_robots():
    names = ["a"]
    io = _RecordingIO(1)

    def frames():
        raise RuntimeError("source died")
    with pytest.raises(RuntimeError):
        drive_to_poses(frames, io, SimClock(0.1), names, np.zeros((1, 3)), SCN.arena, SCN.obj.outline,
                       "object", EPUCK1)
    assert io.stops == 1
