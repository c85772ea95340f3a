"""Fallback trials: the trial runner against the pymunk plant.

Builds the plant from a scenario (seeded robot placement), the pose stream
out of the plant, the robot I/O into it and a simulated clock in lockstep
(:func:`hil.builder.build_fallback`, from the plant side in
:mod:`hil.fallback_plant`).  Robot I/O is either ``direct`` (wheel commands
straight into the plant) or one of the byte paths through e-puck links and
virtual e-pucks (see :mod:`hil.link_io`).
"""
from __future__ import annotations

from sim_fallback.plant import PlantSettings

from .builder import build_fallback
# the plant side, for the modules that take it from here
from .fallback_plant import DirectPlantIO, build_plant, plant_settings_for, with_constants  # noqa: F401
from .scenarios import Scenario, control_period_s  # noqa: F401
from .trial import TrialOptions, TrialResult


def run_fallback_trial(scn: Scenario, options: TrialOptions = TrialOptions(),
                       settings: PlantSettings = PlantSettings(), link: str = "direct",
                       protocol: str = "epuck1-binary", realtime: bool = False,
                       tracking: str = "sim", runner_hook=None) -> TrialResult:
    """Run one fallback trial to the end and return its result (built by
    :func:`hil.builder.build_fallback`).

    tracking: ``sim`` (poses straight from the plant) or ``camera`` (the plant
    rendered by the virtual camera and tracked by the ArUco tracker).
    """
    with build_fallback(scn, options, settings=settings, link=link, protocol=protocol, realtime=realtime,
                        tracking=tracking) as parts:
        runner = parts.runner()
        if runner_hook:
            runner_hook(runner, parts.plant, parts.io)
        return runner.run()
