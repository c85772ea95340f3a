"""Bench: what the status page's WebSocket (ticks + health every 0.25 s) and the
live rerun stream (with a viewer connected) add to a hardware trial's tick
jitter.

The lab twin (virtual e-pucks on ptys, poses over loopback UDP) and
``hil serve`` run as processes on 127.0.0.1 (``lab_server.LabServer``).
Hardware trials at 10 Hz alternate in one run, ``--rounds`` pairs, the order
swapped every round (without, with, with, without, ...):

* **without**: ``live_rerun: false``, no WebSocket client;
* **with** (``--parts``, default all three): ``ws``: a ``/ws?health=1`` client
  reading every message, as the status page; ``stream``: ``live_rerun: true``;
  ``viewer``: rerun's viewer binary (``rerun --save``, analytics off)
  connected to the live stream.

Tick jitter = lateness of each tick start against its 10 Hz deadline, read
from each recorded tick (tick k starts at k x 0.1 s on the trial's
WallClock); a first 5 s trial (the server's warm-up) and the first
``--warmup-s`` of every trial (links, viewer start-up) are left out of both
kinds alike.  The server's CPU share (and the viewer's) is printed per trial.  Figure: the median over a kind's trials of
each trial's p99 (also the p99 of all its ticks pooled).  Target: with <=
without + ``--budget-ms`` (1 ms).  Exit status 1 if missed.  The load
average is printed beside each trial: the figures mean little on a loaded
machine without it.

    python bench/bench_live_view_jitter.py [--seconds 15] [--rounds 4] [--parts ws,stream,viewer]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time

import numpy as np

from lab_server import LabServer, free_port, load_average, proc_cpu_s

PARTS = ("ws", "stream", "viewer")


def viewer_env(tmp) -> dict:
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


def one_trial(lab: LabServer, seconds: float, parts: set, k: int, warmup_s: float) -> dict:
    stop = threading.Event()
    counts: dict = {}
    reader = viewer = None
    if "ws" in parts:
        reader = threading.Thread(target=ws_reader, args=(f"ws://127.0.0.1:{lab.http_port}/ws?health=1", stop,
                                                          counts), daemon=True)
        reader.start()
    load0 = load_average()
    # goals alternate sides so the twin's object (which stays where a trial left it) is never delivered
    st = lab.start_hardware([0.65, 0.3] if k % 2 == 0 else [-0.65, -0.3], live_rerun="stream" in parts)
    tid = st["id"]
    saved = lab.tmp / f"viewer-{k}.rrd"
    if "viewer" in parts:
        viewer = subprocess.Popen([sys.executable, "-m", "rerun_cli", "--bind", "127.0.0.1", "--port",
                                   str(free_port()), "--save", str(saved), st["live_rerun_url"]],
                                  env=viewer_env(lab.tmp), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    cpu0, t0 = lab.server_cpu_s(), time.monotonic()
    time.sleep(seconds)
    counts["server_cpu_pct"] = round(100 * (lab.server_cpu_s() - cpu0) / (time.monotonic() - t0), 1)
    if viewer is not None and viewer.poll() is None:
        counts["viewer_cpu_pct"] = round(100 * proc_cpu_s(viewer.pid, children=True) / (time.monotonic() - t0), 1)
    st = lab.stop(tid)
    stop.set()
    if viewer is not None:
        try:
            viewer.wait(10)
        except subprocess.TimeoutExpired:
            viewer.kill()
        counts["viewer_rrd_bytes"] = saved.stat().st_size if saved.exists() else 0
    if reader is not None:
        reader.join(2)
    late = lab.tick_lateness_ms(tid)
    steady = late[int(warmup_s * 10):]
    whole = ((st.get("summary") or {}).get("tick_jitter") or {}).get("p99_ms")
    worst = sorted(range(late.size), key=lambda i: -late[i])[:4]
    counts["worst_ticks_ms"] = {int(i): round(float(late[i]), 1) for i in sorted(worst)}
    return {"trial": tid, "ticks": int(steady.size), "late_ms": steady, "state": st["state"],
            "error": st.get("error"),
            "p99_ms": float(np.percentile(steady, 99)) if steady.size else float("nan"),
            "p99_ms_whole_trial": float("nan") if whole is None else whole,
            "load": f"{load0} -> {load_average()}", "counts": counts}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=15.0, help="per trial")
    ap.add_argument("--rounds", type=int, default=4, help="pairs of trials (without + with)")
    ap.add_argument("--robots", type=int, default=5)
    ap.add_argument("--parts", default=",".join(PARTS), help="what 'with' adds: ws, stream, viewer")
    ap.add_argument("--warmup-s", type=float, default=3.0, help="left out at the start of every trial")
    ap.add_argument("--budget-ms", type=float, default=1.0)
    args = ap.parse_args()
    parts = set(p for p in args.parts.split(",") if p)
    if not (0 < args.seconds <= 120 and 1 <= args.rounds <= 10 and 0 <= args.warmup_s < args.seconds):
        ap.error("seconds in (0, 120], rounds in [1, 10], warmup-s in [0, seconds)")
    if not parts or not parts <= set(PARTS) or ("viewer" in parts and "stream" not in parts):
        ap.error(f"--parts: some of {', '.join(PARTS)} (viewer needs stream)")
    res: dict = {"without": [], "with": []}
    with LabServer(args.robots, prefix="bench-live-") as lab:
        # a first trial warms the server up (imports, the compiled kernel): it can run seconds
        # late and catch up for longer than --warmup-s; not counted
        one = one_trial(lab, 5.0, set(), 0, 0.0)
        print(f"warm-up trial {one['trial']}: not counted (worst {one['counts']['worst_ticks_ms']})",
              file=sys.stderr, flush=True)
        k = 1
        for r in range(args.rounds):
            for kind in (("without", "with") if r % 2 == 0 else ("with", "without")):
                one = one_trial(lab, args.seconds, parts if kind == "with" else set(), k, args.warmup_s)
                k += 1
                print(f"trial {one['trial']} {kind}: p99 {one['p99_ms']:.2f} ms over {one['ticks']} ticks "
                      f"(whole trial {one['p99_ms_whole_trial']:.2f} ms), load {one['load']} {one['counts']}",
                      file=sys.stderr, flush=True)
                if one["ticks"] < 0.8 * (args.seconds - args.warmup_s) * 10:
                    print(f"  (ended early, {one['state']} {one['error'] or ''}: not counted)", file=sys.stderr)
                    continue
                res[kind].append(one)
    if not res["with"] or not res["without"]:
        print("no complete trial of one kind", file=sys.stderr)
        return 1
    out = {"parts": sorted(parts), "robots": args.robots, "seconds": args.seconds, "warmup_s": args.warmup_s}
    for kind, ts in res.items():
        pooled = np.concatenate([t["late_ms"] for t in ts])
        out[kind] = {"trials": len(ts), "ticks": int(pooled.size),
                     "p99_ms_median_trial": round(float(np.median([t["p99_ms"] for t in ts])), 3),
                     "p99_ms_pooled": round(float(np.percentile(pooled, 99)), 3),
                     "p50_ms_pooled": round(float(np.percentile(pooled, 50)), 3),
                     "max_ms": round(float(pooled.max()), 3),
                     "p99_ms_each": [round(t["p99_ms"], 3) for t in ts],
                     "load_each": [t["load"] for t in ts]}
    added = out["with"]["p99_ms_median_trial"] - out["without"]["p99_ms_median_trial"]
    out["added_p99_ms"] = round(added, 3)
    out["added_p99_ms_pooled"] = round(out["with"]["p99_ms_pooled"] - out["without"]["p99_ms_pooled"], 3)
    out["last_with_trial_counts"] = res["with"][-1]["counts"]
    print(json.dumps(out))
    ok = added <= args.budget_ms
    print(f"tick jitter p99 (median of trials) without {out['without']['p99_ms_median_trial']:.3f} ms, with "
          f"{'+'.join(sorted(parts))} {out['with']['p99_ms_median_trial']:.3f} ms: {added:+.3f} ms "
          f"(pooled {out['added_p99_ms_pooled']:+.3f} ms; budget {args.budget_ms} ms; load average now "
          f"{load_average()}): {'OK' if ok else 'MISSED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
