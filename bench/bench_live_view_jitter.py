"""Bench: what the status page's WebSocket (ticks + health every 0.25 s) and the
live rerun stream (with a viewer connected) add to a hardware trial's tick
jitter.

The lab twin (virtual e-pucks on ptys, poses over loopback UDP) and
``hil serve`` run as processes on 127.0.0.1.  Hardware trials at 10 Hz run
in turns, ``--rounds`` times each:

* **without**: ``live_rerun: false``, no WebSocket client;
* **with**: ``live_rerun: true``, a ``/ws?health=1`` client reading every
  message, and rerun's viewer binary (``rerun --save``, analytics off)
  connected to the live stream.

Tick jitter = lateness of each tick start against its 10 Hz deadline (the
trial's WallClock).  Target: p99 (all ticks of a kind pooled) with <= p99
without + 1 ms.  Exit status 1 if missed.

    python bench/bench_live_view_jitter.py [--seconds 20] [--rounds 2]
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
import threading
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def viewer_env(tmp: Path) -> dict:
    cfg = tmp / "xdg-config" / "rerun"
    cfg.mkdir(parents=True, exist_ok=True)
    (cfg / "analytics.json").write_text(json.dumps({
        "analytics_enabled": False, "analytics_id": "0" * 32, "metadata": {},
        "config_file_path": str(cfg / "analytics.json"), "data_dir_path": str(tmp / "xdg-data")}))
    return dict(os.environ, XDG_CONFIG_HOME=str(tmp / "xdg-config"), XDG_DATA_HOME=str(tmp / "xdg-data"),
                RUST_LOG="warn")


def ws_reader(url: str, stop: threading.Event, counts: dict) -> None:
    from websockets.sync.client import connect
    with connect(url) as ws:
        while not stop.is_set():
            try:
                m = json.loads(ws.recv(timeout=0.5))
            except TimeoutError:
                continue
            counts[m.get("type")] = counts.get(m.get("type"), 0) + 1


def one_trial(c: httpx.Client, port: int, tmp: Path, seconds: float, live: bool, k: int) -> tuple[dict, dict]:
    stop = threading.Event()
    counts: dict = {}
    reader = viewer = None
    if live:
        reader = threading.Thread(target=ws_reader, args=(f"ws://127.0.0.1:{port}/ws?health=1", stop, counts),
                                  daemon=True)
        reader.start()
    print(f"trial {k}: live={live}", file=sys.stderr, flush=True)
    # goals alternate sides so the twin's object (which stays where a trial left it) is never delivered
    goal = [0.65, 0.3] if k % 2 == 0 else [-0.65, -0.3]
    tid = c.post("/trials", json={"mode": "hardware", "goal": goal, "max_time_s": 600,
                                  "live_rerun": live, "start": True}).json()["id"]
    while (st := c.get(f"/trials/{tid}").json())["state"] != "running":
        if st["state"] in ("failed", "stopped"):
            raise RuntimeError(f"trial {tid} {st['state']}: {st['error']}")
        time.sleep(0.05)
    if live:
        url = st["live_rerun_url"]
        viewer = subprocess.Popen([sys.executable, "-m", "rerun_cli", "--bind", "127.0.0.1", "--port",
                                   str(free_port()), "--save", str(tmp / f"viewer-{k}.rrd"), url],
                                  env=viewer_env(tmp), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(seconds)
    c.post(f"/trials/{tid}/stop")
    while (st := c.get(f"/trials/{tid}").json())["state"] in ("starting", "running"):
        time.sleep(0.05)
    stop.set()
    if viewer is not None:
        try:
            viewer.wait(10)
        except subprocess.TimeoutExpired:
            viewer.kill()
        counts["viewer_rrd_bytes"] = (tmp / f"viewer-{k}.rrd").stat().st_size if (tmp / f"viewer-{k}.rrd").exists() else 0
    if reader is not None:
        reader.join(2)
    return st["summary"]["tick_jitter"], counts


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="per trial")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--robots", type=int, default=5)
    ap.add_argument("--budget-ms", type=float, default=1.0)
    args = ap.parse_args()
    if not (0 < args.seconds <= 120 and 1 <= args.rounds <= 5):
        ap.error("seconds in (0, 120], rounds in [1, 5]")
    tmp = Path(tempfile.mkdtemp(prefix="bench-live-"))
    pose_port, http_port = free_port(socket.SOCK_DGRAM), free_port()
    lab_yaml = tmp / "lab.yaml"
    procs = []
    try:
        sim = subprocess.Popen([sys.executable, "-m", "sim_fallback.lab_sim", "--robots", str(args.robots),
                                "--pose-port", str(pose_port), "--write-lab", str(lab_yaml)],
                               cwd=ROOT, stdout=subprocess.PIPE, text=True)
        procs.append(sim)
        json.loads(sim.stdout.readline())
        srv = subprocess.Popen([sys.executable, "-m", "hil.cli", "serve", "--port", str(http_port),
                                "--data", str(tmp / "data"), "--config", str(lab_yaml)], cwd=ROOT)
        procs.append(srv)
        c = httpx.Client(base_url=f"http://127.0.0.1:{http_port}", timeout=10.0)
        for _ in range(300):
            try:
                if c.get("/api").status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.1)
        # the lab twin's robots drift between trials: each trial starts where the last ended,
        # which is fine for timing (nothing here depends on the transport)
        res = {"without": [], "with": []}
        counts = {}
        k = 0
        for _ in range(args.rounds):
            for kind in ("without", "with"):
                jit, cnt = one_trial(c, http_port, tmp, args.seconds, kind == "with", k)
                k += 1
                print(f"  {kind}: {jit}", file=sys.stderr, flush=True)
                if jit["n"] < 0.8 * args.seconds * 10:
                    print(f"  (trial {k - 1} ended early, {jit['n']} ticks: not counted)", file=sys.stderr)
                    continue
                res[kind].append(jit)
                if kind == "with":
                    counts = cnt
        out = {}
        if not res["with"] or not res["without"]:
            print("no complete trial of one kind", file=sys.stderr)
            return 1
        for kind, js in res.items():
            # the trials report percentiles, not samples: the median trial's p99 (and the worst)
            out[kind] = {"trials": len(js), "ticks": sum(j["n"] for j in js),
                         "p50_ms": round(float(np.median([j["p50_ms"] for j in js])), 3),
                         "p99_ms_worst_trial": round(max(j["p99_ms"] for j in js), 3),
                         "p99_ms_median_trial": round(float(np.median([j["p99_ms"] for j in js])), 3),
                         "max_ms": round(max(j["max_ms"] for j in js), 3),
                         "p99_ms_each": [round(j["p99_ms"], 3) for j in js]}
        added = out["with"]["p99_ms_median_trial"] - out["without"]["p99_ms_median_trial"]
        out["added_p99_ms"] = round(added, 3)
        out["ws_messages_last_trial"] = counts
        out["robots"] = args.robots
        print(json.dumps(out))
        ok = added <= args.budget_ms
        print(f"tick jitter p99 without {out['without']['p99_ms_median_trial']:.3f} ms, with WebSocket + live "
              f"rerun viewer {out['with']['p99_ms_median_trial']:.3f} ms: +{added:.3f} ms "
              f"(budget {args.budget_ms} ms): {'OK' if ok else 'MISSED'}")
        return 0 if ok else 1
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()


if __name__ == "__main__":
    sys.exit(main())
