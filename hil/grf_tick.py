"""One control tick on the compiled path: :func:`control_tick` (sensing and
controller in one compiled call, what the trial loop runs); the choice
alone (:func:`hil.grf_controller.choose_velocities`' kernel path) is
:mod:`hil.grf_kernel_call`.  The numpy reference is
:mod:`hil.grf_controller` and :mod:`hil.mocap_emulation`; every function
here gives their results."""
from __future__ import annotations

import numpy as np

from . import grf_kernel as K
from .grf_controller import Decision, Draws, choose_velocities, decision_from_kernel, draw
# the compiled choice (the controller's, below it); kernel_params: the record tests read from here
from .grf_kernel_call import _NO_CENTRE, _threshold, kernel_params, run_choose_kernel  # noqa: F401
from .grf_params import GRFParams
from .mocap_emulation import Sensing, sense, sense_inputs, sense_outputs


def control_tick(positions, headings, neighbour_velocities, object_segments, obstacle_segments, goal,
                 current: np.ndarray, params: GRFParams, rng: np.random.Generator | None = None,
                 draws: Draws | None = None, object_centre=None,
                 backend: str | None = None) -> tuple[Sensing, Decision]:
    """One control tick: the emulated sensing (:func:`hil.mocap_emulation.sense`,
    same arguments, ``sensing_radius`` from ``params``) and the controller
    (:func:`choose_velocities`).  The same results as calling the two; with
    the kernel and the simulation profile both run in one compiled call."""
    current = np.ascontiguousarray(current, float).reshape(-1, 2)
    if draws is None:
        if rng is None:
            raise ValueError("control_tick needs rng or draws")
        draws = draw(rng, len(current), params)
    if params.profile != "paper-sim" or not K.use_kernel(backend) or (
            object_centre is None and params.push_rule != "occlusion"):
        s = sense(positions, headings, neighbour_velocities, object_segments, obstacle_segments, goal,
                  params.sensing_radius_m, object_centre, backend)
        return s, choose_velocities(s, current, params, draws=draws, backend=backend)
    pos, yaw, dirs, segs, n_obj, nb_vel, goal, centre = sense_inputs(
        positions, headings, neighbour_velocities, object_segments, obstacle_segments, goal, object_centre)
    n, n_s = len(pos), params.n_proposals + 1
    pts, hits, nb = sense_outputs(n)
    U, push = np.empty((n, n_s)), np.empty((n, n_s), bool)
    out = np.empty((n, 5))
    if not K.run("tick_kernel", backend, pos, dirs, segs, n_obj, pts, hits, nb, nb_vel, goal,
                 _NO_CENTRE if centre is None else centre, current, np.ascontiguousarray(draws.noise, float),
                 _threshold(draws, params), kernel_params(params), U, push, out):
        s = sense(pos, yaw, nb_vel, segs[:n_obj], segs[n_obj:], goal, params.sensing_radius_m, centre, "numpy")
        return s, choose_velocities(s, current, params, draws=draws, backend="numpy")
    return (Sensing(pos, yaw, pts[0], hits[0], pts[1], hits[1], nb, nb_vel, goal, centre, segs[:n_obj],
                    segs[n_obj:], dirs), decision_from_kernel(out, U, push))
