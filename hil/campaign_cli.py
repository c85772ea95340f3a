"""``hil experiment NAME --hardware --config lab.yaml [--runs N] [--out DIR]``:
the experiment's seeded runs on the lab's robots, unattended (:mod:`hil.campaign`).

The campaign lives in ``OUT/campaign.sqlite``; the same command again resumes
it from the next unfinished run (after Ctrl-C, a crash or a pause that needs
a person).  Exit status: 0 finished, 3 paused (the reason on stderr), 130
Ctrl-C (robots stopped, campaign paused), 2 bad input, 1 the lab's devices
are held by another process."""
from __future__ import annotations

import math
import signal
import sys
import time
from pathlib import Path

from .experiments.spec import ExperimentError


def add_hardware_options(p) -> None:
    g = p.add_argument_group("hardware campaign (--hardware)")
    g.add_argument("--hardware", action="store_true",
                   help="run on the lab's robots (--config), a reset before every run, unattended")
    g.add_argument("--config", default=None, metavar="LAB.yaml", help="the lab configuration (with --hardware)")
    g.add_argument("--reset-by", choices=["swarm", "operator"], default="swarm",
                   help="who brings the object back to its start pose: the swarm (GRF with the start pose as "
                        "goal; default) or an operator (the campaign waits until the poses show it within 5 cm)")
    g.add_argument("--reset-speed", type=float, default=0.07, metavar="M/S",
                   help="the robots' top speed driving to their start poses (0.01-0.12, default 0.07)")
    g.add_argument("--reset-timeout", type=float, default=None, metavar="S",
                   help="most seconds for the object's return (default 600) and for the robots (default 180)")


def _printer(quiet: bool):
    last = {"t": -math.inf}

    def show(st: dict) -> None:
        if quiet:
            return
        e = st.get("event")
        if e:
            print(f"[campaign {st['campaign']}] {e['text']}", file=sys.stderr, flush=True)
        elif st.get("phase") == "trial" and "t" in st and time.monotonic() - last["t"] >= 10:
            last["t"] = time.monotonic()
            d = st.get("distance_to_goal_m")
            print(f"[campaign {st['campaign']}]   trial t = {st['t']:.0f} s"
                  + (f", object {d:.2f} m from the goal" if isinstance(d, float) else ""), file=sys.stderr,
                  flush=True)
        elif st.get("waiting_for") and st.get("phase") == "waiting" and st.get("state") != "paused":
            print(f"[campaign {st['campaign']}] waiting for {st['waiting_for']}", file=sys.stderr, flush=True)
    return show


def _spec(args, settings):
    from .campaign import CampaignSpec
    kw = {}
    if args.reset_timeout is not None:
        kw = {"object_timeout_s": args.reset_timeout, "robots_timeout_s": args.reset_timeout}
    try:
        return CampaignSpec(args.experiment, args.runs, settings, reset_by=args.reset_by,
                            out_dir=str(args.out), reset_speed_mps=args.reset_speed, **kw)
    except ValueError as e:
        raise ExperimentError(str(e)) from None


def cmd_campaign(args, settings: dict, out: Path) -> int:
    from .campaign import Campaign
    from .campaign_rigs import LabRig
    from .campaign_store import CampaignStore
    from .lab_config import load_lab_config
    prog = f"hil experiment {args.experiment} --hardware"
    if not args.config:
        raise ExperimentError("--hardware needs --config LAB.yaml")
    cfg = load_lab_config(args.config)
    if not cfg.robots or cfg.pose_source.kind == "none":
        raise ExperimentError(f"{args.config}: the lab has no robots or no pose source")
    args.out = out
    spec = _spec(args, settings)
    from .device_lock import DeviceLockError, lock_lab_devices
    try:
        locks = lock_lab_devices(cfg)
    except DeviceLockError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 1
    store = CampaignStore(out / "campaign.sqlite")
    try:
        cid = store.find(spec.to_dict())
        if cid is None:
            cid = store.create(spec.to_dict())
        else:
            print(f"{prog}: resuming campaign {cid} ({len(store.done(cid))} of "
                  f"{len(spec.jobs())} runs done)", file=sys.stderr)
        c = Campaign(store, cid, lambda: LabRig(cfg), on_status=_printer(args.quiet))
        c.return_on_pause = True
        signal.signal(signal.SIGTERM, lambda s, f: (_ for _ in ()).throw(KeyboardInterrupt()))
        try:
            state = c.run()
        except KeyboardInterrupt:
            print(f"{prog}: interrupted: robots stopped, campaign {cid} paused "
                  f"({len(store.done(cid))} runs kept; run the same command to resume)", file=sys.stderr)
            return 130
        rec = store.get(cid)
        if state == "finished":
            print((out / "campaign.md").read_text())
            print(f"report: {out / 'report.md'}")
            return 0
        print(f"{prog}: campaign {cid} {state}: {rec['reason']} ({len(store.done(cid))} runs done; "
              "run the same command to resume)", file=sys.stderr)
        return 3 if state == "paused" else 1
    finally:
        store.close()
        locks.release()
