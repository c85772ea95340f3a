"""``hil experiment``: sweeps of the paper's experiments, reports, paired comparisons."""
from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from ..campaign_cli import add_hardware_options
from ..cli_args import out_dir
from .spec import ExperimentError, experiments, merge_settings, parse_settings, variant_label

DEFAULT_OUT = Path("out/experiments")


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if not 1 <= v <= 100_000:
        raise argparse.ArgumentTypeError(f"expected an integer in [1, 100000], got {text!r}")
    return v


def _sweep_options() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--runs", type=_positive_int, default=30, help="runs per condition (default 30)")
    p.add_argument("--workers", type=_positive_int, default=None,
                   help="parallel workers (default: every core, os.cpu_count())")
    p.add_argument("--backend", choices=["local", "ray"], default="local",
                   help="local process pool, or Ray (pip install 'grf-hil[ray]')")
    p.add_argument("--ray-address", default=None,
                   help="Ray cluster to join (auto, ray://head:10001); default: a private local instance")
    p.add_argument("--out", type=out_dir, default=None, help="results folder (default out/experiments/NAME)")
    p.add_argument("--set", dest="settings", action="extend", nargs="+", default=[], metavar="KEY=VALUE",
                   help="override a controller (GRFParams), plant (PlantSettings) or trial option, "
                        "e.g. saturation=euclidean traction_force_n=1.2 max_time_s=600; "
                        "prefix controller./plant./trial. to be explicit")
    p.add_argument("--condition", dest="conditions", action="append", default=None, metavar="NAME",
                   help="run only this condition (repeatable)")
    p.add_argument("--no-report", action="store_true", help="do not write report.md and the plots")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def add_experiment_parser(sub) -> argparse.ArgumentParser:
    """The ``experiment`` subcommand (called from :func:`hil.cli.build_parser`)."""
    names = list(experiments())
    e = sub.add_parser("experiment", help="run the paper's experiments (sweeps, reports, comparisons)",
                       description="Run one of the paper's experiments over seeded runs, resumably; "
                                   "write runs.jsonl, 1 Hz traces, report.md and plots.")
    e.add_argument("--list", action="store_true", help="print the experiments and their conditions")
    esub = e.add_subparsers(dest="experiment_cmd", metavar="{NAME,report,compare}")
    common = _sweep_options()
    for name, exp in experiments().items():
        p = esub.add_parser(name, parents=[common], help=exp.description)
        add_hardware_options(p)
        p.set_defaults(func=cmd_experiment_run, experiment=name)
    r = esub.add_parser("report", help="regenerate report.md and the plots of a results folder")
    r.add_argument("dir", help="results folder (with runs.jsonl)")
    r.add_argument("--no-plots", action="store_true")
    r.set_defaults(func=cmd_experiment_report)
    c = esub.add_parser("compare", parents=[common],
                        help="run the default and a variant on the same seeds; paired difference")
    c.add_argument("experiment", choices=names, metavar="NAME", help=f"one of {', '.join(names)}")
    c.add_argument("--variant", dest="variant", action="extend", nargs="+", required=True,
                   metavar="KEY=VALUE", help="the variant's settings (same keys as --set)")
    c.set_defaults(func=cmd_experiment_compare)
    e.set_defaults(func=cmd_experiment, experiment_parser=e)
    return e


def cmd_experiment(args) -> int:
    if args.list:
        for name, exp in experiments().items():
            print(f"{name}: {exp.description}")
            for c in exp.conditions:
                print(f"    {c}")
        return 0
    args.experiment_parser.print_help(sys.stderr)
    return 2


def _backend(args):
    from .backends import make_backend
    if args.backend == "local":
        return make_backend("local", args.workers)
    return make_backend("ray", args.workers, args.ray_address)


def _sweep(args, jobs, out: Path, desc: str):
    from .runner import run_sweep
    signal.signal(signal.SIGTERM, _raise_interrupt)
    backend = _backend(args)
    outcome = run_sweep(jobs, out, backend, progress=not args.quiet, desc=desc)
    for job, err in outcome.errors:
        print(f"hil experiment: {job.condition} run {job.run} (seed {job.seed}) failed: {err}",
              file=sys.stderr)
    return outcome


def _finish(prog: str, outcome, out: Path) -> int | None:
    if outcome.interrupted:
        print(f"{prog}: interrupted; {outcome.completed} new runs kept in {out / 'runs.jsonl'} "
              f"(run the same command to resume)", file=sys.stderr)
        return 130
    return None


def _report(prog: str, out: Path) -> None:
    from .report import write_report
    kept: list[Path] = []
    print(f"report: {write_report(out, kept=kept)}")
    for p in kept:
        print(f"{prog}: kept {p} as it is: some of its runs' traces are missing", file=sys.stderr)


def cmd_experiment_run(args) -> int:
    from .runner import plan_jobs, iter_rows
    from .report import condition_stats, stats_table
    from .spec import variant_hash
    prog = f"hil experiment {args.experiment}"
    try:
        settings = parse_settings(args.settings)
        jobs = plan_jobs(args.experiment, args.runs, settings, args.conditions)
        _backend(args)
    except (ExperimentError, RuntimeError, ValueError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else DEFAULT_OUT / args.experiment
    if args.hardware:
        from ..campaign_cli import cmd_campaign
        return cmd_campaign(args, settings, out)
    if args.config:
        raise ExperimentError("--config is for --hardware campaigns")
    outcome = _sweep(args, jobs, out, args.experiment)
    rc = _finish(prog, outcome, out)
    if rc is not None:
        return rc
    vh = variant_hash(settings)
    keys = {j.key for j in jobs}
    rows = [r for r in iter_rows(out, args.experiment, vh)
            if (r["experiment"], r["condition"], int(r["run"]), r["variant_hash"]) in keys]
    print(f"{args.experiment} ({variant_label(settings)}, variant {vh}): {len(jobs)} runs, "
          f"{outcome.skipped} already recorded, {outcome.completed} run now in {outcome.wall_time_s:.1f} s")
    print(stats_table(condition_stats(rows, args.experiment)))
    if not args.no_report:
        _report(prog, out)
    return 1 if outcome.errors else 0


def cmd_experiment_compare(args) -> int:
    from .report import compare_rows, comparison_table
    from .runner import ResultStore, iter_rows, plan_jobs
    from .spec import effective_config, variant_hash
    prog = f"hil experiment compare {args.experiment}"
    try:
        base = parse_settings(args.settings)
        var = merge_settings(base, parse_settings(args.variant))
        jb = plan_jobs(args.experiment, args.runs, base, args.conditions)
        if all(effective_config(c, var) == effective_config(c, base) for c in {j.condition for j in jb}):
            raise ExperimentError(f"the variant ({variant_label(var)}) changes nothing: "
                                  "its settings are the default's")
        jv = plan_jobs(args.experiment, args.runs, var, args.conditions)
        _backend(args)
    except (ExperimentError, RuntimeError, ValueError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else DEFAULT_OUT / args.experiment
    store = ResultStore(out)
    store.add_comparison(args.experiment, base, var)
    jobs = [j for pair in zip(jb, jv) for j in pair]   # same seed side by side
    outcome = _sweep(args, jobs, out, f"{args.experiment} compare")
    rc = _finish(prog, outcome, out)
    if rc is not None:
        return rc
    want = {(j.condition, j.run) for j in jb}

    def pick(settings):
        return [r for r in iter_rows(out, args.experiment, variant_hash(settings))
                if (r["condition"], int(r["run"])) in want]
    print(f"{args.experiment}: {variant_label(var)} vs {variant_label(base)} on the same seeds "
          f"({outcome.skipped} runs already recorded, {outcome.completed} run now)")
    print(comparison_table(compare_rows(pick(base), pick(var), args.experiment)))
    if not args.no_report:
        _report(prog, out)
    return 1 if outcome.errors else 0


def cmd_experiment_report(args) -> int:
    from .report import unredrawable_plots, write_report
    from .runner import RUNS_FILE
    d = Path(args.dir)
    if not (d / RUNS_FILE).exists():
        raise ExperimentError(f"no {RUNS_FILE} in {d}")
    if not args.no_plots:
        bad = unredrawable_plots(d)
        if bad:
            png, n = bad[0]
            more = f" (and {len(bad) - 1} more plots)" if len(bad) > 1 else ""
            raise ExperimentError(f"will not overwrite {png}{more}: {n} of its runs' traces are missing "
                                  f"(no {d / 'traces'}?); use --no-plots to rewrite report.md only")
    print(write_report(d, plots=not args.no_plots))
    return 0
