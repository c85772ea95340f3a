"""The ``hil`` command line."""
from __future__ import annotations

import signal
import sys

from .cli_args import MAX_ROBOTS, MAX_SEED, MAX_TIME_S, SEED, Parser, in_file, number, out_dir, run_command


ROBOTS = number(1, MAX_ROBOTS, integer=True)
SECONDS = number(0, MAX_TIME_S, lo_open=True)


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


def _progress_bar(total_s: float, enabled: bool):
    from .progress import progress_bar
    bar = progress_bar(total=round(total_s), enabled=enabled, unit="sim-s", desc="trial",
                       bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f} sim-s "
                                  "[{elapsed}<{remaining}, {rate_fmt}] {postfix}")
    if bar.disable:
        bar.close()
        return None, lambda: None
    state = {"last": 0}

    def progress(t: float, dist: float) -> None:
        step = int(t) - state["last"]
        if step >= 1:
            bar.update(step)
            state["last"] = int(t)
            bar.set_postfix_str(f"distance to goal {dist:.2f} m", refresh=False)
    return progress, bar.close


def cmd_demo(args) -> int:
    from .scenarios import get_scenario, list_scenarios
    from .fallback import run_fallback_trial
    from .trial import TrialOptions

    if args.list:
        for name in list_scenarios():
            print(name)
        return 0
    overrides = {"n_robots": args.robots} if args.robots is not None else {}
    scn = get_scenario(args.scenario, **overrides)   # ScenarioError: one line, exit 2
    if args.controller_profile:       # the profile's constants; the scenario's arena, object, goal
        from dataclasses import replace
        scn = replace(scn, params=scn.params.with_(profile=args.controller_profile))
    out = args.out
    max_time = args.max_time if args.max_time is not None else scn.max_time_s
    progress, close_bar = _progress_bar(max_time, not args.quiet)
    opts = TrialOptions(seed=args.seed, max_time_s=max_time, progress=progress,
                        record_path=None if args.no_record else out / "trial.rrd",
                        poses_csv=None if args.no_record else out / "poses.csv")
    runner = {}

    def keep_runner(r, plant, io):
        runner["r"] = r
    try:
        result = run_fallback_trial(scn, opts, link=args.link, protocol=args.protocol,
                                    realtime=args.realtime, tracking=args.tracking,
                                    runner_hook=keep_runner)
    except KeyboardInterrupt:
        close_bar()
        # the runner stopped every robot before it let the interrupt through;
        # its result (ended_by "interrupted") is the summary of what ran
        partial = getattr(runner.get("r"), "result", None)
        where = ""
        if partial is not None:
            partial.write(out)
            where = f"; summary in {out / 'summary.json'}"
        print(f"hil demo: interrupted; every robot was sent stop{where}", file=sys.stderr)
        return 130
    close_bar()
    result.write(out)
    if result.delivered:
        what = f"delivered in {result.transport_time_s:.1f} s"
    else:
        what = f"not delivered ({result.ended_by}, {result.final_distance_m:.2f} m to go)"
    speed = result.sim_time_s / max(result.wall_time_s, 1e-9)
    print(f"{scn.name} seed {args.seed}, {scn.n_robots} robots: {what}; "
          f"{result.sim_time_s:.0f} sim-s in {result.wall_time_s:.1f} s ({speed:.0f}x real time); "
          f"summary in {out / 'summary.json'}")
    return 0


def cmd_replay(args) -> int:
    from .builder import replay
    from .scenarios import get_scenario
    from .trial import TrialOptions

    lab = None
    if args.config is not None:
        from .lab_config import load_lab_config
        lab = load_lab_config(args.config)          # LabConfigError: one line, exit 2
    out = args.out
    scn = get_scenario(args.scenario)
    opts = TrialOptions(seed=args.seed, record_path=None if args.no_record else out / "replay.rrd",
                        max_time_s=args.max_time)
    try:
        result = replay(args.file, scn, args.map, opts, closed_loop=args.closed_loop, link=args.link,
                        protocol=args.protocol, lab=lab)
    except KeyboardInterrupt:
        print("hil replay: interrupted; every robot was sent stop", file=sys.stderr)
        return 130
    result.write(out)
    import numpy as np
    np.save(out / "chosen_velocities.npy", np.array(result.chosen_velocities))
    mode = "closed loop" if args.closed_loop else "open loop"
    print(f"replayed {args.file.name} ({mode}): {len(result.chosen_velocities)} ticks, "
          f"ended by {result.ended_by}; summary and chosen velocities in {out}")
    return 0


def package_version() -> str:
    """The installed distribution's version (package metadata)."""
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("grf-hil")
    except PackageNotFoundError:
        return "unknown (not installed)"


def build_parser(only: str | None = None) -> Parser:
    """The ``hil`` parser; ``only="serve"``: the serve command alone (a server
    process imports no physics, no calibration and no experiment code)."""
    from .grf_server import add_serve_parser
    p = Parser(prog="hil", description="GRF cooperative transport: e-puck HIL stack and fallback")
    p.add_argument("--version", action="version", version=f"hil (grf-hil) {package_version()}")
    sub = p.add_subparsers(dest="command", required=True, title="commands", metavar="COMMAND")
    if only == "serve":
        add_serve_parser(sub)
        return p
    from calibration.cli import add_calibrate_parser

    from .experiments.cli import add_experiment_parser
    from .sim2real_cli import add_sim2real_parser
    d = sub.add_parser("demo", help="run a fallback trial (pymunk plant) of a named scenario")
    d.add_argument("--scenario", default="real-robot", help="scenario name (see --list)")
    d.add_argument("--seed", type=SEED, default=0, help=f"0 .. {MAX_SEED}")
    d.add_argument("--robots", type=ROBOTS, default=None,
                   help=f"number of robots, 1 .. {MAX_ROBOTS} (default: the scenario's)")
    d.add_argument("--out", type=out_dir, default="out/demo", help="output folder for summary.json and trial.rrd")
    d.add_argument("--max-time", type=SECONDS, default=None,
                   help=f"simulated seconds, (0, {MAX_TIME_S:g}] (default: the scenario's)")
    d.add_argument("--no-record", action="store_true", help="do not write the rerun recording")
    d.add_argument("--list", action="store_true", help="print the scenario names and exit")
    d.add_argument("--link", default="loopback", choices=["loopback", "pty", "tcp", "direct"],
                   help="how wheel commands reach the virtual robots: e-puck bytes over an in-process loopback (default), a pty or TCP on 127.0.0.1; direct = no bytes")
    d.add_argument("--protocol", default="epuck1-binary",
                   choices=["epuck1-text", "epuck1-binary", "epuck2"])
    d.add_argument("--tracking", default="sim", choices=["sim", "camera"],
                   help="poses from the plant, or through the virtual camera and the ArUco tracker")
    d.add_argument("--realtime", action="store_true", help="run on wall time at 10 Hz instead of simulated time")
    d.add_argument("--quiet", action="store_true", help="no progress bar")
    d.add_argument("--controller-profile", default=None, choices=["paper-sim", "paper-real"],
                   help="controller profile: paper-sim (the authors' simulation code) or paper-real "
                        "(their real-robot node, src/real.cpp); default: the scenario's")
    d.set_defaults(func=cmd_demo)

    r = sub.add_parser("replay", help="replay a recorded Motive CSV through sensing and the controller")
    r.add_argument("file", type=in_file, help="Motive CSV (e.g. a trial's poses.csv or a real Motive export)")
    r.add_argument("--map", type=in_file, default=None,
                   help="YAML: recorded rigid body (or bone) name -> r0, r1, ... (or the lab's robot names) / object")
    r.add_argument("--config", type=in_file, default=None,
                   help="lab configuration: its arena, object, goal, floor transform and (without --map) body map")
    r.add_argument("--scenario", default="real-robot",
                   help="controller and time limit (and, without --config, arena, object and goal)")
    r.add_argument("--seed", type=SEED, default=0)
    r.add_argument("--closed-loop", action="store_true",
                   help="seed the plant from the first frame and run the trial from there")
    r.add_argument("--max-time", type=SECONDS, default=None, help="closed loop: simulated seconds")
    r.add_argument("--out", type=out_dir, default="out/replay")
    r.add_argument("--no-record", action="store_true")
    r.add_argument("--link", default="loopback", choices=["loopback", "pty", "tcp", "direct"])
    r.add_argument("--protocol", default="epuck1-binary", choices=["epuck1-text", "epuck1-binary", "epuck2"])
    r.set_defaults(func=cmd_replay)
    add_experiment_parser(sub)
    add_calibrate_parser(sub)
    add_serve_parser(sub)
    add_sim2real_parser(sub)
    return p


def _install_signals(args) -> None:
    if args.command != "serve":
        # Any command may drive robots (demo, replay, calibrate robots --live):
        # termination signals become KeyboardInterrupt, so every `finally`
        # that stops the robots runs.  (`serve` leaves SIGINT / SIGTERM to
        # uvicorn's graceful shutdown.)
        for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT):
            signal.signal(sig, _raise_interrupt)
        # Python leaves SIGINT ignored when it was ignored at start (a
        # background job of a script, nohup): Ctrl-C / SIGINT must still stop
        # the robots.
        signal.signal(signal.SIGINT, signal.default_int_handler)


def main(argv=None) -> int:
    """Run a command; a bad argument or input file is one line on stderr and
    exit status 2 (:func:`hil.cli_args.run_command`)."""
    words = sys.argv[1:] if argv is None else list(argv)
    if not words:        # no command: the usage and the commands, exit 2 (argparse's usage-error status)
        print(build_parser().format_help(), end="", file=sys.stderr)
        return 2
    only = "serve" if words[:1] == ["serve"] else None
    return run_command(build_parser(only), argv, before_run=_install_signals)


if __name__ == "__main__":
    sys.exit(main())
