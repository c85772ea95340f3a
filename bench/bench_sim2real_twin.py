"""Sim-to-real on the lab twin: can ``hil sim2real --fit`` find plant constants the twin hides?

1. The twin (``python -m sim_fallback.lab_sim``) runs the plant with hidden constants
   (traction 1.1 N and robot-object friction 0.5; defaults 1.5 / 0.3) and an object whose
   ground friction is 0.35 (default 0.5).  The lab file it writes has the object's friction
   (a lab measures it, e.g. with a spring scale) and nothing of the hidden two.
2. ``hil serve --config lab.yaml`` runs hardware trials on it (udp-json poses, virtual
   e-pucks on ptys, wall clock at 10 Hz), recorded as every hardware trial is.
3. ``hil sim2real TRIALS --config lab.yaml --fit [--fix object_friction=0.35]`` fits the
   plant to the recordings and writes the lab file's ``plant:`` section.
4. New seeds: hardware trials on the twin against fallback runs (fitted constants, and
   the defaults) from the same start, same seeds.

Prints each fitted constant with its error; exits 1 when a fitted constant is more than
10 % off or the fitted fallback's mean transport time is more than 10 % off the twin's.

    python bench/bench_sim2real_twin.py [--record-seeds 0 1] [--new-seeds 10 11 12]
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


def run_trials(url: str, seeds, max_time_s: float) -> list[dict]:
    out = []
    with httpx.Client(base_url=url, timeout=10) as c:
        for seed in seeds:
            r = c.post("/trials", json={"mode": "hardware", "seed": seed, "start": True,
                                        "max_time_s": max_time_s})
            r.raise_for_status()
            tid = r.json()["id"]
            deadline = time.monotonic() + max_time_s + 60
            while time.monotonic() < deadline:
                st = c.get(f"/trials/{tid}").json()
                if st["state"] not in ("created", "starting", "running"):
                    break
                time.sleep(1.0)
            summ = st.get("summary") or {}
            print(f"  twin trial seed {seed}: {st['state']}, transport {summ.get('transport_time_s')} s",
                  flush=True)
            out.append({"id": tid, "seed": seed, "state": st["state"],
                        "transport_time_s": summ.get("transport_time_s")})
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--record-seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--new-seeds", type=int, nargs="+", default=[10, 11, 12])
    ap.add_argument("--max-time", type=float, default=300.0)
    ap.add_argument("--max-evals", type=int, default=80)
    args = ap.parse_args()

    from sim_fallback.lab_sim import default_world
    from hil.lab_config import load_lab_config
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
        print(f"work folder {work}; recording {len(args.record_seeds)} hardware trials on the twin", flush=True)
        t0 = time.monotonic()
        recorded = run_trials(url, args.record_seeds, args.max_time)
        dirs = [str(work / "data" / "trials" / str(r["id"])) for r in recorded]
        print(f"  recorded in {time.monotonic() - t0:.0f} s", flush=True)
        cmd = [sys.executable, "-m", "hil.cli", "sim2real", *dirs, "--config", str(lab), "--fit", "--quiet",
               "--max-evals", str(args.max_evals), "--out", str(work / "report"), "--seeds", "3"]
        t0 = time.monotonic()
        r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
        print(r.stdout.strip(), r.stderr.strip()[-2000:], f"(fit {time.monotonic() - t0:.0f} s)", flush=True)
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
        rec = load_recording(dirs[0], body_map)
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
        print(f"report: {work / 'report' / 'report.md'}")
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
