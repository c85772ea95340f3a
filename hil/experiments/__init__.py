"""The paper's experiments: seeded, resumable sweeps of named scenarios on a
local process pool or Ray, with t-interval statistics, plots and a report.

    hil experiment --list
    hil experiment scalability --runs 30 --workers 8
    hil experiment compare real-robot --variant saturation=euclidean
    hil experiment report out/experiments/scalability

Modules: :mod:`.spec` (experiments, seeds, ``--set`` parsing), :mod:`.runner`
(jobs, results folder, sweep), :mod:`.backends` (local pool, Ray),
:mod:`.stats` (t intervals), :mod:`.report` (tables, plots, report.md),
:mod:`.cli` (the ``hil experiment`` subcommand).  Names below are imported
lazily so that ``hil demo`` does not pay for scipy and matplotlib.
"""
from importlib import import_module

_EXPORTS = {
    "Experiment": "spec", "ExperimentError": "spec", "derive_seed": "spec", "experiments": "spec",
    "get_experiment": "spec", "parse_settings": "spec", "variant_hash": "spec", "variant_label": "spec",
    "Job": "runner", "ResultStore": "runner", "plan_jobs": "runner", "run_job": "runner",
    "run_sweep": "runner", "LocalBackend": "backends", "RayBackend": "backends",
    "SerialBackend": "backends", "make_backend": "backends", "mean_ci": "stats",
    "paired_difference": "stats", "write_report": "report", "add_experiment_parser": "cli",
}
__all__ = list(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
