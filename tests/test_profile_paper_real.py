"""Controller profile ``paper-real`` (issue 16 item 1): the authors'
real-robot node (rezeck/grf_transport src/real.cpp, read at commit 04ee916).

* kernel == numpy == oracle on >= 50 random scenes;
* each real.cpp rule against values computed by hand in the test;
* selectable in scenarios, ``hil demo``, experiments, the REST request and
  the lab configuration; the wheel mapping and the 15 Hz rate in the fallback.
"""
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil import grf_controller as grf
from hil import grf_kernel
from hil.grf_controller import GRFParams
from hil.mocap_emulation import sense
from hil.model import Arena, outline_segments, rectangle, regular_polygon, transform

import grf_oracle as oracle

REAL = GRFParams().with_(profile="paper-real")
NO_SEG = np.zeros((0, 2, 2))
needs_kernel = pytest.mark.skipif(not grf_kernel.available(), reason="numba is not importable: no kernel to test")
ROOT = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------- random scenes
KINDS = ("full", "estimated-velocities", "no-object", "no-obstacles", "edge")


def scene(seed, kind):
    """1-6 robots round the real-robot object (or a triangle) in a 2 x 2 m
    arena with an obstacle; 'edge': robot 1 at 0.2995 m from robot 0 (its
    samples can lose it) and robot 2 at 0.06 m from a wall."""
    rng = np.random.default_rng(seed)
    n = 1 + seed % 6
    arena = Arena(2.0, 2.0, (transform(rectangle(0.15, 0.15), -0.6, 0.6, 0.3),))
    outline = rectangle(0.14, 0.48) if seed % 3 else regular_polygon(3, 0.25)
    c = rng.uniform(-0.4, 0.4, 2)
    obj = transform(outline, c[0], c[1], rng.uniform(-np.pi, np.pi))
    ang = rng.uniform(0, 2 * np.pi, n)
    rad = rng.uniform(0.12, 0.45, n)
    pos = np.clip(c + np.c_[rad * np.cos(ang), rad * np.sin(ang)], -0.95, 0.95)
    if kind == "edge" and n >= 2:
        a = rng.uniform(0, 2 * np.pi)
        pos[1] = pos[0] + 0.2995 * np.array([np.cos(a), np.sin(a)])
    if kind == "edge" and n >= 3:
        pos[2] = (0.94, rng.uniform(-0.5, 0.5))
    yaw = rng.uniform(-np.pi, np.pi, n)
    vel = rng.uniform(-0.3, 0.3, (n, 2))
    nb_vel = vel if kind != "estimated-velocities" else vel + rng.normal(0, 0.05, (n, 2))
    objs = NO_SEG if kind == "no-object" else outline_segments(obj)
    obss = arena.wall_segments() if kind == "no-obstacles" else arena.obstacle_segments()
    if kind == "no-object":                       # delivered: the object is an obstacle
        obss = np.concatenate([obss, outline_segments(obj)])
    goal = rng.uniform(-0.8, 0.8, 2)
    s = sense(pos, yaw, nb_vel, objs, obss, goal, REAL.sensing_radius_m, object_centre=c, backend="numpy")
    return s, vel


SCENES = [(3000 + 37 * k, KINDS[k % len(KINDS)]) for k in range(55)]


@needs_kernel
def test_kernel_equals_numpy_reference_on_random_scenes():
    for seed, kind in SCENES:
        s, vel = scene(seed, kind)
        d = grf.draw(np.random.default_rng(seed), s.n_robots, REAL)
        k = grf.choose_velocities(s, vel, REAL, draws=d, backend="kernel")
        r = grf.choose_velocities(s, vel, REAL, draws=d, backend="numpy")
        what = f"seed {seed} {kind}"
        np.testing.assert_allclose(k.velocities, r.velocities, rtol=0, atol=1e-12, err_msg=what)
        np.testing.assert_allclose(k.sample_energies, r.sample_energies, rtol=1e-12, atol=1e-9, err_msg=what)
        np.testing.assert_array_equal(k.sample_pushing, r.sample_pushing, err_msg=what)
        np.testing.assert_array_equal(k.pushing, r.pushing, err_msg=what)


@needs_kernel
def test_oracle_equals_kernel_on_random_scenes():
    """The loop-by-loop reading of real.cpp (its own beam casting with the
    C++ segment intersection) against the kernel: one robot's whole chain
    per scene (the oracle is slow), every sample's energy and push flag."""
    for seed, kind in SCENES:
        s, vel = scene(seed, kind)
        d = grf.draw(np.random.default_rng(seed), s.n_robots, REAL)
        k = grf.choose_velocities(s, vel, REAL, draws=d, backend="kernel")
        i = seed % s.n_robots
        v, last_e = oracle.choose(s, vel, REAL, d.noise, d.uniform, with_energy=True, robots=[i])
        np.testing.assert_allclose(k.velocities[[i]], v, rtol=0, atol=1e-12, err_msg=f"{seed} {kind}")
        np.testing.assert_allclose(k.energy[[i]], last_e, rtol=1e-9, atol=1e-9)
        samples = grf.proposals(vel, d, REAL)
        for j in range(0, samples.shape[1], 10):
            e, push = oracle.energy_and_push(s, i, samples[i, j], REAL)
            assert k.sample_energies[i, j] == pytest.approx(e, rel=1e-9, abs=1e-9), (seed, i, j)
            assert k.sample_pushing[i, j] == push, (seed, i, j)


def test_scenes_exercise_every_branch():
    """Push, circle, lost neighbours (10000), obstacles within 0.075 m and
    delivered objects all occur in the scenes."""
    push = circle = lost = obs = delivered = 0
    for seed, kind in SCENES:
        s, vel = scene(seed, kind)
        d = grf.draw(np.random.default_rng(seed), s.n_robots, REAL)
        r = grf.choose_velocities(s, vel, REAL, draws=d, backend="numpy")
        push += int(r.sample_pushing.any(axis=1).sum())
        circle += int((~r.sample_pushing).any(axis=1).sum())
        lost += int((r.sample_energies > 5000).any(axis=1).sum())
        delivered += kind == "no-object"
        samples = grf.proposals(vel, d, REAL)
        no_obs = s.__class__(**{**s.__dict__, "obstacle_segments": NO_SEG})
        u0, _ = grf.energies(no_obs, samples, REAL)
        obs += int((np.abs(r.sample_energies - u0) > 0).any(axis=1).sum())
    assert min(push, circle, lost, obs, delivered) > 3, (push, circle, lost, obs, delivered)


# ----------------------------------------------------- rules, by hand
def cb(r, eps, eps0, r0, alpha, q1, q2):
    """The CB potential written out again (real.cpp coulombBuckinghamPotential)."""
    return eps * ((6.0 / (alpha - 6.0)) * math.exp(alpha) * (1.0 - r / r0)
                  - (alpha / (alpha - 6.0)) * (r0 / r) ** 6) + q1 * q2 / (4.0 * math.pi * eps0 * r)


def one_robot(objects=NO_SEG, obstacles=NO_SEG, goal=(1.0, 0.0), heading=0.0, pos=(0.0, 0.0)):
    return sense(np.array([pos]), np.array([heading]), np.zeros((1, 2)), objects, obstacles, goal,
                 REAL.sensing_radius_m, backend="numpy")


def energy_all_paths(s, v, P=REAL, i=0):
    """U(v) of robot i from the numpy reference, the kernel (the chain start)
    and the oracle, checked equal; returns (U, pushing)."""
    vel = np.tile(np.asarray(v, float), (s.n_robots, 1))
    U, push = grf.energies(s, vel[:, None, :], P)
    e, p = oracle.energy_and_push(s, i, tuple(v), P)
    assert U[i, 0] == pytest.approx(e, rel=1e-12, abs=1e-12)
    assert bool(push[i, 0]) == p
    if grf_kernel.available():
        d = grf.Draws(np.zeros((s.n_robots, P.n_proposals, 2)), np.full((s.n_robots, P.n_proposals), 0.5))
        k = grf.choose_velocities(s, vel, P, draws=d, backend="kernel")
        assert k.sample_energies[i, 0] == pytest.approx(U[i, 0], rel=1e-12, abs=1e-12)
    return float(U[i, 0]), bool(push[i, 0])


def still_neighbour_energy(v=(0.0, 0.0), m=7.0, vmax=0.30):
    """fof_Ust with no neighbour: KE(1e-9, m) + KE(m, vmax - |v|^2)."""
    return 0.5 * 1e-9 * m + 0.5 * m * (vmax - (v[0] ** 2 + v[1] ** 2))


def test_constants_and_chain_of_the_real_node():
    """Constructor: lambda 0.30, safe zone 0.15, mass 7.0, vmax 0.30, dt
    0.01, initial velocity (vmax, vmax); metropolisHastings: 100 proposals,
    mean of chain[int(0.6 * 101):] = 41 entries; main(): 15 Hz."""
    P = REAL
    assert (P.sensing_radius_m, P.safezone_m, P.mass, P.vmax_mps, P.horizon_s) == (0.30, 0.15, 7.0, 0.30, 0.01)
    assert (P.n_proposals, P.keep_index, P.n_proposals + 1 - P.keep_index) == (100, 60, 41)
    assert (P.rho, P.lost_energy, P.control_rate_hz, P.mapping) == (0.5, 10000.0, 15.0, "epuck")
    np.testing.assert_array_equal(grf.initial_velocities(2, P), np.full((2, 2), 0.30))
    # keys given with the profile override it; switching back restores paper-sim
    assert GRFParams().with_(profile="paper-real", mass=9.0).mass == 9.0
    assert P.with_(profile="paper-sim") == GRFParams()
    assert GRFParams().with_(sensing_radius_m=0.3).with_(profile="paper-real").sensing_radius_m == 0.3


@pytest.mark.parametrize("backend", ["numpy", "kernel"])
def test_output_is_the_mean_of_the_last_41_of_101_chain_entries(backend):
    if backend == "kernel" and not grf_kernel.available():
        pytest.skip("numba is not importable")
    s = one_robot()
    rng = np.random.default_rng(5)
    d = grf.Draws(rng.standard_normal((1, 100, 2)), np.zeros((1, 100)))     # u = 0: every proposal accepted
    v0 = np.array([[0.1, -0.05]])
    out = grf.choose_velocities(s, v0, REAL, draws=d, backend=backend)
    props = np.clip(v0[0] + 0.05 * d.noise[0], -10, 10)
    props = props * (0.3 / np.maximum(np.abs(props).max(axis=1), 0.3))[:, None]   # saturation at vmax
    chain = np.vstack([v0, props])                                            # 101 entries
    np.testing.assert_allclose(out.velocities[0], chain[60:].mean(axis=0), rtol=0, atol=1e-15)
    assert out.sample_energies.shape == (1, 101)


def test_object_points_are_cast_again_from_p_prime_and_push_returns_at_once():
    """One object point (a 2 cm plate 0.2 m ahead, only beam 0 hits it),
    goal ahead: the point is on the line robot -> goal (both sides), rate 1
    > 0.5, factor 5: Ut = CB(5 dist) with q1 = -8e6, alone (no kinetic
    term).  The points passed in the sensing are ignored: emptied, the
    energy is the same."""
    plate = np.array([[[0.2, -0.01], [0.2, 0.01]]])
    s = one_robot(plate)
    U, push = energy_all_paths(s, (0.0, 0.0))
    ut = cb((0.2 + 1e-9) * 5.0, 0.04, 0.04, 0.8, 1.0, -8000000.0, 1.0)
    assert push
    assert U == pytest.approx(ut + still_neighbour_energy(), rel=1e-12)
    blind = s.__class__(**{**s.__dict__, "object_hit": np.zeros_like(s.object_hit)})
    assert energy_all_paths(blind, (0.0, 0.0))[0] == U
    # from p' = p + v dt with v = (0.3, 0): the point is 0.197 m away
    U2, _ = energy_all_paths(s, (0.3, 0.0))
    ut2 = cb((0.2 - 0.003 + 1e-9) * 5.0, 0.04, 0.04, 0.8, 1.0, -8000000.0, 1.0)
    assert U2 == pytest.approx(ut2 + still_neighbour_energy((0.3, 0.0)), rel=1e-9)


def test_no_point_on_one_side_is_factor_1_2_and_far_points_are_skipped():
    """Goal behind the robot: the plate point is farther from the goal than
    the robot, no point counts, factor 1.2: Ut = CB(1.2 * 1.8 dist; -64).
    The 62 beams that miss are skipped (the sim rules would price the
    sample 1e3), and a single point makes no pair: object mass 0."""
    plate = np.array([[[0.2, -0.01], [0.2, 0.01]]])
    s = one_robot(plate, goal=(-1.0, 0.0))
    U, push = energy_all_paths(s, (0.0, 0.0))
    ut = cb((0.2 + 1e-9) * 1.2 * 1.8, 0.04, 0.04, 0.8, 1.0, -64.0, 1.0)
    assert not push
    assert U == pytest.approx(ut + still_neighbour_energy(), rel=1e-12)


def _plate_points(heading, y0, y1, x=0.2):
    """Beam hits (beam index, point) on the plate x = 0.2, y in [y0, y1]."""
    out = []
    for k in range(63):
        a = heading + 0.1 * k
        if math.cos(a) <= 0:
            continue
        y = x * math.tan(a)
        if y0 <= y <= y1:
            out.append((k, (x, y)))
    return out


def test_rate_at_most_one_half_is_factor_2_2_with_pairs_of_18_8_mass():
    """Heading 0.05 rad, plate y in [-0.01, 0.06] 0.2 m ahead, goal (1, 0):
    beams 62, 0, 1, 2 hit; one point right of robot -> goal, three left:
    rate 1/3 <= 0.5, factor 2.2 (the sim rule, rho 0.4, would circle too;
    see the next test for the threshold).  Each point adds CB(2.2 * 1.8
    dist; -64); the pairs (62, 0), (0, 1), (1, 2) (wrapping) add 18.8 x
    mass each and their steps to the gradient (direction from goCWise at
    p')."""
    h = 0.05
    plate = np.array([[[0.2, -0.01], [0.2, 0.06]]])
    s = one_robot(plate, heading=h)
    hits = dict(_plate_points(h, -0.01, 0.06))
    assert sorted(hits) == [0, 1, 2, 62]
    U, push = energy_all_paths(s, (0.0, 0.0))
    order = [62, 0, 1, 2]                        # the C++ loop visits beams 0..62; the sum is the same set
    ut = 0.0
    for k in range(63):
        if k in hits:
            ut += cb((math.hypot(*hits[k]) + 1e-9) * 2.2 * 1.8, 0.04, 0.04, 0.8, 1.0, -64.0, 1.0)
    # goCWise at p' = p: front point 0.15 m along the heading; sides of the points
    f = (0.15 * math.cos(h), 0.15 * math.sin(h))
    sides = [f[1] * (o[0] - f[0]) - f[0] * (o[1] - f[1]) for o in hits.values()]
    cwise = sum(v >= -1e-7 for v in sides) >= sum(v <= 1e-7 for v in sides)
    gx = gy = 0.0
    for a, b in zip(order[:-1], order[1:]):
        d = np.subtract(hits[b], hits[a]) if cwise else np.subtract(hits[a], hits[b])
        gx, gy = gx + d[0], gy + d[1]
    mo = 3 * 18.8 * 7.0
    expect = ut + 0.5 * (gx * gx + gy * gy + 1e-9) * mo + 0.5 * mo * 0.30 + still_neighbour_energy()
    assert not push
    assert U == pytest.approx(expect, rel=1e-9)


def test_push_threshold_is_rate_above_one_half_with_the_cxx_epsilon():
    """Counts 1 : 2 (rate exactly 0.5): the C++ adds DBL_EPSILON to the rate
    and 0.5 + eps > 0.5, so it pushes; 1 : 3 does not (previous test)."""
    h = 0.05
    plate = np.array([[[0.2, -0.01], [0.2, 0.035]]])   # beams 62, 0, 1: one right, two left
    s = one_robot(plate, heading=h)
    assert sorted(dict(_plate_points(h, -0.01, 0.035))) == [0, 1, 62]
    U, push = energy_all_paths(s, (0.0, 0.0))
    assert push
    first = math.hypot(*dict(_plate_points(h, -0.01, 0.035))[0])   # the first in-range point: beam 0
    assert U == pytest.approx(cb((first + 1e-9) * 5.0, 0.04, 0.04, 0.8, 1.0, -8e6, 1.0)
                              + still_neighbour_energy(), rel=1e-9)
    assert grf.real_factor([1], [2], REAL)[0] == 5.0 and grf.real_factor([1], [3], REAL)[0] == 2.2
    assert grf.real_factor([0], [3], REAL)[0] == 1.2


def test_obstacles_are_cast_from_p_prime_with_0_2_rad_beams_within_half_the_safe_zone():
    """A wall 0.07 m ahead: of the 32 beams (0.2 rad apart) those at 0, 0.2,
    -0.083 (6.2) and -0.283 (6.0) rad meet it within 0.075 m = 0.5 safe
    zone; each adds CB(1.5 dist; 16, 1).  With 0.1 rad beams more would."""
    wall = np.array([[[0.07, -1.0], [0.07, 1.0]]])
    s = one_robot(obstacles=wall, goal=(-0.5, 0.0))
    U, _ = energy_all_paths(s, (0.0, 0.0))
    us = 0.0
    for k in range(32):
        a = 0.2 * k
        if math.cos(a) > 0:
            d = 0.07 / math.cos(a) + 1e-9
            if d <= 0.075:
                us += cb(d * 1.5, 0.04, 0.04, 0.8, 1.0, 16.0, 1.0)
    assert sum(0.07 / math.cos(0.2 * k) <= 0.075 for k in range(32) if math.cos(0.2 * k) > 0) == 4
    assert U == pytest.approx(us + still_neighbour_energy(), rel=1e-12)
    # from p' = p + v dt, v = (-0.3, 0): 3 mm farther, one beam fewer
    U2, _ = energy_all_paths(s, (-0.3, 0.0))
    us2 = sum(cb((0.073 / math.cos(0.2 * k) + 1e-9) * 1.5, 0.04, 0.04, 0.8, 1.0, 16.0, 1.0)
              for k in range(32) if math.cos(0.2 * k) > 0 and 0.073 / math.cos(0.2 * k) + 1e-9 <= 0.075)
    assert U2 == pytest.approx(us2 + still_neighbour_energy((-0.3, 0.0)), rel=1e-9)


def test_neighbour_term_cb_1_1_saturation_1_and_10000_beyond_sensing():
    """Robot 1 at 0.2 m (between safe zone and lambda), standing: Ust =
    CB(1.1 d; 16, -1) + KE(|sat(v1 - v, 1)|^2 + 1e-9, 2 m) + KE(2 m, vmax -
    |v|^2).  Robot 1 at 0.2995 m: a sample moving away (p' 3 mm back) loses
    it, and the whole term is 10000."""
    pos = np.array([[0.0, 0.0], [0.2, 0.0]])
    vel = np.array([[0.0, 0.0], [0.0, 0.0]])
    s = sense(pos, np.zeros(2), vel, NO_SEG, NO_SEG, (1.0, 1.0), 0.3, backend="numpy")
    assert s.neighbours[0, 1]
    v = (0.0, 0.3)
    U, _ = energy_all_paths(s, v)
    d = math.hypot(0.2, 0.003) + 1e-9
    vr = (0.0 - v[0], 0.0 - v[1])                # |vr| < 1: not saturated
    expect = (cb(d * 1.1, 0.04, 0.04, 0.8, 1.0, 16.0, -1.0)
              + (0.5 * (vr[0] ** 2 + vr[1] ** 2 + 1e-9) * 14.0 + 0.5 * 14.0 * (0.3 - 0.09)))
    assert U == pytest.approx(expect, rel=1e-12)
    pos[1] = (0.2995, 0.0)
    s = sense(pos, np.zeros(2), vel, NO_SEG, NO_SEG, (1.0, 1.0), 0.3, backend="numpy")
    assert energy_all_paths(s, (-0.3, 0.0))[0] == 10000.0
    assert energy_all_paths(s, (0.3, 0.0))[0] < 10000.0


def test_sim_profile_is_unchanged_by_the_profile_field():
    """paper-sim is today's default: the same energies as before the field
    existed (the default GRFParams), and the scenarios' constants."""
    from hil.scenarios import get_scenario
    assert GRFParams().profile == "paper-sim"
    p = get_scenario("real-robot").params
    assert (p.profile, p.sensing_radius_m, p.horizon_s, p.vmax_mps, p.mass, p.n_proposals) == \
        ("paper-sim", 0.3, 0.5, 0.06, 8000.0, 60)
    assert get_scenario("scalability-10").params == GRFParams()


def test_paper_real_refuses_the_sim_only_options():
    for kw in ({"push_rule": "towards-goal"}, {"circling_test": "current"}):
        with pytest.raises(ValueError, match=next(iter(kw))):
            GRFParams().with_(profile="paper-real", **kw)
    with pytest.raises(ValueError, match="profile"):
        GRFParams(profile="paper-lab")
    with pytest.raises(ValueError, match="profile"):
        GRFParams().with_(profile="paper-lab")


# ------------------------------------------------ wheel mapping, 15 Hz
def test_epuck_wheel_mapping_is_the_real_nodes():
    """update(): |err| > pi/36: linear 0.045, angular 3.6 err / 3; else linear
    clamp(0.25 |v|, 0.045, 0.075), angular 1.4 err / 3."""
    from hil.wheel_mapping import unicycle
    e_big, e_small = math.pi / 36 + 1e-6, math.pi / 36 - 1e-6
    v = np.array([[0.3 * math.cos(e_big), 0.3 * math.sin(e_big)], [0.3 * math.cos(e_small), 0.3 * math.sin(e_small)],
                  [0.1, 0.0], [0.4, 0.0]])
    lin, ang = unicycle(v, np.zeros(4), "epuck", 0.3)
    np.testing.assert_allclose(lin, [0.045, 0.075, 0.045, 0.075], rtol=0, atol=1e-15)
    np.testing.assert_allclose(ang, [3.6 * e_big / 3.0, 1.4 * e_small / 3.0, 0.0, 0.0], rtol=1e-12, atol=1e-15)


def test_fallback_runs_the_real_profile_at_15_hz_with_the_epuck_mapping(monkeypatch):
    """The clock ticks every 1/15 s, the plant in whole 1/60 s steps (its
    time equals the clock's), and the wheel commands are the e-puck
    mapping's although the scenario says 'sim'."""
    from hil import trial as trial_mod
    from hil.fallback import plant_settings_for, run_fallback_trial
    from hil.scenarios import get_scenario
    from hil.trial import TrialOptions
    from sim_fallback.plant import PlantSettings
    scn = get_scenario("real-robot-paper-real")
    assert scn.mapping == "sim" and scn.params.mapping == "epuck"
    assert plant_settings_for(scn, PlantSettings()).physics_dt_s == pytest.approx(1 / 60, abs=1e-15)
    assert plant_settings_for(get_scenario("real-robot"), PlantSettings()) == PlantSettings()
    modes = []
    real = trial_mod.holonomic_to_steps
    monkeypatch.setattr(trial_mod, "holonomic_to_steps", lambda *a, **k: modes.append(a[3]) or real(*a, **k))
    hook = {}
    r = run_fallback_trial(scn, TrialOptions(seed=1, max_time_s=1.0),
                           runner_hook=lambda runner, plant, io: hook.update(plant=plant))
    t = np.array([m.t for m in r.ticks])
    np.testing.assert_allclose(np.diff(t), 1 / 15, atol=1e-12)
    assert hook["plant"].time_s == pytest.approx(t[-1], abs=1e-9)     # the plant kept pace with the clock
    assert set(modes) == {"epuck"}
    # the first tick's chains start at (vmax, vmax) = (0.3, 0.3)
    assert np.abs(r.chosen_velocities[0]).max() <= 0.3 + 1e-12


# ------------------------------------------------------------ selection
def test_scenario_yaml_selects_a_profile(tmp_path):
    from hil.scenarios import ScenarioError, scenario_from_dict, _resolve, _raw
    d = _resolve("real-robot", _raw())
    d["controller"] = {**d["controller"], "profile": "paper-real"}
    scn = scenario_from_dict("x", d)
    assert scn.params == REAL
    d["controller"] = {"profile": "paper-lab"}
    with pytest.raises(ScenarioError, match="profile"):
        scenario_from_dict("x", d)


def test_experiment_set_profile():
    from hil.experiments.spec import ExperimentError, effective_config, parse_settings
    s = parse_settings(["profile=paper-real"])
    assert s == {"controller": {"profile": "paper-real"}}
    cfg = effective_config("real-robot", s)["controller"]
    assert (cfg["profile"], cfg["vmax_mps"], cfg["horizon_s"], cfg["mass"], cfg["n_proposals"]) == \
        ("paper-real", 0.3, 0.01, 7.0, 100)
    with pytest.raises(ExperimentError, match="profile"):
        parse_settings(["profile=paper-lab"])


def test_rest_request_and_lab_configuration_select_a_profile():
    from pydantic import ValidationError

    from hil.lab_config import LabConfigError, parse_lab_config
    from hil.trial_manager import Invalid, TrialRequest, build_scenario
    scn = build_scenario(TrialRequest(controller={"profile": "paper-real"}), None)
    assert scn.params == REAL
    with pytest.raises(ValidationError, match="profile"):        # the request model bounds it
        TrialRequest(controller={"profile": "paper-lab"})
    with pytest.raises(Invalid, match="push_rule"):               # a combination the profile refuses
        build_scenario(TrialRequest(controller={"profile": "paper-real", "push_rule": "towards-goal"}), None)
    lab = parse_lab_config({"controller": {"profile": "paper-real"}})
    assert build_scenario(TrialRequest(), lab).params == REAL
    # the request's own profile wins over the lab's
    assert build_scenario(TrialRequest(controller={"profile": "paper-sim"}), lab).params.profile == "paper-sim"
    assert parse_lab_config({}).controller.profile is None
    with pytest.raises(LabConfigError, match="controller.profile"):
        parse_lab_config({"controller": {"profile": "fast"}})
    with pytest.raises(LabConfigError, match="controller"):
        parse_lab_config({"controller": {"profle": "paper-real"}})


def test_demo_controller_profile_option(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = tmp_path / "demo"
    p = subprocess.run([sys.executable, "-m", "hil.cli", "demo", "--controller-profile", "paper-real",
                        "--max-time", "0.5", "--no-record", "--quiet", "--link", "direct", "--out", str(out)],
                       capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 0, p.stderr
    assert (out / "summary.json").exists()
    bad = subprocess.run([sys.executable, "-m", "hil.cli", "demo", "--controller-profile", "fast",
                          "--out", str(tmp_path / "bad")], capture_output=True, text=True, env=env, timeout=120)
    assert bad.returncode == 2 and "--controller-profile" in bad.stderr and "Traceback" not in bad.stderr
    assert not (tmp_path / "bad").exists()


def test_rest_api_runs_a_paper_real_trial_on_a_real_server(tmp_path):
    """POST /trials with controller.profile through a real uvicorn: the
    fallback trial runs at the node's 15 Hz (16 ticks in 1 s, 11 with
    paper-sim); a bad profile is a 422 naming it; the lab file's
    controller.profile is accepted by PUT /config."""
    from test_server_util import Server, wait_ended
    with Server(tmp_path / "data", env={"PYTHONPATH": str(ROOT)}) as srv:
        c = srv.client()
        ticks = {}
        for prof in ("paper-real", "paper-sim"):
            r = c.post("/trials", json={"mode": "fallback", "controller": {"profile": prof}, "max_time_s": 1.0,
                                        "seed": 2, "start": True, "record_rrd": False})
            assert r.status_code == 201, r.text
            st = wait_ended(c, r.json()["id"], timeout_s=120)
            assert st["state"] == "finished", st
            ticks[prof] = st["summary"]["ticks_recorded"]
        assert ticks == {"paper-real": 16, "paper-sim": 11}
        r = c.post("/trials", json={"mode": "fallback", "controller": {"profile": "paper-lab"}})
        assert r.status_code == 422 and "profile" in r.text
        r = c.put("/config", json={"controller": {"profile": "paper-real"}})
        assert r.status_code == 200 and r.json()["controller"]["profile"] == "paper-real"
        assert c.put("/config", json={"controller": {"profile": "x"}}).status_code == 422
