"""Transport times of fixed seeds, for a paired before/after comparison of a
controller change: real-robot and scalability-10, TrialOptions(seed=0..9),
fallback plant, direct path.  Writes one JSON file; ``--compare A B`` prints
the paired table of two such files.

    python bench/paired_seeds.py --out before.json [--set controller.key=value ...]
    python bench/paired_seeds.py --compare before.json after.json
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

SCENARIOS = ("real-robot", "scalability-10")


def run(out: Path, seeds: range, controller: dict) -> None:
    from hil.fallback import run_fallback_trial
    from hil.scenarios import get_scenario
    from hil.trial import TrialOptions
    rows = []
    for name in SCENARIOS:
        scn = get_scenario(name)
        if controller:
            scn = dataclasses.replace(scn, params=scn.params.with_(**controller))
        for seed in seeds:
            t0 = time.perf_counter()
            r = run_fallback_trial(scn, TrialOptions(seed=seed))
            rows.append({"scenario": name, "seed": seed, "delivered": r.delivered,
                         "transport_time_s": r.transport_time_s, "sim_time_s": r.sim_time_s,
                         "wall_s": round(time.perf_counter() - t0, 2)})
            print(json.dumps(rows[-1]), flush=True)
    out.write_text(json.dumps(rows, indent=1) + "\n")


def compare(a: Path, b: Path) -> None:
    A = {(r["scenario"], r["seed"]): r for r in json.loads(a.read_text())}
    B = {(r["scenario"], r["seed"]): r for r in json.loads(b.read_text())}
    for name in SCENARIOS:
        keys = sorted(k for k in A if k[0] == name and k in B)
        print(f"\n{name}: seed | {a.stem} | {b.stem} | difference (s)")
        diffs = []
        for k in keys:
            ta, tb = A[k]["transport_time_s"], B[k]["transport_time_s"]
            d = (tb - ta) if ta is not None and tb is not None else None
            if d is not None:
                diffs.append(d)
            fmt = lambda x: "-" if x is None else f"{x:.1f}"   # noqa: E731
            print(f"  {k[1]} | {fmt(ta)} | {fmt(tb)} | {fmt(d)}")
        da = sum(A[k]["delivered"] for k in keys)
        db = sum(B[k]["delivered"] for k in keys)
        ta = [A[k]["transport_time_s"] for k in keys if A[k]["delivered"]]
        tb = [B[k]["transport_time_s"] for k in keys if B[k]["delivered"]]
        print(f"  delivered {da}/{len(keys)} -> {db}/{len(keys)}; mean transport "
              f"{np.mean(ta) if ta else float('nan'):.1f} -> {np.mean(tb) if tb else float('nan'):.1f} s; "
              f"paired difference mean {np.mean(diffs) if diffs else float('nan'):+.1f} s"
              f"{ci(diffs)}, median {np.median(diffs) if diffs else float('nan'):+.1f} s over {len(diffs)} pairs")


def ci(diffs) -> str:
    """' +- half-width (95 % t interval)' of the mean paired difference."""
    if len(diffs) < 2:
        return ""
    from scipy import stats
    half = stats.t.ppf(0.975, len(diffs) - 1) * np.std(diffs, ddof=1) / np.sqrt(len(diffs))
    return f" +- {half:.1f} (95 % t interval)"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="controller parameter, e.g. circling_test=current")
    ap.add_argument("--compare", nargs=2, type=Path)
    a = ap.parse_args()
    if a.compare:
        compare(*a.compare)
        return 0
    if a.out is None:
        print("paired_seeds: --out or --compare is required", file=sys.stderr)
        return 2
    controller = {}
    for kv in a.set:
        k, _, v = kv.partition("=")
        controller[k.removeprefix("controller.")] = json.loads(v) if v[:1] in "0123456789-[{tf" else v
    run(a.out, range(a.seeds), controller)
    return 0


if __name__ == "__main__":
    sys.exit(main())
