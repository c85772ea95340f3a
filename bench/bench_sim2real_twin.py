"""Sim-to-real on the lab twin: can ``hil sim2real --fit`` find plant constants the twin hides?

1. The twin (``python -m sim_fallback.lab_sim``) runs the plant with hidden constants
   (traction 1.1 N, robot-object friction 0.5, object ground friction 0.35; defaults
   1.5 / 0.3 / 0.5).  The lab file is then given the default object friction (0.5), so
   all three are unknown to the fit and it starts from the defaults.
2. ``hil serve --config lab.yaml`` runs hardware trials on it (udp-json poses at 50 Hz,
   virtual e-pucks on ptys with the realistic Bluetooth radio, wall clock at 10 Hz),
   recorded as every hardware trial is.  The recording protocol: trials with all five
   robots and trials with three (``--record-robots``): three robots accelerate the
   object slowly enough for its acceleration to separate traction from ground friction.
3. ``hil sim2real TRIALS --config lab.yaml --fit --params (all three) --sensitivity``
   fits the plant (and the command latency) to the recordings and writes the lab
   file's ``plant:`` section.
4. New seeds: hardware trials (five robots) on the twin against fallback runs (fitted
   constants, and the defaults) from the same start, same seeds.

Prints each fitted constant with its error and the load average; exits 1 when a fitted
constant is more than 10 % off or the fitted fallback's mean transport time is more than
10 % off the twin's.

    python bench/bench_sim2real_twin.py [--record-seeds 0 1 2 3 4 5] [--record-robots 5 3 3 5 3 3]
                                        [--new-seeds 10 11 12]
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
HIDDEN = {"traction_force_n": 1.1, "object_friction": 0.35, "robot_object_friction": 0.5}


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def load() -> str:
    return "load average " + ", ".join(f"{v:.2f}" for v in os.getloadavg())


def centre_robots(world: dict, k: int) -> list[str]:
    """The k robots of the twin's column nearest its middle (they reach the object's face)."""
    rs = sorted(enumerate(world["robots"]), key=lambda ir: (abs(ir[1]["pose"][1]), ir[0]))
    return [r["name"] for _, r in sorted(rs[:k])]


def run_trials(url: str, seeds, max_time_s: float, robot_names=None) -> list[dict]:
    out = []
    robot_names = robot_names or [None] * len(seeds)
    with httpx.Client(base_url=url, timeout=10) as c:
        for seed, names in zip(seeds, robot_names):
            req = {"mode": "hardware", "seed": seed, "start": True, "max_time_s": max_time_s}
            if names:
                req["robot_names"] = names
            r = c.post("/trials", json=req)
            r.raise_for_status()
            tid = r.json()["id"]
            deadline = time.monotonic() + max_time_s + 60
            while time.monotonic() < deadline:
                st = c.get(f"/trials/{tid}").json()
                if st["state"] not in ("created", "starting", "running"):
                    break
                time.sleep(1.0)
            summ = st.get("summary") or {}
            print(f"  twin trial seed {seed} ({len(names) if names else 'all'} robots): {st['state']}, "
                  f"transport {summ.get('transport_time_s')} s, profile {summ.get('controller_profile')} "
                  f"at {summ.get('control_rate_hz')} Hz", flush=True)
            out.append({"id": tid, "seed": seed, "state": st["state"],
                        "transport_time_s": summ.get("transport_time_s")})
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--record-seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5])
    ap.add_argument("--record-robots", type=int, nargs="+", default=[5, 3, 3, 5, 3, 3],
                    help="robots per recorded trial (cycled over the seeds)")
    ap.add_argument("--new-seeds", type=int, nargs="+", default=[10, 11, 12])
    ap.add_argument("--max-time", type=float, default=300.0)
    ap.add_argument("--max-evals", type=int, default=120)
    ap.add_argument("--max-ticks", type=int, default=250, help="contact ticks per recording in the fit")
    ap.add_argument("--recordings", type=Path, default=None,
                    help="reuse the recorded trials of an earlier run (its data folder) instead of "
                         "recording new ones (the twin still runs the new seeds)")
    ap.add_argument("--params", default="traction_force_n,object_friction,robot_object_friction")
    ap.add_argument("--latency", default="auto")
    ap.add_argument("--lab-object-friction", type=float, default=0.5,
                    help="the object friction the lab file claims (the fit's start; the twin's is 0.35)")
    args = ap.parse_args()

    from sim_fallback.lab_sim import default_world
    from hil.lab_config import load_lab_config, save_lab_config, updated
    from hil.sim2real import closed_loop_runs, load_recording
    from hil.sim2real_cli import _lab
    from hil.fallback import with_constants
    from sim_fallback.plant import PlantSettings

    work = Path(tempfile.mkdtemp(prefix="sim2real-twin-"))
    world = default_world(5, free_port(socket.SOCK_DGRAM))
    world["object"]["friction"] = HIDDEN["object_friction"]
    world["plant"] = {"traction_force_n": HIDDEN["traction_force_n"],
                      "robot_object_friction": HIDDEN["robot_object_friction"]}
    (work / "world.yaml").write_text(yaml.safe_dump(world))
    lab = work / "lab.yaml"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    twin = subprocess.Popen([sys.executable, "-m", "sim_fallback.lab_sim", str(work / "world.yaml"),
                             "--write-lab", str(lab)], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    twin.stdout.readline()
    # the lab has not measured its object's friction: the file says the default
    cfg = load_lab_config(lab)
    objs = [o.model_dump() for o in cfg.objects]
    objs[0]["friction"] = args.lab_object_friction
    save_lab_config(updated(cfg, objects=objs), lab)
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    server = subprocess.Popen([sys.executable, "-m", "hil.cli", "serve", "--config", str(lab), "--data",
                               str(work / "data"), "--port", str(port)], cwd=ROOT, env=env,
                              stdout=open(work / "server.log", "wb"), stderr=subprocess.STDOUT)
    rc = 0
    try:
        for _ in range(300):
            try:
                if httpx.get(url + "/api", timeout=0.5).status_code == 200:
                    break
            except httpx.HTTPError:
                if server.poll() is not None:
                    break
                time.sleep(0.1)
        else:
            server.poll()
        if server.returncode is not None:
            print("hil serve did not start:\n" + (work / "server.log").read_text()[-2000:], file=sys.stderr)
            return 1
        print(f"work folder {work}; {load()}", flush=True)
        t0 = time.monotonic()
        if args.recordings is not None:
            dirs = sorted((str(d) for d in (args.recordings / "trials").iterdir() if (d / "poses.csv").is_file()),
                          key=lambda d: int(Path(d).name))
            counts = [json.loads((Path(d) / "summary.json").read_text())["robots"] for d in dirs]
            print(f"  reusing {len(dirs)} recorded trials of {args.recordings} (robots {counts})", flush=True)
        else:
            counts = [args.record_robots[i % len(args.record_robots)] for i in range(len(args.record_seeds))]
            recorded = run_trials(url, args.record_seeds, args.max_time,
                                  [centre_robots(world, k) for k in counts])
            dirs = [str(work / "data" / "trials" / str(r["id"])) for r in recorded]
        # the report (and the new seeds' fallback runs) start from a five-robot recording
        first_full = next((d for d, k in zip(dirs, counts) if k == len(world["robots"])), dirs[0])
        dirs = [first_full] + [d for d in dirs if d != first_full]
        print(f"  recorded in {time.monotonic() - t0:.0f} s", flush=True)
        cmd = [sys.executable, "-m", "hil.cli", "sim2real", *dirs, "--config", str(lab), "--fit", "--quiet",
               "--params", args.params, "--latency", args.latency, "--sensitivity",
               "--max-evals", str(args.max_evals), "--max-ticks", str(args.max_ticks),
               "--out", str(work / "report"), "--seeds", "3"]
        t0 = time.monotonic()
        r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
        print(r.stdout.strip(), r.stderr.strip()[-2000:], f"(fit {time.monotonic() - t0:.0f} s; {load()})",
              flush=True)
        if r.returncode:
            return 1
        fitted = load_lab_config(lab).plant.constants()
        for k, truth in HIDDEN.items():
            err = (fitted[k] - truth) / truth
            print(f"  {k}: fitted {fitted[k]:.4g}, hidden {truth:.4g}, error {100 * err:+.1f} %")
            if abs(err) > 0.10:
                rc = 1
        print(f"new seeds {args.new_seeds}: hardware trials on the twin", flush=True)
        twin_new = run_trials(url, args.new_seeds, args.max_time)
        _, scn, body_map, _ = _lab(lab, None)
        rec = load_recording(first_full, body_map)
        s_fit, st_fit = with_constants(scn, PlantSettings(), fitted)
        fb_fit = closed_loop_runs(rec, s_fit, st_fit, args.new_seeds, max_time_s=args.max_time)
        fb_def = closed_loop_runs(rec, scn, PlantSettings(), args.new_seeds, max_time_s=args.max_time)

        def mean(xs):
            v = [x for x in xs if x is not None]
            return (float(np.mean(v)) if v else None), len(v)
        m_twin, n_twin = mean([t["transport_time_s"] for t in twin_new])
        m_fit, n_fit = mean([s.transport_time_s for s in fb_fit])
        m_def, n_def = mean([s.transport_time_s for s in fb_def])
        print(f"  transport time, mean of delivered: twin {m_twin} ({n_twin}/{len(twin_new)}), fallback fitted "
              f"{m_fit} ({n_fit}), fallback default {m_def} ({n_def})")
        print("  per seed: twin " + json.dumps([t["transport_time_s"] for t in twin_new]) + ", fitted "
              + json.dumps([s.transport_time_s for s in fb_fit]) + ", default "
              + json.dumps([s.transport_time_s for s in fb_def]))
        if m_twin is None or m_fit is None or abs(m_fit - m_twin) > 0.10 * m_twin:
            rc = 1
        print(f"report: {work / 'report' / 'report.md'}; {load()}")
    finally:
        server.send_signal(signal.SIGINT)
        twin.send_signal(signal.SIGTERM)
        for p in (server, twin):
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
    return rc


if __name__ == "__main__":
    sys.exit(main())
