"""Emulated sensing against analytic geometry."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from hil.mocap_emulation import N_BEAMS, cast_beams, beam_directions, segments_cross, sense
from hil.model import Arena, outline_segments, rectangle, transform

NO_SEG = np.zeros((0, 2, 2))


def test_beams_on_a_wall_ahead():
    wall = np.array([[[0.2, -1.0], [0.2, 1.0]]])
    pos = np.array([[0.0, 0.0]])
    pts, hit = cast_beams(pos, beam_directions(np.array([0.0])), 0.5, wall)
    for k in range(N_BEAMS):
        ang = 0.1 * k
        c = math.cos(ang)
        expect = c > 0 and 0.2 / c <= 0.5
        assert hit[0, k] == expect, k
        if expect:
            assert pts[0, k, 0] == pytest.approx(0.2)
            assert pts[0, k, 1] == pytest.approx(0.2 * math.tan(ang))
    assert hit.sum() == 1 + 2 * 11   # |angle| <= acos(0.4) = 1.159 rad: k = 0..11 and 52..62


def test_closest_hit_per_beam_and_object_vs_obstacle_kept_apart():
    obj = outline_segments(transform(rectangle(0.1, 0.4), 0.25, 0.0, 0.0))   # faces at x = 0.2 and 0.3
    wall = np.array([[[0.45, -1], [0.45, 1]]])
    s = sense(np.array([[0.0, 0.0]]), np.array([0.0]), np.zeros((1, 2)), obj, wall, (1, 0), 0.5)
    assert s.object_hit[0, 0] and s.object_points[0, 0, 0] == pytest.approx(0.2)
    assert s.obstacle_hit[0, 0] and s.obstacle_points[0, 0, 0] == pytest.approx(0.45)  # separately
    assert np.isnan(s.object_points[0][~s.object_hit[0]]).all()


def test_neighbours_within_radius_and_line_of_sight():
    pos = np.array([[0.0, 0.0], [0.25, 0.0], [0.0, 0.29], [0.0, -0.31]])
    s = sense(pos, np.zeros(4), np.zeros((4, 2)), NO_SEG, NO_SEG, (1, 1), 0.3)
    assert s.neighbours[0, 1] and s.neighbours[0, 2] and not s.neighbours[0, 3]
    assert (s.neighbours == s.neighbours.T).all() and not s.neighbours.diagonal().any()
    # an object between robots 0 and 1 blocks their line of sight
    obj = outline_segments(transform(rectangle(0.05, 0.2), 0.12, 0.0, 0.0))
    s = sense(pos, np.zeros(4), np.zeros((4, 2)), obj, NO_SEG, (1, 1), 0.3)
    assert not s.neighbours[0, 1] and s.neighbours[0, 2]
    # and so does a wall
    wall = np.array([[[-0.5, 0.15], [0.5, 0.15]]])
    s = sense(pos, np.zeros(4), np.zeros((4, 2)), NO_SEG, wall, (1, 1), 0.3)
    assert not s.neighbours[0, 2] and s.neighbours[0, 1]


coord = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=300, deadline=None)
@given(ox=coord, oy=coord, yaw=st.floats(-math.pi, math.pi), ax=coord, ay=coord, bx=coord, by=coord)
def test_beam_hits_lie_on_ray_and_segment(ox, oy, yaw, ax, ay, bx, by):
    seg = np.array([[[ax, ay], [bx, by]]])
    if math.hypot(bx - ax, by - ay) < 1e-3:
        return
    o = np.array([[ox, oy]])
    d = beam_directions(np.array([yaw]))
    pts, hit = cast_beams(o, d, 0.5, seg)
    for k in np.flatnonzero(hit[0]):
        p = pts[0, k]
        t = np.dot(p - o[0], d[0, k])
        assert -1e-9 <= t <= 0.5 + 1e-9
        assert np.linalg.norm(p - (o[0] + t * d[0, k])) < 1e-9            # on the ray
        ab = seg[0, 1] - seg[0, 0]
        cross = ab[0] * (p[1] - ay) - ab[1] * (p[0] - ax)
        assert abs(cross) < 1e-9                                          # on the segment's line
        s = np.dot(p - seg[0, 0], ab) / np.dot(ab, ab)
        assert -1e-9 <= s <= 1 + 1e-9


@settings(max_examples=300, deadline=None)
@given(px=coord, py=coord, qx=coord, qy=coord, ax=coord, ay=coord, bx=coord, by=coord)
def test_segments_cross_agrees_with_parametric_solution(px, py, qx, qy, ax, ay, bx, by):
    p, q, a, b = map(np.array, ((px, py), (qx, qy), (ax, ay), (bx, by)))
    r, s = q - p, b - a
    den = r[0] * s[1] - r[1] * s[0]
    if abs(den) < 1e-6:
        return   # parallel / degenerate: not the point of this property
    t = ((a - p)[0] * s[1] - (a - p)[1] * s[0]) / den
    u = ((a - p)[0] * r[1] - (a - p)[1] * r[0]) / den
    if min(abs(t), abs(t - 1), abs(u), abs(u - 1)) < 1e-6:
        return   # touching at an end point: either answer is acceptable
    expect = 0 <= t <= 1 and 0 <= u <= 1
    assert segments_cross(p[None], q[None], np.array([[a, b]]))[0] == expect


def test_velocity_estimator_follows_pose_history():
    from hil.mocap_emulation import VelocityEstimator
    est = VelocityEstimator(2, smoothing=0.5)
    v_true = np.array([[0.05, 0.0], [-0.02, 0.03]])
    for k in range(40):
        t = 0.1 * k
        v = est.update(t, v_true * t)
    np.testing.assert_allclose(v, v_true, atol=1e-6)
    # a repeated timestamp changes nothing
    np.testing.assert_allclose(est.update(3.9, v_true * 3.9), v)


def test_estimated_neighbour_velocities_option_runs_a_trial():
    from hil.fallback import run_fallback_trial
    from hil.scenarios import get_scenario
    from hil.trial import TrialOptions
    a = run_fallback_trial(get_scenario("real-robot"), TrialOptions(seed=1, max_time_s=20))
    b = run_fallback_trial(get_scenario("real-robot"),
                           TrialOptions(seed=1, max_time_s=20, neighbour_velocities="estimated"))
    assert np.array(a.chosen_velocities).shape == np.array(b.chosen_velocities).shape
    assert not np.allclose(np.array(a.chosen_velocities), np.array(b.chosen_velocities))
