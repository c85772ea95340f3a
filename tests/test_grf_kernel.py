"""The compiled kernel (hil.grf_kernel) against the numpy reference and the
C++-reading oracle, on random scenes for every option set; the C++
faithfulness points of issue 15, each on a scene built for it; the numpy
fallback where numba is missing."""
import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil import grf_controller as grf
from hil import grf_kernel
from hil.grf_controller import GRFParams
from hil.mocap_emulation import Sensing, sense
from hil.model import Arena, outline_segments, rectangle, regular_polygon, transform

import grf_oracle as oracle

pytestmark = pytest.mark.skipif(not grf_kernel.available(), reason="numba is not importable: no kernel to test")

NO_SEG = np.zeros((0, 2, 2))
SIZES = [1, 2, 3, 5, 8, 12, 20, 40]          # robots per scene, cycled; one scene has 1000

OPTION_SETS = {
    "default": {},
    "euclidean": {"saturation": "euclidean"},
    "towards-goal": {"push_rule": "towards-goal", "push_goal_margin_m": 0.02},
    "towards-goal-contact": {"push_rule": "towards-goal-contact", "push_goal_margin_m": 0.01},
    "earlier-reading": {"circling_test": "current", "occlusion_tie": "exact", "collinear_tol": 1e-12},
    "real-robot-lambda": {"sensing_radius_m": 0.3, "temperature": 0.5},
}
SCENE_KINDS = ("full", "estimated-velocities", "no-object", "no-obstacles", "nothing")


def scene(seed, n, kind="full", lam=0.5):
    """n robots round an object (rectangle or triangle), walls, two obstacles."""
    rng = np.random.default_rng(seed)
    half = 1.0 if n < 100 else 2.0
    arena = Arena(2 * half, 2 * half, (transform(rectangle(0.15, 0.15), -0.6, 0.6, 0.3),
                                       transform(rectangle(0.1, 0.2), 0.7, -0.5, 1.0)))
    outline = rectangle(0.5, 0.4) if seed % 3 else regular_polygon(3, 0.35)
    c = rng.uniform(-0.3, 0.3, 2)
    obj = transform(outline, c[0], c[1], rng.uniform(-np.pi, np.pi))
    ang = rng.uniform(0, 2 * np.pi, n)
    rad = rng.uniform(0.2, 0.7, n) if n < 100 else np.sqrt(rng.uniform(0.09, (half - 0.05) ** 2, n))
    pos = np.clip(c + np.c_[rad * np.cos(ang), rad * np.sin(ang)], -half + 0.02, half - 0.02)
    yaw = rng.uniform(-np.pi, np.pi, n)
    vel = rng.uniform(-0.06, 0.06, (n, 2))
    nb_vel = vel if kind != "estimated-velocities" else vel + rng.normal(0, 0.02, (n, 2))
    objs = NO_SEG if kind in ("no-object", "nothing") else outline_segments(obj)
    obss = NO_SEG if kind in ("no-obstacles", "nothing") else arena.obstacle_segments()
    goal = rng.uniform(-half + 0.2, half - 0.2, 2)
    # (the sensing paths agree exactly, test_sensing_kernel_equals_numpy; the
    # numpy one is slow at N = 1000)
    s = sense(pos, yaw, nb_vel, objs, obss, goal, lam, object_centre=c, backend="numpy" if n < 100 else "kernel")
    return s, vel


def scenes_for(option_set):
    """>= 50 scenes per option set: every scene kind, sizes 1..40, and N = 1000."""
    out = []
    for k in range(50):
        kind = SCENE_KINDS[k % len(SCENE_KINDS)]
        out.append((1000 + 97 * k, SIZES[k % len(SIZES)], kind))
    out.append((7, 1000, "full"))
    return out


def _params(option_set):
    return GRFParams(**OPTION_SETS[option_set])


def _compare(a, b, what):
    np.testing.assert_allclose(a.velocities, b.velocities, rtol=0, atol=1e-12, err_msg=what)
    np.testing.assert_allclose(a.sample_energies, b.sample_energies, rtol=1e-9, atol=1e-9, err_msg=what)
    np.testing.assert_array_equal(a.sample_pushing, b.sample_pushing, err_msg=what)
    np.testing.assert_array_equal(a.pushing, b.pushing, err_msg=what)
    np.testing.assert_array_equal(a.sees_object, b.sees_object, err_msg=what)


@pytest.mark.parametrize("option_set", OPTION_SETS)
def test_kernel_equals_numpy_reference(option_set):
    P = _params(option_set)
    worst_v = 0.0
    for seed, n, kind in scenes_for(option_set):
        s, vel = scene(seed, n, kind, P.sensing_radius_m)
        d = grf.draw(np.random.default_rng(seed), n, P)
        k = grf.choose_velocities(s, vel, P, draws=d, backend="kernel")
        r = grf.choose_velocities(s, vel, P, draws=d, backend="numpy")
        _compare(k, r, f"{option_set} seed {seed} n {n} {kind}")
        worst_v = max(worst_v, float(np.abs(k.velocities - r.velocities).max()))
        # the numpy energies() entry agrees with the reference tick's energies
        if n <= 5:
            U, push = grf.energies(s, grf.proposals(vel, d, P), P)
            np.testing.assert_array_equal(U, r.sample_energies)
    assert worst_v <= 1e-12


@pytest.mark.parametrize("option_set", OPTION_SETS)
def test_oracle_equals_kernel(option_set):
    """The C++ reading, loop by loop, against the kernel: chosen velocities
    and every sample's energy; N = 1000 on a subset of its robots."""
    P = _params(option_set)
    for seed, n, kind in scenes_for(option_set):
        s, vel = scene(seed, n, kind, P.sensing_radius_m)
        d = grf.draw(np.random.default_rng(seed), n, P)
        k = grf.choose_velocities(s, vel, P, draws=d, backend="kernel")
        robots = list(range(n)) if n <= 6 else list(range(0, n, n // 6 + 1))    # 6 or 7 robots
        v, last_e = oracle.choose(s, vel, P, d.noise, d.uniform, with_energy=True, robots=robots)
        np.testing.assert_allclose(k.velocities[robots], v, rtol=0, atol=1e-12, err_msg=f"{seed} {n} {kind}")
        np.testing.assert_allclose(k.energy[robots], last_e, rtol=1e-9, atol=1e-9)
        samples = grf.proposals(vel, d, P)
        for i in robots[:1]:
            for j in range(samples.shape[1]):
                e, push = oracle.energy_and_push(s, i, samples[i, j], P)
                assert k.sample_energies[i, j] == pytest.approx(e, rel=1e-9, abs=1e-9), (seed, i, j)
                if s.object_hit[i].sum() >= 2:
                    assert k.sample_pushing[i, j] == push, (seed, i, j)


def test_scenes_exercise_every_branch():
    """The comparisons mean something only if the scenes push, circle in both
    directions, lose neighbours and points, and meet obstacles."""
    P = GRFParams()
    pushes = circles = nbs = obs = lost = 0
    for seed, n, kind in scenes_for("default")[:40]:
        s, vel = scene(seed, n, kind)
        d = grf.draw(np.random.default_rng(seed), n, P)
        k = grf.choose_velocities(s, vel, P, draws=d, backend="kernel")
        sees = s.object_hit.sum(1) >= 2
        pushes += int(k.sample_pushing.any(axis=1).sum())
        circles += int((sees[:, None] & ~k.sample_pushing).any(axis=1).sum())
        nbs += int(s.neighbours.any(axis=1).sum())
        obs += int(s.obstacle_hit.any(axis=1).sum())
        lost += int((k.sample_energies >= 1000.0).any(axis=1).sum())
    assert min(pushes, circles, nbs, obs, lost) > 5, (pushes, circles, nbs, obs, lost)


@pytest.mark.parametrize("seed", range(12))
def test_sensing_kernel_equals_numpy(seed):
    rng = np.random.default_rng(seed)
    n = [1, 2, 7, 60, 300, 1000][seed % 6]
    half = 2.0
    arena = Arena(2 * half, 2 * half, (transform(rectangle(0.2, 0.2), 1.0, 1.0, 0.2),))
    obj = transform(rectangle(0.5, 0.4), *rng.uniform(-0.5, 0.5, 2), rng.uniform(-3, 3))
    pos = rng.uniform(-half + 0.01, half - 0.01, (n, 2)) * (0.4 if seed % 2 else 1.0)
    pos[: n // 10] = np.round(pos[: n // 10], 1)           # some on grid lines with the walls' ends
    yaw = rng.uniform(-np.pi, np.pi, n)
    for objs, obss in ((outline_segments(obj), arena.obstacle_segments()), (NO_SEG, arena.obstacle_segments()),
                       (outline_segments(obj), NO_SEG), (NO_SEG, NO_SEG)):
        a = sense(pos, yaw, np.zeros((n, 2)), objs, obss, (1.7, 0.0), 0.5, backend="kernel")
        b = sense(pos, yaw, np.zeros((n, 2)), objs, obss, (1.7, 0.0), 0.5, backend="numpy")
        for f in ("object_points", "object_hit", "obstacle_points", "obstacle_hit", "neighbours"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)


def test_public_entry_points_pick_the_kernel_by_default(monkeypatch):
    calls = []
    real = grf_kernel.run            # the one door to the kernels, ahead of time or jit
    monkeypatch.setattr(grf_kernel, "run", lambda name, *a: calls.append(name) or real(name, *a))
    s, vel = scene(3, 5)
    grf.choose_velocities(s, vel, GRFParams(), np.random.default_rng(0))
    assert calls == ["choose_kernel"]
    with pytest.raises(ValueError, match="backend"):
        grf.choose_velocities(s, vel, GRFParams(), np.random.default_rng(0), backend="fortran")


def test_numpy_fallback_where_numba_is_missing():
    """With numba unimportable, the same entry points run the numpy path and
    give the kernel's result."""
    code = (
        "import sys; sys.modules['numba'] = None\n"
        "import numpy as np\n"
        "from hil import grf_kernel, grf_controller as grf\n"
        "from hil.mocap_emulation import sense\n"
        "assert not grf_kernel.available()\n"
        "s = sense(np.array([[0.0, 0.0], [0.2, 0.1]]), np.array([0.0, 1.0]), np.zeros((2, 2)),\n"
        "          np.array([[[0.3, -1.0], [0.3, 1.0]]]), np.zeros((0, 2, 2)), (1.0, 0.0), 0.5)\n"
        "d = grf.draw(np.random.default_rng(4), 2, grf.GRFParams())\n"
        "print(repr(grf.choose_velocities(s, np.zeros((2, 2)), grf.GRFParams(), draws=d).velocities.tolist()))\n"
        "try:\n"
        "    grf.choose_velocities(s, np.zeros((2, 2)), grf.GRFParams(), draws=d, backend='kernel')\n"
        "except RuntimeError as e:\n"
        "    print('kernel refused:', e)\n")
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert "kernel refused" in lines[1]
    s = sense(np.array([[0.0, 0.0], [0.2, 0.1]]), np.array([0.0, 1.0]), np.zeros((2, 2)),
              np.array([[[0.3, -1.0], [0.3, 1.0]]]), NO_SEG, (1.0, 0.0), 0.5)
    d = grf.draw(np.random.default_rng(4), 2, GRFParams())
    k = grf.choose_velocities(s, np.zeros((2, 2)), GRFParams(), draws=d, backend="kernel")
    np.testing.assert_allclose(np.array(eval(lines[0])), k.velocities, rtol=0, atol=1e-12)


def test_numba_is_imported_only_when_a_kernel_runs():
    """Processes that never run the controller (server, CLI tools) do not pay
    numba's import."""
    code = ("import sys\nimport hil.trial, hil.grf_server\nprint('numba' in sys.modules)\n"
            "from hil import grf_kernel\ngrf_kernel.available()\n"
            "print('numba' in sys.modules or grf_kernel.aot() is not None)\n")   # (the AOT module needs no numba)
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "True"]


@pytest.mark.parametrize("neighbour_velocities", ["commanded", "estimated"])
def test_a_trial_is_the_same_on_both_paths(monkeypatch, neighbour_velocities):
    from hil.fallback import run_fallback_trial
    from hil.scenarios import get_scenario
    from hil.trial import TrialOptions
    runs = {}
    for backend in ("numpy", "kernel"):
        monkeypatch.setattr(grf_kernel, "_ENV_BACKEND", [backend])
        runs[backend] = run_fallback_trial(get_scenario("real-robot"), TrialOptions(
            seed=5, max_time_s=15.0, neighbour_velocities=neighbour_velocities))
    a, b = (np.array(runs[k].chosen_velocities) for k in ("numpy", "kernel"))
    assert a.shape == b.shape and len(a) >= 100
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    assert runs["numpy"].final_distance_m == runs["kernel"].final_distance_m


# ------------------------------------------------------------- faithfulness
def _points_sensing(robot, heading, points, goal, lam=0.5, neighbours=None):
    """A one-robot Sensing with the given object points (in beam order)."""
    b = 63
    op = np.full((1, b, 2), np.nan)
    hit = np.zeros((1, b), bool)
    op[0, : len(points)] = points
    hit[0, : len(points)] = True
    return Sensing(np.array([robot], float), np.array([heading], float), op, hit, np.full((1, b, 2), np.nan),
                   np.zeros((1, b), bool), np.zeros((1, 1), bool), np.zeros((1, 2)), np.array(goal, float))


def _energies_all_paths(s, samples, P):
    """(numpy energies, pushing), checked against the kernel and the oracle."""
    U, push = grf.energies(s, samples, P)
    d = grf.Draws(np.zeros((s.n_robots, samples.shape[1] - 1, 2)), np.full((s.n_robots, samples.shape[1] - 1), 0.5))
    # samples built as v0 + 0 noise are all v0: compare only the chain start through the kernel
    k = grf.choose_velocities(s, samples[:, 0], P, draws=d, backend="kernel")
    np.testing.assert_allclose(k.sample_energies[:, 0], U[:, 0], rtol=1e-12)
    for i in range(s.n_robots):
        for j in range(samples.shape[1]):
            e, p = oracle.energy_and_push(s, i, samples[i, j], P)
            assert U[i, j] == pytest.approx(e, rel=1e-9), (i, j)
            assert push[i, j] == p
    return U, push


def test_occlusion_tie_pushes_as_the_cxx_does():
    """Counts 2 : 5 on the two sides of robot -> goal: rate = 0.4 exactly, and
    the C++ (rate + DBL_EPSILON > 0.4) pushes; the earlier rule circled."""
    right = [(0.20, -0.05), (0.22, -0.10)]
    left = [(0.20 + 0.02 * k, 0.04 + 0.03 * k) for k in range(5)]
    s = _points_sensing((0.0, 0.0), 0.0, right + left, (1.0, 0.0))
    samples = np.zeros((1, 1, 2))                        # standing still: p' = p
    _, push = _energies_all_paths(s, samples, GRFParams())
    assert push[0, 0]
    _, push = _energies_all_paths(s, samples, GRFParams(occlusion_tie="exact"))
    assert not push[0, 0]


def test_collinear_tolerance_is_the_cxx_one():
    """A point 5e-8 m off the line robot -> goal is collinear for the C++
    (|val| <= 1e-7) and counts for both sides: 1 : 2, the robot pushes; with
    the earlier 1e-12 it is on one side only, 0 : 2, and the robot circles."""
    s = _points_sensing((0.0, 0.0), 0.0, [(0.3, 5e-8), (0.3, 0.1)], (1.0, 0.0))
    samples = np.zeros((1, 1, 2))
    _, push = _energies_all_paths(s, samples, GRFParams())
    assert push[0, 0]
    _, push = _energies_all_paths(s, samples, GRFParams(collinear_tol=1e-12))
    assert not push[0, 0]


def test_circling_direction_is_tested_per_sample_at_the_predicted_position():
    """Heading +x, object points ahead near the heading line: two 0.01-0.015 m
    left of it, one 0.05 m right.  From p the left side wins
    (counter-clockwise).  The sample v = (0, 0.06) puts p' 0.03 m to the
    left, and from p' all three points are right of the front segment: the
    C++ test goes clockwise for that sample, the gradient flips, the energy
    differs from the once-per-robot test."""
    pts = [(0.3, -0.05), (0.3, 0.01), (0.32, 0.015)]
    s = _points_sensing((0.0, 0.0), 0.0, pts, (-2.0, 0.0))     # goal behind the robot: it circles
    samples = np.array([[[0.0, 0.0], [0.0, 0.06], [0.06, 0.0]]])
    U, push = _energies_all_paths(s, samples, GRFParams())
    assert not push.any()
    U_old, _ = _energies_all_paths(s, samples, GRFParams(circling_test="current"))
    assert U[0, 0] == U_old[0, 0] and U[0, 2] == U_old[0, 2]    # p' on the heading line: same sides
    assert U[0, 1] != U_old[0, 1]
    assert grf.circling_clockwise(s, GRFParams()).tolist() == [False]


def test_initial_velocity_is_vmax_vmax():
    P = GRFParams()
    np.testing.assert_array_equal(grf.initial_velocities(3, P), np.full((3, 2), 0.06))
    np.testing.assert_array_equal(grf.initial_velocities(2, P.with_(initial_velocity="zero")), np.zeros((2, 2)))
    from hil.fallback import run_fallback_trial
    from hil.scenarios import get_scenario
    from hil.trial import TrialOptions
    scn = get_scenario("real-robot")
    first = {}
    for iv in ("vmax", "zero"):
        r = run_fallback_trial(dataclasses.replace(scn, params=scn.params.with_(initial_velocity=iv)),
                               TrialOptions(seed=3, max_time_s=0.1))
        first[iv] = np.array(r.chosen_velocities[0])
    # the first chains start at (vmax, vmax): the proposals are drawn round it
    assert first["vmax"].mean(axis=0).sum() > first["zero"].mean(axis=0).sum() + 0.02


def test_new_options_are_validated():
    for kw in ({"circling_test": "sometimes"}, {"occlusion_tie": "fuzzy"}, {"initial_velocity": "fast"},
               {"collinear_tol": -1.0}, {"collinear_tol": 0.1}):
        with pytest.raises(ValueError, match=next(iter(kw))):
            GRFParams(**kw)
