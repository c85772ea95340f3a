"""Transport time on the lab twin with and without robot calibration, through
the real commands, for each pose source (udp-json, natnet, camera), with the
twin's hidden miscalibration:

    python -m sim_fallback.lab_sim --robots N --pose-source KIND --miscalibrate SEED --write-lab lab.yaml
    hil calibrate arena --config lab.yaml --live      (camera only: from the twin's MJPEG stream)
    hil calibrate robots --config lab.yaml
    hil serve --config lab.yaml          (calibrated)
    hil serve --config lab_nocal.yaml    (the same file, the robots' calibration sections removed)
    POST /trials {"mode": "hardware", "start": true}, TRIALS per server, alternating
    calibrated / uncalibrated (both servers up; a trial opens the links and the
    pose source only while it runs), so a drift of the shared machine's speed
    hits both conditions alike; every trial starts with a twin reset.

Prints the hidden miscalibration, what calibration recovered, each trial
(result, transport time, final distance, load average, and for a trial that
did not deliver its pose / link events), then per condition: delivered
count, median, quartiles, min-max of the transport time, and a one-sided
permutation test (a trial that did not deliver counts as max_time).
Optionally writes everything as JSON (--json).

Exits 1 when a calibrated trial does not deliver, a trial "delivers" in
under 1 s (it started from a pose older than the reset), or the calibrated
median is not below the uncalibrated one.

    PYTHONPATH=. python bench/bench_lab_calibration.py [--pose-source udp-json|natnet|camera|all]
        [--robots 5] [--trials 5] [--seed 3] [--max-time 150] [--json out.json]
"""
from __future__ import annotations

import argparse
import collections
import json
import math
import os
import statistics
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

SOURCES = ("udp-json", "natnet", "camera")


def load() -> str:
    return "/".join(f"{v:.1f}" for v in os.getloadavg())


def quartiles(xs):
    if not xs:
        return None
    q = np.percentile(np.asarray(xs, float), [0, 25, 50, 75, 100])
    return [round(float(v), 1) for v in q]


def permutation_p(a, b, n=20000, seed=20261215) -> float:
    """One-sided: P(median(a) - median(b) <= observed) under exchangeability (a faster than b)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    obs = np.median(a) - np.median(b)
    pool = np.r_[a, b]
    rng = np.random.default_rng(seed)
    hits = 0
    for _ in range(n):
        rng.shuffle(pool)
        if np.median(pool[:len(a)]) - np.median(pool[len(a):]) <= obs + 1e-12:
            hits += 1
    return hits / n


def event_counts(c, tid) -> dict:
    """How many events of each kind (pose_stale, link_lost, held, ...) a trial had."""
    kinds = collections.Counter()
    for e in c.get(f"/trials/{tid}/events").json():
        head = e.get("text", "").split(":", 1)[0].strip()
        kinds[head if len(head) <= 24 else head[:24]] += 1
    return dict(kinds)


def run_source(kind: str, a) -> dict:
    from hil.lab_config import load_lab_config, save_lab_config, without_calibration
    from test_lab_end_to_end import hil, recovery_errors, start_twin, stop_twin
    from test_server_util import Server, wait_ended
    tmp = Path(tempfile.mkdtemp(prefix=f"bench-lab-{kind}-"))
    twin, lab, hello = start_twin(tmp, a.robots, a.seed, kind)
    res = {"pose_source": kind, "robots": a.robots, "seed": a.seed, "trials": [], "ok": False}
    try:
        if kind == "camera":
            r = hil("calibrate", "arena", "--config", str(lab), "--live", "--out", str(tmp / "floor.yaml"),
                    "--no-plot")
            print(r.stdout)
            if r.returncode != 0:
                print(r.stderr, file=sys.stderr)
                res["error"] = "calibrate arena failed"
                return res
        t0 = time.monotonic()
        r = hil("calibrate", "robots", "--config", str(lab), "--quiet", timeout=600)
        if r.returncode != 0:
            print(r.stderr, file=sys.stderr)
            res["error"] = "calibrate robots failed"
            return res
        print(r.stdout)
        res["calibrate_s"] = round(time.monotonic() - t0, 1)
        res["calibrate_load"] = load()
        print(f"[{kind}] hil calibrate robots: {res['calibrate_s']} s for {a.robots} robots "
              f"(load average {res['calibrate_load']})")
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        hidden = json.loads(opener.open(hello["reset_url"].replace("/reset", "/state"), timeout=5).read())["hidden"]
        res["hidden"] = hidden
        print(f"[{kind}] hidden miscalibration (heading offset, marker offset, wheel factors l / r):")
        for name, h in hidden.items():
            print(f"  {name}: {math.degrees(h['heading_offset_rad']):+6.2f} deg, "
                  f"({1000 * h['marker_offset_m'][0]:+5.1f}, {1000 * h['marker_offset_m'][1]:+5.1f}) mm, "
                  f"{h['wheel_factors'][0]:.4f} / {h['wheel_factors'][1]:.4f}")
        errs = recovery_errors(load_lab_config(lab), hidden)
        res["recovery_errors"] = errs
        print(f"[{kind}] recovered - hidden (heading deg, marker offset mm, worst wheel factor %):")
        for name, e in errs.items():
            print(f"  {name}: {e[0]:+.2f} deg, {e[1]:.2f} mm, {e[2]:.2f} %")
        nocal = tmp / "lab_nocal.yaml"
        save_lab_config(without_calibration(load_lab_config(lab)), nocal)
        with Server(tmp / "data-calibrated", extra=("--config", str(lab))) as s_cal, \
                Server(tmp / "data-uncalibrated", extra=("--config", str(nocal))) as s_nocal:
            clients = {"calibrated": s_cal.client(), "uncalibrated": s_nocal.client()}
            for k in range(a.trials):
                order = ("calibrated", "uncalibrated") if k % 2 == 0 else ("uncalibrated", "calibrated")
                for label in order:
                    c = clients[label]
                    t1 = time.monotonic()
                    tid = c.post("/trials", json={"mode": "hardware", "start": True,
                                                  "max_time_s": a.max_time}).json()["id"]
                    st = wait_ended(c, tid, a.max_time + 90)
                    s = st.get("summary") or {}
                    tr = {"condition": label, "n": k + 1, "state": st["state"], "ended_by": s.get("ended_by"),
                          "delivered": bool(s.get("delivered")), "transport_s": s.get("transport_time_s"),
                          "final_distance_m": s.get("final_distance_m"),
                          "wall_s": round(time.monotonic() - t1, 1), "load": load()}
                    if not tr["delivered"]:
                        tr["events"] = event_counts(c, tid)
                        tr["error"] = st.get("error")
                    res["trials"].append(tr)
                    t = tr["transport_s"]
                    fd = tr["final_distance_m"]
                    print(f"[{kind}] {label:12s} trial {k + 1}: {tr['ended_by']}, transport "
                          f"{'-' if t is None else f'{t:.1f}'} s, final distance "
                          f"{'-' if fd is None else f'{fd:.3f}'} m, wall {tr['wall_s']} s, load {tr['load']}"
                          + (f", events {tr['events']}, error {tr['error']}" if not tr["delivered"] else ""),
                          flush=True)
    finally:
        stop_twin(twin)
    summarise(res, a.max_time)
    return res


def summarise(res: dict, max_time: float) -> None:
    kind = res["pose_source"]
    print(f"\npose source {kind}: {'':4s} {'delivered':>9s} {'median s':>9s} {'q1-q3 s':>13s} "
          f"{'min-max s':>13s} {'mean s':>7s}")
    per = {}
    for label in ("calibrated", "uncalibrated"):
        ts = [t for t in res["trials"] if t["condition"] == label]
        ok = [t["transport_s"] for t in ts if t["delivered"] and t["transport_s"] is not None]
        q = quartiles(ok)
        per[label] = {"delivered": len(ok), "trials": len(ts), "quartiles": q,
                      "mean": round(statistics.mean(ok), 1) if ok else None,
                      "scores": [t["transport_s"] if t["delivered"] and t["transport_s"] is not None
                                 else max_time for t in ts]}
        if q:
            print(f"  {label:14s} {len(ok):>4d}/{len(ts):<4d} {q[2]:9.1f} {q[1]:6.1f}-{q[3]:<6.1f} "
                  f"{q[0]:6.1f}-{q[4]:<6.1f} {per[label]['mean']:7.1f}")
        else:
            print(f"  {label:14s} {len(ok):>4d}/{len(ts):<4d} {'-':>9s}")
    res["summary"] = per
    suspect = [t for t in res["trials"] if t["delivered"] and (t["transport_s"] or 0.0) < 1.0]
    if suspect:
        print(f"  {len(suspect)} trial(s) 'delivered' in under 1 s: started from a pose older than the reset")
    cal, unc = per["calibrated"], per["uncalibrated"]
    p = None
    if cal["scores"] and unc["scores"]:
        p = permutation_p(cal["scores"], unc["scores"])
        print(f"  calibrated median - uncalibrated median: "
              f"{np.median(cal['scores']) - np.median(unc['scores']):+.1f} s (misses as {max_time:.0f} s); "
              f"one-sided permutation p = {p:.3f}")
    res["p_value"] = p
    res["ok"] = bool(cal["trials"] and cal["delivered"] == cal["trials"] and not suspect
                     and np.median(cal["scores"]) < np.median(unc["scores"]))
    print(f"  goal (every calibrated trial delivers, none in < 1 s, calibrated median below uncalibrated): "
          f"{'met' if res['ok'] else 'MISSED'}")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--robots", type=int, default=5)
    ap.add_argument("--trials", type=int, default=5, help="trials per condition (>= 1)")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--max-time", type=float, default=150.0)
    ap.add_argument("--pose-source", choices=[*SOURCES, "all"], default="udp-json")
    ap.add_argument("--json", help="write the figures here")
    a = ap.parse_args()
    if a.trials < 1 or a.robots < 1:
        print("bench_lab_calibration: --trials and --robots must be >= 1", file=sys.stderr)
        return 2
    kinds = SOURCES if a.pose_source == "all" else (a.pose_source,)
    out = [run_source(k, a) for k in kinds]
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1, default=str))
    print("\nall:", ", ".join(f"{r['pose_source']} {'met' if r['ok'] else 'MISSED'}" for r in out))
    return 0 if all(r["ok"] for r in out) else 1


if __name__ == "__main__":
    sys.exit(main())
