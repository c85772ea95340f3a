"""Bench: the real-robot experiment as an unattended hardware campaign on the
lab twin (5 e-pucks, the realistic radio, a reset before every run by the
swarm; the twin's scripted operator puts the object back only when the swarm
gives up and the robots have stood still 20 s), for each pose source
(udp-json, natnet), through the real command:

    python -m sim_fallback.lab_sim --robots 5 --pose-source S --radio realistic --realtime --operator-delay 20 --write-lab lab.yaml
    hil experiment real-robot --hardware --config lab.yaml --runs N --out DIR

It prints per pose source: delivered (hardware and the same seeds' fallback
runs), transport time median and spread, reset error and duration per run
(median and worst), how many swarm returns of the object reached their
tolerance, the wall time and the load average it ran at.

Goals (exit 1 when one is missed): the campaign finishes unattended (exit 0:
no pause), every run recorded once, every reset within its tolerances
(robots 3 cm / 10 deg, object 5 cm), and the hardware runs
deliver at least 70 % as often as the same seeds' fallback runs.

    python bench/bench_campaign.py                 # 10 runs, udp-json and natnet one after the other
    python bench/bench_campaign.py --parallel      # both twins at once (2 cores: slower each)
    python bench/bench_campaign.py --quick         # 2 runs, 200 s trials, udp-json only
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(ROOT))


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_twin(folder: Path, pose_source: str) -> tuple[subprocess.Popen, Path]:
    lab = folder / "lab.yaml"
    args = [sys.executable, "-m", "sim_fallback.lab_sim", "--robots", "5", "--pose-source", pose_source,
            "--radio", "realistic", "--realtime", "--operator-delay", "20", "--write-lab", str(lab)]
    if pose_source == "udp-json":
        args += ["--pose-port", str(free_udp_port())]
    proc = subprocess.Popen(args, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if not proc.stdout.readline():
        proc.kill()
        raise RuntimeError("the twin did not start: " + proc.stderr.read()[-2000:])
    return proc, lab


def stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()


def _q(xs):
    xs = [x for x in xs if x is not None]
    if not xs:
        return None
    return {"median": round(float(np.median(xs)), 3), "q1": round(float(np.percentile(xs, 25)), 3),
            "q3": round(float(np.percentile(xs, 75)), 3), "min": round(min(xs), 3), "max": round(max(xs), 3),
            "n": len(xs)}


def figures(out: Path) -> dict:
    rows = [json.loads(ln) for ln in (out / "runs.jsonl").read_text().splitlines() if ln.strip()]
    hw = [r for r in rows if r.get("mode") == "hardware"]
    fb = {(r["condition"], r["run"]): r for r in rows if r.get("mode") != "hardware"}
    pairs = [fb.get((r["condition"], r["run"])) for r in hw]
    rs = [r["reset"] for r in hw]
    swarm = [x for x in rs if x.get("object_returned_by_swarm") is not None]
    return {
        "runs": len(hw), "distinct_runs": len({r["campaign_run"] for r in hw}),
        "delivered": sum(r["delivered"] for r in hw),
        "fallback_delivered": sum(bool(p and p["delivered"]) for p in pairs),
        "transport_s": _q([r["transport_time_s"] for r in hw if r["delivered"]]),
        "fallback_transport_s": _q([p["transport_time_s"] for p in pairs if p and p["delivered"]]),
        "reset_robots_cm": _q([x["robots_max_error_m"] * 100 for x in rs]),
        "reset_heading_deg": _q([x["robots_max_heading_error_deg"] for x in rs]),
        "reset_object_cm": _q([x["object_error_m"] * 100 for x in rs]),
        "reset_object_yaw_deg": _q([x["object_yaw_error_deg"] for x in rs]),
        "reset_s": _q([x["duration_s"] for x in rs]),
        "start_pose_shift_cm": _q([(x.get("start_pose_shift_m") or 0) * 100 for x in rs]),
        "swarm_returns": len(swarm),
        "operator_after_swarm": sum(1 for x in rs if x.get("operator_after_swarm_s") is not None),
        "swarm_returns_in_tolerance": sum(bool(x["object_returned_by_swarm"]) for x in swarm),
        "swarm_passes": _q([len(x["swarm_passes"]) for x in swarm if "swarm_passes" in x]),
        "per_run": [{"run": r["campaign_run"] + 1, "seed": r["seed"], "delivered": r["delivered"],
                     "transport_s": r["transport_time_s"],
                     "fallback": (p["transport_time_s"] if p and p["delivered"] else None),
                     "reset_s": r["reset"]["duration_s"], "robots_cm": round(r["reset"]["robots_max_error_m"] * 100, 2),
                     "heading_deg": r["reset"]["robots_max_heading_error_deg"],
                     "object_cm": round(r["reset"]["object_error_m"] * 100, 2),
                     "object_yaw_deg": r["reset"]["object_yaw_error_deg"],
                     "swarm_in_tolerance": r["reset"].get("object_returned_by_swarm"),
                     "operator_after_swarm_s": r["reset"].get("operator_after_swarm_s")} for r, p in zip(hw, pairs)],
    }


def one(pose_source: str, runs: int, folder: Path, extra: list[str], results: dict) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    load0 = os.getloadavg()
    t0 = time.monotonic()
    twin, lab = start_twin(folder, pose_source)
    loads, done = [], threading.Event()

    def sample_load():
        while not done.wait(30.0):
            loads.append(os.getloadavg()[0])
    threading.Thread(target=sample_load, daemon=True).start()
    out = folder / "out"
    try:
        with open(folder / "campaign.log", "w") as log:
            r = subprocess.run([sys.executable, "-m", "hil.cli", "experiment", "real-robot", "--hardware",
                                "--config", str(lab), "--runs", str(runs), "--out", str(out), *extra],
                               cwd=ROOT, env=ENV, stdout=log, stderr=subprocess.STDOUT)
    finally:
        done.set()
        stop(twin)
    res = {"pose_source": pose_source, "exit": r.returncode, "wall_s": round(time.monotonic() - t0, 1),
           "load_before": [round(x, 2) for x in load0], "load_after": [round(x, 2) for x in os.getloadavg()],
           "load_1min_during": ({"min": round(min(loads), 2), "median": round(float(np.median(loads)), 2),
                                 "max": round(max(loads), 2)} if loads else None),
           "ended_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
           "folder": str(folder)}
    if (out / "runs.jsonl").exists():
        res.update(figures(out))
    results[pose_source] = res


def goals(res: dict, runs: int) -> list[str]:
    missed = []
    if res["exit"] != 0:
        missed.append(f"{res['pose_source']}: the campaign did not finish unattended (exit {res['exit']}; "
                      f"see {res['folder']}/campaign.log)")
    if res.get("runs") != runs or res.get("distinct_runs") != runs:
        missed.append(f"{res['pose_source']}: {res.get('runs')} runs recorded ({res.get('distinct_runs')} distinct), "
                      f"not {runs}")
    for k, lim in (("reset_robots_cm", 3.0), ("reset_heading_deg", 10.0), ("reset_object_cm", 5.0)):
        q = res.get(k)
        if q and q["max"] > lim:
            missed.append(f"{res['pose_source']}: reset {k} worst {q['max']} > {lim}")
    fbd = res.get("fallback_delivered") or 0
    if fbd and res.get("delivered", 0) < 0.7 * fbd:
        missed.append(f"{res['pose_source']}: delivered {res.get('delivered')} < 70 % of the fallback's {fbd}")
    return missed


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--pose-source", dest="sources", action="append", choices=["udp-json", "natnet"])
    p.add_argument("--quick", action="store_true", help="2 runs, 200 s trials, udp-json only")
    p.add_argument("--parallel", action="store_true", help="the pose sources' campaigns at the same time")
    p.add_argument("--out", default=None, help="folder for the twins' labs and results (default: a temp folder)")
    p.add_argument("--set", dest="settings", nargs="+", default=[], metavar="KEY=VALUE")
    args = p.parse_args(argv)
    if not 1 <= args.runs <= 1000:
        p.error("--runs must be in [1, 1000]")
    runs = 2 if args.quick else args.runs
    sources = args.sources or (["udp-json"] if args.quick else ["udp-json", "natnet"])
    settings = args.settings + (["max_time_s=200"] if args.quick else [])
    extra = ["--set", *settings] if settings else []
    base = Path(args.out or tempfile.mkdtemp(prefix="bench-campaign-"))
    results: dict = {}
    threads = [threading.Thread(target=one, args=(s, runs, base / s, extra, results)) for s in sources]
    for t in threads:
        t.start()
        if not args.parallel:
            t.join()
    for t in threads:
        t.join()
    missed = []
    for s in sources:
        print(json.dumps(results[s], indent=1))
        missed += goals(results[s], runs)
    for m in missed:
        print("GOAL MISSED:", m)
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
