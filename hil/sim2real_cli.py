"""``hil sim2real RECORDING``: the fallback beside a recorded trial, and a fit of the plant."""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path


def _fixed(items: list[str]) -> dict:
    from .sim2real import FIT_PARAMS, Sim2RealError
    out = {}
    for it in items or []:
        k, sep, v = it.partition("=")
        if not sep or k not in FIT_PARAMS:
            raise Sim2RealError(f"--fix {it!r}: expected NAME=VALUE with NAME one of {', '.join(FIT_PARAMS)}")
        try:
            out[k] = float(v)
        except ValueError:
            raise Sim2RealError(f"--fix {it!r}: {v!r} is not a number") from None
        lo, hi = FIT_PARAMS[k]
        if not (math.isfinite(out[k]) and lo <= out[k] <= hi):
            raise Sim2RealError(f"--fix {it!r}: must be a number in [{lo}, {hi}]")
    return out


def _latency(text: str) -> float | None:
    """``--latency``: ``auto`` (fitted) or seconds in [0, 0.1]."""
    from .sim2real import LATENCY_MAX_S, Sim2RealError
    if text == "auto":
        return None
    try:
        v = float(text)
    except ValueError:
        raise Sim2RealError(f"--latency {text!r}: 'auto' or seconds (0..{LATENCY_MAX_S})") from None
    if not (0.0 <= v <= LATENCY_MAX_S):
        raise Sim2RealError(f"--latency {text!r}: must be 0..{LATENCY_MAX_S} s")
    return v


def _lab(path, scn):
    """The lab's scenario (arena, object, robots, mapping as a hardware trial builds it),
    its robots as r0.. in configuration order, and their wheel calibration."""
    from .lab_config import load_lab_config
    from .sim2real import Sim2RealError
    from .sources.base import BodyMap
    from .trial_manager import Invalid, TrialRequest, build_scenario

    if not Path(path).is_file():
        raise Sim2RealError(f"--config {path}: no such file")
    cfg = load_lab_config(path)
    try:
        req = TrialRequest(mode="hardware", scenario=scn.name if scn is not None else None)
        lab_scn = build_scenario(req, cfg)
    except Invalid as e:
        raise Sim2RealError(f"--config {path}: {e}") from None
    names = [r.name for r in cfg.robots]
    from .limits import robot_name
    body_map = BodyMap.from_dict({**{n: robot_name(i) for i, n in enumerate(names)}, "object": "object"})
    return cfg, lab_scn, body_map, cfg.wheel_calibrations(names)


@dataclass
class _Inputs:
    """What ``hil sim2real`` was asked, checked: nothing is run or written yet."""

    fixed: dict
    latency: float | None          # None: fitted
    params: list[str]
    scn: object                    # the scenario asked for (None: the recording's)
    scn0: object                   # the first recording's scenario
    calibration: object
    recs: list
    out: Path
    created: bool                  # --out did not exist before this run


def _inputs(args) -> _Inputs:
    """Check every argument and load the recordings (Sim2RealError & co. on bad input)."""
    from .scenarios import get_scenario
    from .sim2real import FIT_PARAMS, Sim2RealError, load_recording, scenario_for
    from .sources.base import BodyMap

    if not (1 <= args.seeds <= 100):
        raise Sim2RealError(f"--seeds {args.seeds}: must be 1..100")
    if not (20 <= args.max_ticks <= 5000):
        raise Sim2RealError(f"--max-ticks {args.max_ticks}: must be 20..5000")
    if not (10 <= args.max_evals <= 2000):
        raise Sim2RealError(f"--max-evals {args.max_evals}: must be 10..2000")
    fixed = _fixed(args.fix)
    latency = _latency(args.latency)
    params = [p.strip() for p in args.params.split(",") if p.strip()]
    bad = [p for p in params if p not in FIT_PARAMS]
    if bad or not params:
        raise Sim2RealError(f"--params {args.params!r}: names from {', '.join(FIT_PARAMS)}")
    if args.fit and not [p for p in params if p not in fixed]:
        raise Sim2RealError(f"--fix: every constant of --params {args.params!r} is fixed: nothing to fit")
    body_map = None
    calibration = None
    scn = get_scenario(args.scenario) if args.scenario else None
    if args.config:
        _, scn, body_map, calibration = _lab(args.config, scn)
    if args.map:
        if not Path(args.map).is_file():
            raise Sim2RealError(f"--map {args.map}: no such file")
        body_map = BodyMap.from_yaml(Path(args.map))
    recs = [load_recording(p, body_map) for p in args.recording]
    scn0 = scenario_for(recs[0], scn)
    out = Path(args.out)
    created = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise Sim2RealError(f"--out {out}: cannot create ({e.strerror})") from None
    return _Inputs(fixed, latency, params, scn, scn0, calibration, recs, out, created)


def _progress(args, latency):
    """A tqdm bar on a terminal (None otherwise) and the callback that moves it."""
    bar = None
    if sys.stderr.isatty() and not args.quiet:
        from tqdm import tqdm
        total = args.max_evals + (40 if latency is None else 0) + (20 if args.sensitivity else 0)
        bar = tqdm(total=total if args.fit else args.seeds, file=sys.stderr,
                   desc="fitting" if args.fit else "fallback runs")

    def progress(n, loss=None):
        if bar is not None:
            bar.n = n
            if loss is not None:
                bar.set_postfix_str(f"one-step error {math.sqrt(loss) * 1000:.2f} mm", refresh=False)
            bar.refresh()
    return bar, progress


def _summary_line(real, sims, fit, out: Path) -> str:
    tt = ", ".join("-" if s.transport_time_s is None else f"{s.transport_time_s:.1f}" for s in sims)
    line = (f"recorded transport {real.transport_time_s if real.transport_time_s is not None else '-'} s; "
            f"fallback {tt} s")
    if fit is not None:
        c = ", ".join(f"{k}={v:.3g}" for k, v in fit.constants.items())
        line += f"; fitted {c} (command latency {fit.latency_s * 1000:.0f} ms)"
    return f"{line}; report in {out / 'report.md'}"


def cmd_sim2real(args) -> int:
    from sim_fallback.plant import PlantSettings

    from .lab_config import LabConfigError
    from .model import transform
    from .scenarios import ScenarioError
    from .sim2real import Sim2RealError, closed_loop_runs, constants_of, fit_plant, recorded_run, with_constants
    from .sim2real_report import write_sim2real_report
    from .sources.base import BodyMapError

    prog = "hil sim2real"
    try:
        inp = _inputs(args)
    except (Sim2RealError, ScenarioError, BodyMapError, LabConfigError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    scn, scn0, out = inp.scn, inp.scn0, inp.out
    settings = PlantSettings()
    bar, progress = _progress(args, inp.latency)
    rec = inp.recs[0]
    seeds = [rec.seed] + [rec.seed + 1000 + i for i in range(args.seeds - 1)]
    fit = wf = None
    refit = []
    if args.fit:
        try:
            fit = fit_plant(inp.recs, scn, settings, fixed=inp.fixed, params=inp.params, max_evals=args.max_evals,
                            max_ticks=args.max_ticks, progress=progress, calibration=inp.calibration,
                            latency_s=inp.latency, with_sensitivity=args.sensitivity)
        except Sim2RealError as e:        # e.g. no tick with a robot touching the object
            if bar is not None:
                bar.close()
            if inp.created:
                try:
                    out.rmdir()            # nothing written: leave no empty --out folder behind
                except OSError:
                    pass
            print(f"{prog}: {e}", file=sys.stderr)
            return 2
    if bar is not None:
        bar.close()
    sims = closed_loop_runs(rec, scn, settings, seeds)
    if fit is not None:
        s2, st2 = with_constants(scn0, settings, fit.constants)
        refit = closed_loop_runs(rec, s2, st2, seeds, wheel_factors=wf)
    real = recorded_run(rec, scn)
    outline = transform(scn0.obj.outline, *rec.obj[0])
    write_sim2real_report(out, rec.path, real, sims, scn0.goals[-1], outline, constants_of(scn0, settings),
                          fit, refit, wf)
    if args.config and fit is not None:
        from .lab_config import load_lab_config, save_lab_config, updated
        cfg = load_lab_config(args.config)
        save_lab_config(updated(cfg, plant={k: float(v) for k, v in fit.constants.items()}), args.config)
        print(f"fitted plant constants written to {args.config} (plant:)")
    print(_summary_line(real, sims, fit, out))
    return 0


def add_sim2real_parser(sub) -> None:
    s = sub.add_parser("sim2real", help="compare the fallback with a recorded trial; fit the plant to it")
    s.add_argument("recording", nargs="+",
                   help="trial folder(s) with poses.csv and summary.json (or poses CSV files); "
                        "the fit uses all, the report the first")
    s.add_argument("--config", default=None, help="lab configuration: --fit writes the plant section")
    s.add_argument("--scenario", default=None, help="scenario (default: the one the summary names)")
    s.add_argument("--map", default=None, help="YAML body map: recorded name -> r0.. / object")
    s.add_argument("--out", default="out/sim2real")
    s.add_argument("--seeds", type=int, default=3, help="fallback runs from the first frame (1..100)")
    s.add_argument("--fit", action="store_true", help="fit traction force and frictions (scipy.optimize)")
    s.add_argument("--params", default="traction_force_n,object_friction,robot_object_friction",
                   help="constants to fit (comma-separated; default all three).  The ratio of traction "
                        "to ground friction is decided sharply, their common scale only by the object's "
                        "transients: record trials with different numbers of robots, or hold one with --fix")
    s.add_argument("--fix", action="append", metavar="NAME=VALUE",
                   help="hold a constant at a measured value during the fit (repeatable)")
    s.add_argument("--latency", default="auto", metavar="auto|SECONDS",
                   help="the command latency of the one-step model: how late a tick's wheel command "
                        "reaches the robots after the pose it was computed from (pose age + controller "
                        "+ radio); 'auto' fits it (default), a number holds it (0..0.1 s)")
    s.add_argument("--sensitivity", action="store_true",
                   help="also report how sharply the recordings decide each constant (the loss's "
                        "curvature at the fit, about 20 more evaluations)")
    s.add_argument("--max-evals", type=int, default=150)
    s.add_argument("--max-ticks", type=int, default=400,
                   help="contact ticks per recording the fit uses (evenly thinned; 20..5000)")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_sim2real)
