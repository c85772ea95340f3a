"""The compiled choice of :func:`hil.grf_controller.choose_velocities`: the
kernels' parameter record (:func:`kernel_params`) and the calls of
:mod:`hil.grf_kernel`'s choice kernels, returning the kernels' arrays (the
controller makes its Decision of them).  Below the controller: it imports
its constants (grf_params, grf_potentials, grf_energy_real), never
:mod:`hil.grf_controller` itself, so the controller may call it."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from . import grf_kernel as K
from .grf_energy_real import (CB_REAL_CIRCLE, CB_REAL_NEIGHBOUR, CB_REAL_OBSTACLE, CB_REAL_PUSH, REAL_CIRCLE_FACTOR,
                              REAL_CIRCLE_SCALE, REAL_NEIGHBOUR_SATURATION, REAL_NEIGHBOUR_SCALE,
                              REAL_NO_SIDE_FACTOR, REAL_OBJECT_MASS_PER_PAIR, REAL_OBSTACLE_SCALE,
                              REAL_PUSH_FACTOR)
from .grf_params import GRFParams
from .grf_potentials import CB_CIRCLE, CB_NEIGHBOUR, CB_OBSTACLE, CB_PUSH, DBL_EPSILON, _cb_constants
from .mocap_emulation import N_OBSTACLE_BEAMS_REAL, OBSTACLE_BEAM_STEP_REAL, Sensing, beam_directions

if TYPE_CHECKING:
    from .grf_controller import Draws


def kernel_params(P: GRFParams) -> np.ndarray:
    """The kernels' parameter record (``grf_kernel.PARAMS_DTYPE``, one
    element) of ``P``: its constants, the profile's potentials folded as
    :func:`coulomb_buckingham` evaluates them, the options as named codes.
    Built once per GRFParams (kept on the frozen instance)."""
    rec = P.__dict__.get("_kernel_record")
    if rec is not None:
        return rec
    rec = np.zeros(1, K.PARAMS_DTYPE)
    r = rec[0]
    reach = P.safezone_m + 2.0 * P.vmax_mps * P.horizon_s
    for name, value in (("lam", P.sensing_radius_m), ("dt", P.horizon_s), ("safe", P.safezone_m),
                        ("vmax", P.vmax_mps), ("mass", P.mass), ("std", P.proposal_std_mps), ("rho", P.rho),
                        ("grad_sat", P.grad_saturation), ("lost_e", P.lost_energy),
                        ("margin", P.push_goal_margin_m), ("tol", P.collinear_tol), ("reach2", reach * reach),
                        ("eps", DBL_EPSILON), ("obs_scale", REAL_OBSTACLE_SCALE),
                        ("nb_scale", REAL_NEIGHBOUR_SCALE), ("circ_scale", REAL_CIRCLE_SCALE),
                        ("mass_pair", REAL_OBJECT_MASS_PER_PAIR), ("nb_sat", REAL_NEIGHBOUR_SATURATION),
                        ("f_push", REAL_PUSH_FACTOR), ("f_circ", REAL_CIRCLE_FACTOR),
                        ("f_side", REAL_NO_SIDE_FACTOR),
                        ("sat_mode", K.SATURATION_CODES[P.saturation]),
                        ("push_rule", K.PUSH_RULE_CODES[P.push_rule]),
                        ("circ_test", K.CIRCLING_CODES[P.circling_test]),
                        ("tie", K.TIE_CODES[P.occlusion_tie]), ("keep", P.keep_index)):
        r[name] = value
    potentials = ((CB_OBSTACLE, CB_NEIGHBOUR, CB_CIRCLE, CB_PUSH) if P.profile == "paper-sim" else
                  (CB_REAL_OBSTACLE, CB_REAL_NEIGHBOUR, CB_REAL_CIRCLE, CB_REAL_PUSH))
    for name, consts in zip(("cb_obs", "cb_nb", "cb_circ", "cb_push"), potentials):
        r[name] = _cb_constants(*consts)
    rec.setflags(write=False)
    P.__dict__["_kernel_record"] = rec      # frozen dataclass: not a field, not compared
    return rec


def _threshold(draws: Draws, params: GRFParams) -> np.ndarray:
    """-T log u of the acceptance uniforms (as :func:`metropolis_scan`; the
    log in numpy on both paths)."""
    with np.errstate(divide="ignore"):
        threshold = np.log(draws.uniform)
    threshold *= -params.temperature
    return threshold


def _beam_dirs(sensing: Sensing) -> np.ndarray:
    d = sensing.beam_directions
    return d if d is not None else beam_directions(sensing.headings)


def _choose_kernel_real(sensing: Sensing, current: np.ndarray, params: GRFParams, draws: Draws,
                        backend: str | None) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    if sensing.object_segments is None or sensing.obstacle_segments is None:
        raise ValueError("profile 'paper-real' needs the outlines in the sensing (mocap_emulation.sense gives them)")
    n, s = len(current), params.n_proposals + 1
    dirs_obs = beam_directions(sensing.headings, N_OBSTACLE_BEAMS_REAL, OBSTACLE_BEAM_STEP_REAL)
    U, push = np.empty((n, s)), np.empty((n, s), bool)
    out = np.empty((n, 5))
    c = np.ascontiguousarray
    if not K.run("choose_kernel_real", backend, c(sensing.positions), _beam_dirs(sensing), dirs_obs,
                 c(np.asarray(sensing.object_segments, float).reshape(-1, 2, 2)),
                 c(np.asarray(sensing.obstacle_segments, float).reshape(-1, 2, 2)),
                 c(sensing.object_hit), c(sensing.neighbours), c(sensing.neighbour_velocities, float),
                 c(sensing.goal, float), current, c(draws.noise, float), _threshold(draws, params),
                 kernel_params(params), U, push, out):
        return None
    return out, U, push


def run_choose_kernel(sensing: Sensing, current: np.ndarray, params: GRFParams, draws: Draws,
                      backend: str | None) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The compiled choice: the kernel's (out, U, push) for
    :func:`hil.grf_controller.decision_from_kernel`; None when the kernel is
    still being compiled in the background (``grf_kernel.run``): the caller
    takes the numpy path."""
    if params.profile == "paper-real":
        return _choose_kernel_real(sensing, current, params, draws, backend)
    n, s = len(current), params.n_proposals + 1
    centre = sensing.object_centre
    if centre is None:
        if params.push_rule != "occlusion" and (np.count_nonzero(sensing.object_hit, axis=1) >= 2).any():
            raise ValueError(f"push_rule {params.push_rule!r} needs the object's centre in the sensing")
        centre = _NO_CENTRE
    U, push = np.empty((n, s)), np.empty((n, s), bool)
    out = np.empty((n, 5))                 # vx, vy, push share, last energy, sees the object
    c = np.ascontiguousarray
    if not K.run("choose_kernel", backend, c(sensing.positions), _beam_dirs(sensing), c(sensing.object_points),
                 c(sensing.object_hit), c(sensing.obstacle_points), c(sensing.obstacle_hit),
                 c(sensing.neighbours), c(sensing.neighbour_velocities, float), c(sensing.goal, float),
                 c(centre, float), current, c(draws.noise, float), _threshold(draws, params),
                 kernel_params(params), U, push, out):
        return None
    return out, U, push


_NO_CENTRE = np.zeros(2)
