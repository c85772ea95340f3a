"""Transport time on the lab twin with and without robot calibration, through
the real commands (pose source udp-json, natnet or camera; hidden miscalibration):

    python -m sim_fallback.lab_sim --robots N --pose-source KIND --miscalibrate SEED --write-lab lab.yaml
    hil calibrate arena --config lab.yaml --live      (camera only: from the twin's MJPEG stream)
    hil calibrate robots --config lab.yaml
    hil serve --config lab.yaml            -> POST /trials {"mode": "hardware", "start": true} x TRIALS
    hil serve --config lab_nocal.yaml      (the same file, calibration sections removed) x TRIALS

Prints the figures; exits 1 when a calibrated trial does not deliver or the
calibrated mean transport time is not below the uncalibrated one.

    PYTHONPATH=. python bench/bench_lab_calibration.py [--pose-source natnet] [--robots 5] [--trials 2] [--seed 3]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--robots", type=int, default=5)
    ap.add_argument("--trials", type=int, default=2)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--max-time", type=float, default=150.0)
    ap.add_argument("--pose-source", choices=["udp-json", "natnet", "camera"], default="udp-json")
    a = ap.parse_args()
    from hil.lab_config import load_lab_config, save_lab_config, without_calibration
    import json
    import urllib.request
    from test_lab_end_to_end import hil, recovery_errors, start_twin, stop_twin
    from test_server_util import Server, wait_ended
    tmp = Path(tempfile.mkdtemp(prefix="bench-lab-"))
    twin, lab, hello = start_twin(tmp, a.robots, a.seed, a.pose_source)
    out = {}
    try:
        if a.pose_source == "camera":
            r = hil("calibrate", "arena", "--config", str(lab), "--live", "--out", str(tmp / "floor.yaml"),
                    "--no-plot")
            print(r.stdout)
            if r.returncode != 0:
                print(r.stderr, file=sys.stderr)
                return 1
        t0 = time.monotonic()
        r = hil("calibrate", "robots", "--config", str(lab), "--quiet", timeout=600)
        if r.returncode != 0:
            print(r.stderr, file=sys.stderr)
            return 1
        print(r.stdout)
        print(f"hil calibrate robots: {time.monotonic() - t0:.1f} s for {a.robots} robots")
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        hidden = json.loads(opener.open(hello["reset_url"].replace("/reset", "/state"), timeout=5).read())["hidden"]
        print("hidden (heading deg, marker offset mm, wheel factors):")
        import math
        for name, h in hidden.items():
            print(f"  {name}: {math.degrees(h['heading_offset_rad']):+.2f} deg, "
                  f"({1000 * h['marker_offset_m'][0]:+.1f}, {1000 * h['marker_offset_m'][1]:+.1f}) mm, "
                  f"{h['wheel_factors'][0]:.4f} / {h['wheel_factors'][1]:.4f}")
        print("recovered - hidden (heading deg, marker offset mm, worst wheel factor %):")
        for name, e in recovery_errors(load_lab_config(lab), hidden).items():
            print(f"  {name}: {e[0]:+.2f} deg, {e[1]:.2f} mm, {e[2]:.2f} %")
        nocal = tmp / "lab_nocal.yaml"
        save_lab_config(without_calibration(load_lab_config(lab)), nocal)
        for label, path in (("calibrated", lab), ("uncalibrated", nocal)):
            times = []
            with Server(tmp / f"data-{label}", extra=("--config", str(path))) as srv:
                c = srv.client()
                for k in range(a.trials):
                    tid = c.post("/trials", json={"mode": "hardware", "start": True,
                                                  "max_time_s": a.max_time}).json()["id"]
                    s = wait_ended(c, tid, a.max_time + 60)["summary"]
                    times.append(s["transport_time_s"])
                    print(f"{label:12s} trial {k + 1}: {s['ended_by']}, transport "
                          f"{s['transport_time_s'] if s['transport_time_s'] is None else round(s['transport_time_s'], 1)} s, "
                          f"final distance {s['final_distance_m']:.3f} m", flush=True)
            out[label] = times
    finally:
        stop_twin(twin)
    print(f"\npose source {a.pose_source}\n{'':14s} {'delivered':>9s} {'mean transport s':>17s}")
    means = {}
    for label, times in out.items():
        ok = [t for t in times if t is not None]
        means[label] = statistics.mean(ok) if ok else float("inf")
        print(f"{label:14s} {len(ok):>4d}/{len(times):<4d} {means[label]:17.1f}")
    # a trial "delivered" within 1 s started at the goal (a stale pose after the reset): not a delivery
    suspect = [t for ts in out.values() for t in ts if t is not None and t < 1.0]
    if suspect:
        print(f"{len(suspect)} trial(s) delivered in under 1 s: the trial saw the object at the goal at its start")
    good = (all(t is not None for t in out["calibrated"]) and not suspect
            and means["calibrated"] < means["uncalibrated"])
    print("goal (calibrated trials deliver, faster than uncalibrated):", "met" if good else "MISSED")
    return 0 if good else 1


if __name__ == "__main__":
    sys.exit(main())
