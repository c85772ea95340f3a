"""Physics of the pymunk fallback plant."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.model import Arena, BodyPose, ObjectSpec, EPUCK1
from sim_fallback.plant import Plant, PlantSettings, drive_speeds

HEAVY = ObjectSpec.make("rectangle", (0.14, 0.48), 0.55, friction=0.5)


def make(obj=HEAVY, robots=((0.9, 0.9, 0.0),), arena=Arena(2.0, 2.0)):
    return Plant(arena, obj, (0.0, 0.0, 0.0), np.array(robots, float))


def push_object(plant, force_n, seconds):
    dt = plant.settings.physics_dt_s
    for _ in range(int(seconds / dt)):
        plant.object_body.apply_force_at_world_point((force_n, 0.0), plant.object_body.position)
        plant.step(dt)


def test_resting_object_does_not_drift():
    p = make()
    p.step(20.0)
    x, y, a = p.object_state()
    assert abs(x) < 1e-9 and abs(y) < 1e-9 and abs(a) < 1e-9


def test_push_below_friction_does_not_move_object():
    p = make()
    assert p.object_friction_n == pytest.approx(0.5 * 0.55 * 9.81)
    push_object(p, 0.8 * p.object_friction_n, 3.0)
    assert abs(p.object_state()[0]) < 1e-6


def test_push_above_friction_moves_object():
    p = make()
    push_object(p, 1.3 * p.object_friction_n, 0.5)
    # net force 0.3 mu m g: a = 1.47 m/s^2, x = a t^2 / 2 = 0.184 m after 0.5 s
    assert p.object_state()[0] == pytest.approx(0.184, rel=0.1)


def test_robot_driving_into_wall_stalls():
    p = make(robots=[(0.85, -0.5, 0.0)])
    p.set_wheel_speeds(0, 1000, 1000)
    p.step(5.0)
    x, y, _ = p.robot_states()[0]
    assert x <= 1.0 - EPUCK1.radius_m + 0.002         # never through the wall
    assert x > 0.9                                      # but it did drive up to it
    assert np.hypot(*p.robot_velocities()[0]) < 0.01    # stalled, wheels slipping
    assert p.wheel_steps(0)[0] == pytest.approx(5000)   # the steppers kept turning


def test_firmware_clamp_on_wheel_speeds():
    p = make()
    p.set_wheel_speeds(0, 5000, -5000)
    assert p.commanded(0) == (1000.0, -1000.0)


def robots_behind_face(k):
    ys = np.linspace(-0.18, 0.18, k) if k > 1 else [0.0]
    return [(-0.07 - EPUCK1.radius_m - 0.002, y, 0.0) for y in ys]


def drive_all(p, seconds=5.0):
    for i in range(p.n):
        p.set_wheel_speeds(i, 600, 600)
    p.step(seconds)


def test_one_robot_cannot_move_the_heavy_object():
    p = make(robots=robots_behind_face(1))
    drive_all(p)
    assert abs(p.object_state()[0]) < 0.002


def test_five_robots_move_the_heavy_object():
    p = make(robots=robots_behind_face(5))
    drive_all(p)
    assert p.object_state()[0] > 0.1


def test_two_robots_suffice_and_are_needed():
    """Cooperation matters: 1 x 1.5 N < 2.7 N friction < 2 x 1.5 N."""
    s = PlantSettings()
    f = 0.5 * 0.55 * 9.81
    assert s.traction_force_n < f < 2 * s.traction_force_n


def test_steps_integrate_commanded_speed():
    p = make()
    p.set_wheel_speeds(0, 300, -200)
    p.step(2.0)
    assert p.wheel_steps(0) == pytest.approx((600.0, -400.0))


def test_spinning_robot_turns_at_wheel_rate():
    p = make(robots=[(0.5, 0.5, 0.0)])
    p.set_wheel_speeds(0, -200, 200)
    p.step(1.0)
    expect = (400 * EPUCK1.metres_per_step) / EPUCK1.axle_m
    assert p.robot_states()[0][2] == pytest.approx(expect, rel=0.05)


def _contact_frictions(plant, body):
    """{frozenset of collision types: friction} of the body's current contacts."""
    out = {}

    def visit(arb):
        a, b = arb.shapes
        out[frozenset((a.collision_type, b.collision_type))] = arb.friction
    body.each_arbiter(visit)
    return out


@pytest.mark.parametrize("ro,rr,w", [(0.3, 0.2, 0.2), (0.5, 0.1, 0.7), (0.4, 0.0, 0.3)])
def test_contact_friction_is_the_pair_value_not_a_product(ro, rr, w):
    """pymunk multiplies shapes' values by default (0.3 x 0.2 = 0.06): every
    contact pair must get the coefficient the settings name."""
    from sim_fallback.plant import OBJECT_CAT, ROBOT_CAT, WALL_CAT
    settings = PlantSettings(robot_object_friction=ro, robot_robot_friction=rr, wall_friction=w)
    obj = ObjectSpec.make("rectangle", (0.2, 0.2), 0.2, friction=0.5)
    # robot 0 presses the object (at the origin) from the left, robot 1 presses
    # robot 0 from behind; the object is pushed into an obstacle on its right;
    # robot 2 presses the top wall.
    arena = Arena(2.0, 2.0, obstacles=[np.array([[0.101, -0.3], [0.4, -0.3], [0.4, 0.3], [0.101, 0.3]])])
    robots = [(-0.137, 0.0, 0.0), (-0.212, 0.0, 0.0), (0.6, 0.962, math.pi / 2)]
    p = Plant(arena, obj, (0.0, 0.0, 0.0), np.array(robots, float), settings=settings)
    for i in range(3):
        p.set_wheel_speeds(i, 500, 500)
    p.step(0.5)
    got0 = _contact_frictions(p, p.robot_bodies[0])
    assert got0[frozenset((ROBOT_CAT, OBJECT_CAT))] == pytest.approx(ro)
    assert got0[frozenset((ROBOT_CAT,))] == pytest.approx(rr)
    assert _contact_frictions(p, p.robot_bodies[2])[frozenset((ROBOT_CAT, WALL_CAT))] == pytest.approx(w)
    assert _contact_frictions(p, p.object_body)[frozenset((OBJECT_CAT, WALL_CAT))] == pytest.approx(w)


def test_fast_physics_step_moves_the_world_as_pymunks_step():
    """The plant's stepper (chipmunk's step on the space's pointer) against
    pymunk's Space.step: robots driving into the object, each other and a
    wall (the object-wall friction callback runs) give the same states to
    the last bit, and a body added meanwhile still takes pymunk's path."""
    import pymunk
    robots = ((-0.5, 0.0, 0.0), (0.5, 0.05, math.pi), (0.0, -0.6, math.pi / 2), (0.85, 0.85, 0.7))
    fast, ref = make(robots=robots), make(robots=robots)
    ref._space_step = ref.space.step
    assert fast._space_step != fast.space.step             # the fast path is in use here
    for k in range(300):
        cmd = np.array([[800, 800], [700, 650], [900, 900], [-300, 600]]) * (1 if k < 200 else -1)
        for p in (fast, ref):
            p.set_all_wheel_speeds(cmd)
            p.step(0.1)
        if k == 150:                                       # pending work on the space: pymunk's path
            for p in (fast, ref):
                p.space.add(pymunk.Body(body_type=pymunk.Body.KINEMATIC))
    assert np.array_equal(fast.robot_states(), ref.robot_states())
    assert fast.object_state() == ref.object_state()
    assert fast.object_state() != (0.0, 0.0, 0.0)           # the object was pushed


# ------------------------------------------------ the Python-float fast paths (issue 25)
_speed = st.one_of(st.floats(-1100, 1100), st.integers(-1100, 1100).map(float), st.just(0.0), st.just(-0.0))
_factor = st.one_of(st.floats(0.5, 1.5), st.just(1.0))


def _bits(a):
    return np.asarray(a, float).tobytes()


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(_speed, _speed, _factor, _factor), min_size=1, max_size=25),
       st.sampled_from([EPUCK1, EPUCK1.__class__(wheel_diameter_m=0.0405, axle_m=0.0528)]))
def test_drive_speeds_are_numpys_expressions_bit_for_bit(rows, spec):
    commands = np.array([r[:2] for r in rows], float)
    factors = np.array([r[2:] for r in rows], float)
    mps = commands * spec.metres_per_step * factors          # the plant's numpy expressions
    lin, ang = drive_speeds(commands.tolist(), factors.tolist(), spec.metres_per_step, spec.axle_m)
    want_lin = mps.mean(axis=1)
    # the plant only drives a body whose speed is not 0.0, so the sign of a zero does not matter
    assert _bits(np.where(want_lin == 0.0, 0.0, want_lin)) == _bits([v if v else 0.0 for v in lin])
    assert _bits((mps[:, 1] - mps[:, 0]) / spec.axle_m) == _bits(ang)


@settings(max_examples=200, deadline=None)
@given(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-5000, 5000)),
       st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-5000, 5000)))
def test_wheel_commands_clamp_as_max_min(left, right):
    p = make(robots=((0.9, 0.9, 0.0), (0.5, 0.9, 0.0)))
    lim = p.spec.max_steps_per_s
    want = (float(max(-lim, min(lim, float(left)))), float(max(-lim, min(lim, float(right)))))
    p.set_wheel_speeds(1, left, right)
    assert p.commanded(1) == want and p.commanded(0) == (0.0, 0.0)
    assert p._commands[1].tolist() == list(want)
    p.wheel_port(0).set_wheel_speeds(right, left)            # the port is robot 0's, the same clamp
    assert p.commanded(0) == want[::-1] and p.commanded(1) == want
    p.set_all_wheel_speeds(np.zeros((2, 2)))
    p.set_wheel_speeds(0, left, right)                       # still the same array after set_all
    assert p.commanded(0) == want and not np.any(p._commands[1])


def test_frame_poses_are_body_pose_values():
    p = make(robots=((0.9, 0.9, 0.3), (0.5, 0.9, -1.0)))
    p.set_wheel_speeds(0, 500, 300)
    p.object_body.apply_impulse_at_local_point((0.2, 0.1), (0.01, 0.0))   # the object moves and turns
    p.step(0.5)
    assert p.object_state()[2] != 0.0
    fr = p.frame()
    assert list(fr.bodies) == ["r0", "r1", "object"]
    for (x, y, yaw), nm in zip(p.robot_states().tolist(), ["r0", "r1"]):
        got, want = fr.bodies[nm], BodyPose(x, y, yaw)
        assert type(got) is BodyPose and got == want and hash(got) == hash(want) and repr(got) == repr(want)
        assert list(vars(got).items()) == list(vars(want).items())
    b = p.object_body
    assert p.object_state() == (b.position.x, b.position.y, b.angle)     # what pymunk's properties read
    assert fr.bodies["object"] == BodyPose(*p.object_state())
    with pytest.raises(AttributeError):                      # frozen
        fr.bodies["r0"].x = 0.0
