"""A campaign's report: the fallback runs of the same seeds (run by the
ordinary sweep, ``hil experiment NAME``, in a child process: a server process
imports no physics), ``report.md`` and its plots as for any experiment
(:mod:`hil.experiments.report`, the hardware runs as the variant
``mode=hardware`` paired with the default on the same seeds), and a section
that sets every hardware run beside its fallback run, with the resets."""
from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

CAMPAIGN_MD = "campaign.md"


def _set_args(settings: dict) -> list[str]:
    out = []
    for section, kv in sorted(settings.items()):
        for k, v in sorted(kv.items()):
            out.append(f"{section}.{k}={v}")
    return ["--set", *out] if out else []


def run_fallback_pairs(spec, timeout_s: float = 3600.0) -> str | None:
    """The fallback runs of the campaign's seeds into its results folder
    (already recorded ones are skipped); None, or what went wrong."""
    cmd = [sys.executable, "-m", "hil.cli", "experiment", spec.experiment, "--runs", str(spec.runs),
           "--out", str(spec.out_dir), "--workers", "1", "--no-report", "--quiet", *_set_args(spec.settings)]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=dict(os.environ))
    except (OSError, subprocess.TimeoutExpired) as e:
        return str(e)
    return None if r.returncode == 0 else (r.stderr.strip().splitlines() or [f"exit {r.returncode}"])[-1]


def _fallback_rows(spec) -> dict[tuple[str, int], dict]:
    from .experiments.report import DEFAULT_HASH
    from .experiments.runner import iter_rows
    from .experiments.spec import variant_hash
    vh = variant_hash(spec.settings) if spec.settings else DEFAULT_HASH
    return {(r["condition"], int(r["run"])): r for r in iter_rows(spec.out_dir, spec.experiment, vh)}


def _spread(xs: list[float]) -> str:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    if not xs:
        return "–"
    q1, med, q3 = np.percentile(xs, [25, 50, 75])
    return f"{med:.0f} s (IQR {q1:.0f}-{q3:.0f}, range {min(xs):.0f}-{max(xs):.0f}, n = {len(xs)})"


def _med_worst(xs, scale=1.0, unit="", nd=1) -> str:
    xs = [x * scale for x in xs if x is not None and math.isfinite(x)]
    if not xs:
        return "–"
    return f"median {np.median(xs):.{nd}f}{unit}, worst {max(xs):.{nd}f}{unit}"


def campaign_summary(rows: list[dict], fallback: dict) -> dict:
    """The figures of a campaign: delivered counts, transport times, reset errors."""
    resets = [r.get("reset") or {} for r in rows]
    pairs = [fallback.get((r["condition"], int(r["run"]))) for r in rows]
    swarm = [x for x in resets if x.get("object_returned_by_swarm") is not None]
    return {
        "runs": len(rows), "delivered": sum(bool(r["delivered"]) for r in rows),
        "fallback_runs": sum(p is not None for p in pairs),
        "fallback_delivered": sum(bool(p and p["delivered"]) for p in pairs),
        "transport_s": [r["transport_time_s"] for r in rows if r["delivered"]],
        "fallback_transport_s": [p["transport_time_s"] for p in pairs if p and p["delivered"]],
        "reset_robots_m": [x.get("robots_max_error_m") for x in resets],
        "reset_heading_deg": [x.get("robots_max_heading_error_deg") for x in resets],
        "reset_object_m": [x.get("object_error_m") for x in resets],
        "reset_object_yaw_deg": [x.get("object_yaw_error_deg") for x in resets],
        "reset_s": [x.get("duration_s") for x in resets],
        "swarm_returns": len(swarm), "swarm_returns_in_tolerance": sum(bool(x["object_returned_by_swarm"])
                                                                        for x in swarm),
    }


def _fmt(x, nd=0, scale=1.0):
    return "–" if x is None or not math.isfinite(x) else f"{x * scale:.{nd}f}"


def campaign_markdown(spec, rows: list[dict], fallback: dict) -> str:
    s = campaign_summary(rows, fallback)
    md = [f"## Hardware campaign: {spec.experiment}, run by run beside the fallback", "",
          f"{s['runs']} hardware runs (reset by {spec.reset_by}), each from the seeded start poses of the fallback "
          "run with the same seed.", "",
          f"* delivered: hardware {s['delivered']}/{s['runs']}, fallback {s['fallback_delivered']}/{s['fallback_runs']}",
          f"* transport time: hardware {_spread(s['transport_s'])}; fallback {_spread(s['fallback_transport_s'])}",
          f"* reset, robots: position {_med_worst(s['reset_robots_m'], 100, ' cm')}, heading "
          f"{_med_worst(s['reset_heading_deg'], 1, ' deg')}",
          f"* reset, object: {_med_worst(s['reset_object_m'], 100, ' cm')} (yaw, no tolerance: "
          f"{_med_worst(s['reset_object_yaw_deg'], 1, ' deg')})",
          f"* reset duration: {_med_worst(s['reset_s'], 1, ' s', 0)}",
          f"* swarm returns of the object within tolerance: {s['swarm_returns_in_tolerance']}/{s['swarm_returns']}",
          "",
          "| run | seed | hardware | fallback | reset: robots cm / deg | object cm / deg | reset s | by |",
          "|---:|---:|---|---|---|---|---:|---|"]
    for r in rows:
        fb = fallback.get((r["condition"], int(r["run"])))
        x = r.get("reset") or {}

        def res(row):
            if row is None:
                return "–"
            return f"{row['transport_time_s']:.0f} s" if row["delivered"] else f"no ({row['ended_by']})"
        md.append(f"| {r['campaign_run'] + 1} | {r['seed']} | {res(r)} | {res(fb)} | "
                  f"{_fmt(x.get('robots_max_error_m'), 1, 100)} / {_fmt(x.get('robots_max_heading_error_deg'), 1)} | "
                  f"{_fmt(x.get('object_error_m'), 1, 100)} / {_fmt(x.get('object_yaw_error_deg'), 0)} | "
                  f"{_fmt(x.get('duration_s'))} | {x.get('by', '–')} |")
    return "\n".join(md) + "\n"


def write_campaign_report(spec, rows: list[dict]) -> Path:
    """report.md (hil.experiments.report, with the hardware-vs-default paired
    comparison) plus the campaign section; also campaign.md on its own."""
    from .experiments.report import write_report
    from .experiments.runner import ResultStore
    store = ResultStore(spec.out_dir)
    store.add_comparison(spec.experiment, spec.settings, spec.hardware_settings())
    path = write_report(spec.out_dir)
    section = campaign_markdown(spec, rows, _fallback_rows(spec))
    (Path(spec.out_dir) / CAMPAIGN_MD).write_text(section)
    with open(path, "a") as f:
        f.write("\n" + section)
    return path
