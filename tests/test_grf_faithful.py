"""The vectorised controller against the plain loop oracle, and potentials
against hand-computed values."""
import math

import numpy as np
import pytest

from hil import grf_controller as grf
from hil.grf_controller import GRFParams, coulomb_buckingham, saturate
from hil.mocap_emulation import sense
from hil.model import Arena, outline_segments, rectangle, regular_polygon, transform

import grf_oracle as oracle


def random_scene(seed, n=8, lam=0.5, shape="rect"):
    rng = np.random.default_rng(seed)
    arena = Arena(2.0, 2.0)
    outline = rectangle(0.4, 0.5) if shape == "rect" else regular_polygon(3, 0.35)
    obj = transform(outline, rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), rng.uniform(-np.pi, np.pi))
    pos = []
    while len(pos) < n:
        p = rng.uniform(-0.95, 0.95, 2)
        pos.append(p)
    pos = np.array(pos)
    yaw = rng.uniform(-np.pi, np.pi, n)
    vel = rng.uniform(-0.06, 0.06, (n, 2))
    goal = rng.uniform(-0.8, 0.8, 2)
    s = sense(pos, yaw, vel, outline_segments(obj), arena.obstacle_segments(), goal, lam)
    return s, vel


@pytest.mark.parametrize("seed", range(12))
def test_energies_match_oracle(seed):
    params = GRFParams(sensing_radius_m=0.5 if seed % 2 else 0.3)
    s, vel = random_scene(seed, n=6 + seed % 5, lam=params.sensing_radius_m,
                          shape="rect" if seed % 3 else "tri")
    rng = np.random.default_rng(100 + seed)
    draws = grf.draw(rng, s.n_robots, params)
    samples = grf.proposals(vel, draws, params)
    U, _ = grf.energies(s, samples, params)
    for i in range(s.n_robots):
        for k in range(samples.shape[1]):
            expect = oracle.energy(s, i, samples[i, k], params)
            assert U[i, k] == pytest.approx(expect, rel=1e-9, abs=1e-9), (i, k)


def test_scenes_exercise_every_branch():
    """The oracle comparison means something only if scenes push, circle, see
    neighbours and obstacles."""
    params = GRFParams()
    pushes = circles = nbs = obs = 0
    for seed in range(12):
        s, vel = random_scene(seed, n=6 + seed % 5, lam=0.5)
        samples = grf.proposals(vel, grf.draw(np.random.default_rng(seed), s.n_robots, params), params)
        _, pushing = grf.energies(s, samples, params)
        sees = s.object_hit.sum(1) >= 2
        pushes += int(pushing.any(axis=1).sum())
        circles += int((sees[:, None] & ~pushing).any(axis=1).sum())
        nbs += int(s.neighbours.any(axis=1).sum())
        obs += int(s.obstacle_hit.any(axis=1).sum())
    assert pushes > 3 and circles > 3 and nbs > 3 and obs > 3


@pytest.mark.parametrize("seed", range(8))
def test_chosen_velocities_match_oracle(seed):
    params = GRFParams(saturation="linf")
    s, vel = random_scene(50 + seed, n=7, lam=params.sensing_radius_m)
    draws = grf.draw(np.random.default_rng(seed), s.n_robots, params)
    got = grf.choose_velocities(s, vel, params, draws=draws).velocities
    expect = oracle.choose(s, vel, params, draws.noise, draws.uniform)
    np.testing.assert_allclose(got, expect, rtol=1e-9, atol=1e-12)


def test_choose_is_pure_given_seed():
    params = GRFParams()
    s, vel = random_scene(3)
    a = grf.choose_velocities(s, vel, params, np.random.default_rng(7)).velocities
    b = grf.choose_velocities(s, vel, params, np.random.default_rng(7)).velocities
    c = grf.choose_velocities(s, vel, params, np.random.default_rng(8)).velocities
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_coulomb_buckingham_hand_values():
    # obstacle: eps 0.04, eps0 0.04, r0 0.8, alpha 0.05, q1 q2 = 1 at r = 0.1
    r = 0.1
    by_hand = (0.04 * (6 / (0.05 - 6) * math.exp(0.05) * (1 - 0.1 / 0.8)
                       - 0.05 / (0.05 - 6) * (0.8 / 0.1) ** 6) + 1 / (4 * math.pi * 0.04 * 0.1))
    assert coulomb_buckingham(r, *grf.CB_OBSTACLE) == pytest.approx(by_hand, rel=1e-12)
    # printed numerically: 0.04*(-1.0084*1.0513*0.875 + 0.0084034*262144) + 19.894
    assert coulomb_buckingham(r, *grf.CB_OBSTACLE) == pytest.approx(107.979, abs=0.01)
    # neighbour attraction at r = 0.2: strongly negative (opposite charges)
    assert coulomb_buckingham(0.2, *grf.CB_NEIGHBOUR) == pytest.approx(
        0.04 * (6 / (0.65 - 6) * math.exp(0.65) * 0.75 - 0.65 / (0.65 - 6) * 4 ** 6)
        - 50 / (4 * math.pi * 0.04 * 0.2), rel=1e-12)
    assert coulomb_buckingham(0.2, *grf.CB_NEIGHBOUR) < -450
    # exp(alpha) * (1 - r/r0): at r = r0 the first term vanishes
    assert coulomb_buckingham(0.8, 1.0, 1.0, 0.8, 0.5, 0.0, 0.0) == pytest.approx(-0.5 / (0.5 - 6))


def test_saturation_is_per_axis_by_default():
    v = np.array([[0.1, 0.05], [0.03, -0.2], [0.01, 0.02]])
    out = saturate(v, 0.06)
    np.testing.assert_allclose(out, [[0.06, 0.03], [0.009, -0.06], [0.01, 0.02]])
    e = saturate(v, 0.06, "euclidean")
    assert np.all(np.hypot(e[:, 0], e[:, 1]) <= 0.06 + 1e-12)
    np.testing.assert_allclose(e[2], [0.01, 0.02])


def test_kinetic_and_speed_keeping_alone():
    """A robot that senses nothing: U = KE(1e-9, m) + KE(vmax - |v|^2, m)."""
    params = GRFParams()
    s = sense(np.array([[0.0, 0.0]]), np.array([0.0]), np.zeros((1, 2)), np.zeros((0, 2, 2)),
              np.zeros((0, 2, 2)), (1.0, 0.0), 0.5)
    v = np.array([[[0.03, 0.04]]])
    U, push = grf.energies(s, v, params)
    assert U[0, 0] == pytest.approx(0.5 * 8000 * 1e-9 + 0.5 * 8000 * (0.06 - 0.0025))
    assert not push.any()


def test_neighbour_lost_gives_1000():
    params = GRFParams(sensing_radius_m=0.3)
    pos = np.array([[0.0, 0.0], [0.29, 0.0]])
    s = sense(pos, np.zeros(2), np.zeros((2, 2)), np.zeros((0, 2, 2)), np.zeros((0, 2, 2)), (1, 1), 0.3)
    assert s.neighbours[0, 1]
    away = np.array([[[-0.06, 0.0]], [[0.0, 0.0]]])   # robot 0 moves away: 0.32 m apart predicted
    U, _ = grf.energies(s, away, params)
    assert U[0, 0] == 1000.0


def test_scan_paths_agree():
    """The plain-Python scan (few robots) and the numpy scan (many) agree."""
    rng = np.random.default_rng(4)
    U = rng.normal(0, 3, (40, 61))
    U[:, 5] = U[:, 4]                      # ties
    uni = rng.random((40, 60))
    uni[0, :5] = 0.0                       # u = 0: always accept
    with np.errstate(divide="ignore"):
        thr = -np.log(uni)
    np.testing.assert_array_equal(grf._scan_lists(U, thr), grf.metropolis_scan(U, uni))
    np.testing.assert_array_equal(grf._scan_lists(U[:3], thr[:3]), grf.metropolis_scan(U[:3], uni[:3]))


def _covered_goal_scene(object_centre=True):
    """A 1 m square centred at the origin covering the goal (0.3, 0); robot 0
    touches the face away from the goal (x = -0.54), robot 1 the face nearest
    it (x = +0.54), both facing the object."""
    obj = transform(rectangle(1.0, 1.0), 0.0, 0.0, 0.0)
    pos = np.array([[-0.54, 0.0], [0.54, 0.0]])
    yaw = np.array([0.0, np.pi])
    return sense(pos, yaw, np.zeros((2, 2)), outline_segments(obj), np.zeros((0, 2, 2)), (0.3, 0.0), 0.5,
                 object_centre=(0.0, 0.0) if object_centre else None)


def test_push_rule_towards_goal_stops_pushes_that_move_the_centre_away():
    s = _covered_goal_scene()
    samples = np.random.default_rng(3).uniform(-0.06, 0.06, (2, 61, 2))
    U_ref, push_ref = grf.energies(s, samples, GRFParams())
    # reference: the object hides the goal from both robots, so both push
    # (but for a sample or two that moves far sideways)
    assert push_ref.mean(axis=1).min() > 0.95
    U, push = grf.energies(s, samples, GRFParams(push_rule="towards-goal"))
    assert not push[1].any(), "the robot between the goal and the centre must not push"
    np.testing.assert_array_equal(push[0], push_ref[0])   # the robot behind the centre is unchanged
    np.testing.assert_array_equal(U[0], U_ref[0])


def test_push_goal_margin_stops_pushing_that_far_short_of_the_goal():
    """Robot 0 pushes towards +x; the goal lies 0.3 m beyond the centre that way."""
    s = _covered_goal_scene()
    samples = np.zeros((2, 5, 2))                       # standing still: p' = p
    _, push = grf.energies(s, samples, GRFParams(push_rule="towards-goal", push_goal_margin_m=0.25))
    assert push[0].all()
    _, push = grf.energies(s, samples, GRFParams(push_rule="towards-goal", push_goal_margin_m=0.35))
    assert not push[0].any()


def test_push_rule_is_validated_and_needs_the_object_centre():
    with pytest.raises(ValueError, match="push_rule"):
        GRFParams(push_rule="sideways")
    with pytest.raises(ValueError, match="push_goal_margin_m"):
        GRFParams(push_goal_margin_m=-0.1)
    s = _covered_goal_scene(object_centre=False)
    with pytest.raises(ValueError, match="object's centre"):
        grf.energies(s, np.zeros((2, 3, 2)), GRFParams(push_rule="towards-goal"))
    # the reference rule never looks at it
    grf.energies(s, np.zeros((2, 3, 2)), GRFParams())


def test_push_rule_towards_goal_contact_uses_the_face_normal_not_the_centre():
    """A robot on the top face of a long box, left of the centre: the centre
    lies 0.08 m towards the goal from it (measured along robot -> centre), but
    its push, along the face normal (-y), moves the centre only 0.02 m towards
    the goal: below the 0.05 m margin."""
    obj = rectangle(1.0, 0.4)
    s = sense(np.array([[-0.1, 0.24]]), np.array([-np.pi / 2]), np.zeros((1, 2)), outline_segments(obj),
              np.zeros((0, 2, 2)), (0.15, -0.02), 0.5, object_centre=(0.0, 0.0))
    samples = np.zeros((1, 4, 2))
    _, push_ref = grf.energies(s, samples, GRFParams())
    _, push_centre = grf.energies(s, samples, GRFParams(push_rule="towards-goal", push_goal_margin_m=0.05))
    _, push_contact = grf.energies(s, samples, GRFParams(push_rule="towards-goal-contact",
                                                         push_goal_margin_m=0.05))
    assert push_ref.all() and push_centre.all()
    assert not push_contact.any()
    _, push_contact = grf.energies(s, samples, GRFParams(push_rule="towards-goal-contact",
                                                         push_goal_margin_m=0.01))
    assert push_contact.all()
