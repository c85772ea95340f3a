"""hil.grf_tick.control_tick (sensing and controller in one compiled
call) gives what sense() then choose_velocities() give, on both paths, for
every option set and scene kind; and the parameter record carries GRFParams
by name."""
import numpy as np
import pytest

from hil import grf_controller as grf
from hil import grf_kernel, grf_tick
from hil.grf_controller import GRFParams
from hil.mocap_emulation import sense
from hil.model import Arena, outline_segments, rectangle, transform

pytestmark = pytest.mark.skipif(not grf_kernel.available(), reason="numba is not importable: no kernel to test")

NO_SEG = np.zeros((0, 2, 2))
OPTIONS = [{}, {"saturation": "euclidean"}, {"push_rule": "towards-goal", "push_goal_margin_m": 0.02},
           {"push_rule": "towards-goal-contact"}, {"circling_test": "current", "occlusion_tie": "exact"},
           {"sensing_radius_m": 0.3, "temperature": 0.5}, {"profile": "paper-real"}]


def _scene(seed, n):
    rng = np.random.default_rng(seed)
    arena = Arena(2.0, 2.0, (transform(rectangle(0.15, 0.15), -0.6, 0.6, 0.3),))
    c = rng.uniform(-0.3, 0.3, 2)
    obj = outline_segments(transform(rectangle(0.5, 0.4), c[0], c[1], rng.uniform(-3, 3)))
    ang = rng.uniform(0, 2 * np.pi, n)
    rad = rng.uniform(0.2, 0.7, n)
    pos = np.clip(c + np.c_[rad * np.cos(ang), rad * np.sin(ang)], -0.98, 0.98)
    return pos, rng.uniform(-np.pi, np.pi, n), rng.uniform(-0.06, 0.06, (n, 2)), obj, arena.obstacle_segments(), \
        rng.uniform(-0.8, 0.8, 2), c


@pytest.mark.parametrize("opts", OPTIONS, ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()) or "default")
def test_control_tick_equals_sense_then_choose(opts):
    P = GRFParams().with_(**opts)
    for seed in range(24):
        n = [1, 2, 5, 9, 20][seed % 5]
        pos, yaw, vel, obj, obs, goal, c = _scene(seed, n)
        delivered = seed % 4 == 3             # the object counts as an obstacle
        objs, obss = (NO_SEG, np.concatenate([obs, obj])) if delivered else (obj, obs)
        centre = None if delivered else c
        d = grf.draw(np.random.default_rng(seed), n, P)
        s_t, dec_t = grf_tick.control_tick(pos, yaw, vel, objs, obss, goal, vel, P, draws=d, object_centre=centre)
        for backend in ("kernel", "numpy"):
            s = sense(pos, yaw, vel, objs, obss, goal, P.sensing_radius_m, object_centre=centre, backend=backend)
            dec = grf.choose_velocities(s, vel, P, draws=d, backend=backend)
            for f in ("object_points", "object_hit", "obstacle_points", "obstacle_hit", "neighbours",
                      "beam_directions"):
                np.testing.assert_array_equal(getattr(s_t, f), getattr(s, f), err_msg=f)
            np.testing.assert_array_equal(dec_t.velocities, dec.velocities)
            np.testing.assert_array_equal(dec_t.pushing, dec.pushing)
            np.testing.assert_array_equal(dec_t.sees_object, dec.sees_object)
            np.testing.assert_array_equal(dec_t.sample_pushing, dec.sample_pushing)
            if backend == "kernel":
                np.testing.assert_array_equal(dec_t.sample_energies, dec.sample_energies)


def test_control_tick_without_centre_refuses_goal_rules():
    P = GRFParams(push_rule="towards-goal")
    pos, yaw, vel, obj, obs, goal, c = _scene(3, 5)
    pos[0] = c + (0.3, 0.0)                    # at least one robot sees the object
    with pytest.raises(ValueError, match="centre"):
        grf_tick.control_tick(pos, yaw, vel, obj, obs, goal, vel, P, np.random.default_rng(0))


def test_parameter_record_names_every_constant():
    from hil.grf_kernel import PARAMS_DTYPE, PUSH_TOWARDS_GOAL_CONTACT, SAT_EUCLIDEAN, TIE_EXACT, CIRCLE_CURRENT
    P = GRFParams(saturation="euclidean", push_rule="towards-goal-contact", occlusion_tie="exact",
                  circling_test="current", sensing_radius_m=0.4, push_goal_margin_m=0.03)
    r = grf_tick.kernel_params(P)[0]
    assert r.dtype == PARAMS_DTYPE
    assert (r["lam"], r["margin"], r["keep"]) == (0.4, 0.03, P.keep_index)
    assert (r["sat_mode"], r["push_rule"], r["tie"], r["circ_test"]) == (
        SAT_EUCLIDEAN, PUSH_TOWARDS_GOAL_CONTACT, TIE_EXACT, CIRCLE_CURRENT)
    assert tuple(r["cb_push"]) == grf._cb_constants(*grf.CB_PUSH)
    real = grf_tick.kernel_params(GRFParams().with_(profile="paper-real"))[0]
    assert tuple(real["cb_push"]) == grf._cb_constants(*grf.CB_REAL_PUSH)
    assert grf_tick.kernel_params(P) is grf_tick.kernel_params(P)          # built once per params
    assert P == GRFParams(saturation="euclidean", push_rule="towards-goal-contact", occlusion_tie="exact",
                          circling_test="current", sensing_radius_m=0.4, push_goal_margin_m=0.03)


@pytest.mark.parametrize("seed", range(6))
def test_sensing_kernel_equals_numpy_at_the_reach_of_the_beams(seed):
    """The kernel skips segments out of the beams' reach: robots at exactly
    the sensing radius (and a hair either side) from segment ends and faces,
    on the walls' lines, with beams near-parallel to the segments, must still
    sense what the numpy reference senses."""
    rng = np.random.default_rng(seed)
    lam = [0.5, 0.3, 0.05][seed % 3]
    arena = Arena(2.0, 2.0, (transform(rectangle(0.2, 0.2), 0.3, -0.4, 0.0),
                             transform(rectangle(0.1, 0.3), -0.5, 0.5, 0.7)))
    segs = arena.obstacle_segments()
    obj = outline_segments(transform(rectangle(0.5, 0.4), 0.0, 0.0, [0.0, 0.3, np.pi / 2][seed % 3]))
    allseg = np.concatenate([obj, segs])
    pos, yaw = [], []
    for a, b in allseg:
        e = (b - a) / np.linalg.norm(b - a)
        nrm = np.array([-e[1], e[0]])
        for off in (-1e-9, 0.0, 1e-9, 1e-6):
            for base, direction in ((a, -e), (b, e), ((a + b) / 2, nrm), ((a + b) / 2, -nrm)):
                pos.append(base + direction * (lam + off))
                # beam k points along heading + 0.1 k: near-parallel to the segment
                k = int(rng.integers(0, 63))
                yaw.append(np.arctan2(e[1], e[0]) - 0.1 * k + rng.choice([0.0, 1e-13, -1e-13, 1e-10]))
    pos, yaw = np.clip(np.array(pos), -0.99, 0.99), np.array(yaw)
    vel = np.zeros((len(pos), 2))
    a = sense(pos, yaw, vel, obj, segs, (1.7, 0.0), lam, backend="kernel")
    b = sense(pos, yaw, vel, obj, segs, (1.7, 0.0), lam, backend="numpy")
    for f in ("object_points", "object_hit", "obstacle_points", "obstacle_hit", "neighbours"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    assert a.object_hit.any() and a.obstacle_hit.any()
