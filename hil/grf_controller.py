"""The GRF controller: Coulomb-Buckingham potentials, kinetic terms and
Metropolis-Hastings sampling of each robot's holonomic velocity.

Faithful to ``grf_controller_spec.md`` and, where the spec leaves it open or
reads differently, to the authors' C++ (see the faithfulness fields of
:class:`GRFParams`).  Vectorised as DESIGN.md decision 3 says: every proposal
is drawn around the robot's current velocity, so the energies of all robots x
61 samples are one numpy batch, and only the 60-step accept/reject scan is
sequential (vectorised over robots).  This numpy code is the reference; the
compiled kernel (:mod:`hil.grf_kernel`, called through :mod:`hil.grf_tick`)
computes the same and is what :func:`choose_velocities` runs by default where
numba is available.

:func:`choose_velocities` is a pure function of (sensing, current velocities,
parameters, numpy Generator).  It knows nothing about where poses come from
or where commands go.

This module is the controller's door (README, docs/controller.md): the
sampling and :func:`choose_velocities` live here; the names of the modules it
is made of are importable from it too: the constants and profiles
(:mod:`hil.grf_params`), the potentials and side tests
(:mod:`hil.grf_potentials`) and the two profiles' energies
(:mod:`hil.grf_energy_sim`, :mod:`hil.grf_energy_real`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import grf_kernel as K
from .grf_energy_real import (CB_REAL_CIRCLE, CB_REAL_NEIGHBOUR, CB_REAL_OBSTACLE, CB_REAL_PUSH, REAL_CIRCLE_FACTOR,
                              REAL_CIRCLE_SCALE, REAL_NEIGHBOUR_SATURATION, REAL_NEIGHBOUR_SCALE,
                              REAL_NO_SIDE_FACTOR, REAL_OBJECT_MASS_PER_PAIR, REAL_OBSTACLE_SCALE,
                              REAL_PUSH_FACTOR, energies_real, real_beams, real_factor)
from .grf_energy_sim import circling_clockwise, energies_sim
from .grf_params import (CIRCLING_TESTS, COLLINEAR_CXX_M2, COLLINEAR_M2, INITIAL_VELOCITIES, OCCLUSION_TIES,
                         PROFILE_CONSTANTS, PROFILE_MAPPING, PROFILES, PUSH_RULES, GRFParams, initial_velocities)
from .grf_potentials import (CB_CIRCLE, CB_NEIGHBOUR, CB_OBSTACLE, CB_PUSH, DBL_EPSILON, FOUR_PI, _cb_constants,
                             coulomb_buckingham, front_points, kinetic, occlusion_pushes, orientation_val,
                             saturate)
from .mocap_emulation import Sensing

__all__ = [  # the controller's public names, wherever they are defined
    "CB_CIRCLE", "CB_NEIGHBOUR", "CB_OBSTACLE", "CB_PUSH", "CB_REAL_CIRCLE", "CB_REAL_NEIGHBOUR",
    "CB_REAL_OBSTACLE", "CB_REAL_PUSH", "CIRCLING_TESTS", "COLLINEAR_CXX_M2", "COLLINEAR_M2", "DBL_EPSILON",
    "FOUR_PI", "INITIAL_VELOCITIES", "OCCLUSION_TIES", "PROFILE_CONSTANTS", "PROFILE_MAPPING", "PROFILES",
    "PUSH_RULES", "REAL_CIRCLE_FACTOR", "REAL_CIRCLE_SCALE", "REAL_NEIGHBOUR_SATURATION",
    "REAL_NEIGHBOUR_SCALE", "REAL_NO_SIDE_FACTOR", "REAL_OBJECT_MASS_PER_PAIR", "REAL_OBSTACLE_SCALE",
    "REAL_PUSH_FACTOR", "SCAN_PYTHON_MAX_ROBOTS", "Decision", "Draws", "GRFParams", "choose_velocities",
    "circling_clockwise", "coulomb_buckingham", "draw", "energies", "energies_real", "energies_sim",
    "front_points", "initial_velocities", "kinetic", "metropolis_scan", "occlusion_pushes",
    "orientation_val", "proposals", "real_beams", "real_factor", "saturate",
    "_cb_constants",   # the kernels' folding of the potentials (hil.grf_tick; tests check it against them)
]


def energies(sensing: Sensing, samples: np.ndarray, params: GRFParams):
    """U(v) for every robot and sample under the profile's rules:
    :func:`~hil.grf_energy_sim.energies_sim` ("paper-sim") or
    :func:`~hil.grf_energy_real.energies_real` ("paper-real").

    samples (N, S, 2) holonomic velocities.  Returns (U (N, S), pushing (N, S)).
    """
    if params.profile == "paper-real":
        return energies_real(sensing, samples, params)
    return energies_sim(sensing, samples, params)


# ------------------------------------------------------------------ sampling
@dataclass
class Draws:
    """The random numbers of one tick: proposal noise and acceptance uniforms."""

    noise: np.ndarray    # (N, K, 2) standard normal
    uniform: np.ndarray  # (N, K) in [0, 1)


def draw(rng: np.random.Generator, n_robots: int, params: GRFParams) -> Draws:
    k = params.n_proposals
    return Draws(rng.standard_normal((n_robots, k, 2)), rng.random((n_robots, k)))


@dataclass
class Decision:
    velocities: np.ndarray      # (N, 2) chosen holonomic velocities
    pushing: np.ndarray         # (N,) the chosen sample's neighbourhood pushes (mode of the kept chain)
    sees_object: np.ndarray     # (N,) at least 2 object points sensed
    energy: np.ndarray          # (N,) energy of the chain's last state
    sample_energies: np.ndarray | None = None   # (N, K+1) U of the chain start and every proposal
    sample_pushing: np.ndarray | None = None    # (N, K+1) whether each sample pushes


def proposals(v0: np.ndarray, draws: Draws, params: GRFParams) -> np.ndarray:
    """(N, K+1, 2): the chain start v0 then K proposals around v0, saturated."""
    prop = v0[:, None, :] + params.proposal_std_mps * draws.noise
    prop = saturate(prop, params.vmax_mps, params.saturation)
    return np.concatenate([v0[:, None, :], prop], axis=1)


SCAN_PYTHON_MAX_ROBOTS = 32


def _scan_lists(U: np.ndarray, threshold: np.ndarray) -> np.ndarray:
    """The accept/reject scan robot by robot in plain Python floats: for a few
    robots this beats numpy's per-call overhead; same arithmetic, same result."""
    out = []
    for u_row, t_row in zip(U.tolist(), threshold.tolist()):
        cur, cur_e = 0, u_row[0]
        row = [0]
        for k in range(1, len(u_row)):
            e = u_row[k]
            if e < cur_e + t_row[k - 1]:
                cur, cur_e = k, e
            row.append(cur)
        out.append(row)
    return np.array(out, dtype=np.intp)


def metropolis_scan(U: np.ndarray, uniform: np.ndarray, temperature: float = 1.0) -> np.ndarray:
    """Indices (N, K+1) of the chain's state after each step (index 0 = start)."""
    # u < exp(-dE/T)  <=>  dE < -T log u, and dE < 0 is implied (-log u >= 0).
    n, k1 = U.shape
    with np.errstate(divide="ignore"):
        threshold = -temperature * np.log(uniform)                # (N, K), +inf for u = 0
    if n <= SCAN_PYTHON_MAX_ROBOTS:
        return _scan_lists(U, threshold)
    idx = np.zeros((k1, n), dtype=np.intp)
    cur = np.zeros(n, dtype=np.intp)
    cur_e = U[:, 0].copy()
    Ut = np.ascontiguousarray(U.T)
    thr = np.ascontiguousarray(threshold.T)
    for k in range(1, k1):
        acc = Ut[k] < cur_e + thr[k - 1]
        np.copyto(cur, k, where=acc)
        np.copyto(cur_e, Ut[k], where=acc)
        idx[k] = cur
    return idx.T


def decision_from_kernel(out: np.ndarray, U: np.ndarray, push: np.ndarray) -> Decision:
    """The Decision of a choice kernel's arrays (:mod:`hil.grf_kernel_call`, :mod:`hil.grf_tick`)."""
    return Decision(out[:, 0:2], out[:, 2] > 0.5, out[:, 4] > 0.5, out[:, 3], U, push)


def choose_velocities(sensing: Sensing, current: np.ndarray, params: GRFParams,
                      rng: np.random.Generator | None = None,
                      draws: Draws | None = None, backend: str | None = None) -> Decision:
    """One control tick for every robot.

    ``current`` (N, 2) are the robots' current holonomic velocities (the
    chains' starts).  Random numbers come from ``rng`` (or pre-drawn ``draws``).
    ``backend``: "auto" (default: the compiled kernel of :mod:`hil.grf_kernel`
    where numba is available), "kernel" or "numpy" (the reference below).
    """
    current = np.ascontiguousarray(current, float).reshape(-1, 2)
    n = len(current)
    if draws is None:
        if rng is None:
            raise ValueError("choose_velocities needs rng or draws")
        draws = draw(rng, n, params)
    if K.use_kernel(backend):
        from .grf_kernel_call import run_choose_kernel
        raw = run_choose_kernel(sensing, current, params, draws, backend)
        if raw is not None:
            return decision_from_kernel(*raw)
    samples = proposals(current, draws, params)
    U, pushing = energies(sensing, samples, params)
    idx = metropolis_scan(U, draws.uniform, params.temperature)
    rows = np.arange(n)[:, None]
    kept = idx[:, params.keep_index:]
    v = samples[rows, kept].mean(axis=1)
    v = saturate(v, params.vmax_mps, params.saturation)
    push_share = pushing[rows, kept].mean(axis=1)
    count = sensing.object_hit.sum(axis=1)
    return Decision(v, push_share > 0.5, count >= 2, U[np.arange(n), idx[:, -1]], U, pushing)
