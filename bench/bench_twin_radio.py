"""Bench: hardware trials through `hil serve` on the lab twin with mixed
protocols and the `realistic` radio, for a given wall-clock duration.

The twin (sim_fallback.lab_sim.LabSim, in this process) serves N robots
cycling through e-puck1 text, e-puck1 binary, e-puck2 Bluetooth (ptys) and
e-puck2 WiFi (TCP, each on its own 127.0.0.x, port 1000 when free); the
server runs as `python -m hil.cli serve` in a child process.  Trials run one
after the other (the twin's plant is put back to its start between trials)
until --minutes are covered.  Per trial and in total it reports: trial
seconds, delivered, ticks recorded vs the ticks the wall clock implies,
the largest gap between recorded ticks, and the link_lost / link_restored
events (per robot).

Goals (exit 1 when missed): no link_lost event unless --drop is given (then
exactly one link_lost and one link_restored, for the dropped robot only),
every tick recorded (tick numbers contiguous, and no row shifted by a
period: the wall clock is deadline based, so a missing tick would shift every
later row by 0.1 s), every trial delivered.

    python bench/bench_twin_radio.py --minutes 10
    python bench/bench_twin_radio.py --minutes 1 --drop e4@8:2      # drop e4's link 8 s in, for 2 s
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

import httpx
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sim_fallback.lab_sim import LabSim, default_world            # noqa: E402
from sim_fallback.plant import Plant                              # noqa: E402

PROTOCOLS = ("epuck1-text", "epuck1-binary", "epuck2", "epuck2-wifi")


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_1000_free(n_wifi: int) -> bool:
    socks = []
    try:
        for k in range(n_wifi):
            s = socket.socket()
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)   # as the twin's servers do
            socks.append(s)
            s.bind((f"127.0.0.{10 + k}", 1000))
        return True
    except OSError:
        return False
    finally:
        for s in socks:
            s.close()


def mixed_world(n: int, pose_port: int, radio: str) -> dict:
    w = default_world(n, pose_port)
    for i, r in enumerate(w["robots"]):
        r["protocol"] = PROTOCOLS[i % len(PROTOCOLS)]
    w["radio"] = radio
    w["motor_quantisation"] = True        # the firmware's e-puck1 stepper speeds
    n_wifi = sum(r["protocol"] == "epuck2-wifi" for r in w["robots"])
    w["wifi_port"] = 1000 if port_1000_free(n_wifi) else 0
    return w


def reset_plant(sim: LabSim) -> None:
    """Put the twin back to its start (the twin's own reset where it has one;
    the server also calls it before every hardware trial)."""
    if hasattr(sim, "reset"):
        sim.reset()
        return
    o = sim.world["object"]
    with sim._lock:
        plant = Plant(sim.arena, sim.obj, tuple(o.get("pose", (0, 0, 0))),
                      [r["pose"] for r in sim.robots_cfg], sim.plant.spec, sim.plant.settings)
        sim.plant = plant
        for i, r in enumerate(sim.robots_cfg):
            sim.robots[r["name"]].wheels.port = plant.wheel_port(i)


class Serve:
    def __init__(self, data: Path, cfg: dict):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        cfg_path = data.parent / "lab.yaml"
        cfg_path.write_text(yaml.safe_dump(cfg))
        self.log = open(data.parent / "server.log", "ab")
        self.proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "serve", "--port", str(self.port),
                                      "--data", str(data), "--config", str(cfg_path)], cwd=ROOT,
                                     stdout=self.log, stderr=subprocess.STDOUT,
                                     env=dict(os.environ, PYTHONPATH=str(ROOT)))
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise SystemExit("server exited; see " + str(data.parent / "server.log"))
            try:
                if httpx.get(self.url + "/api", timeout=0.5).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise SystemExit("server did not come up")

    def close(self):
        self.proc.terminate()
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self.log.close()


def run_trial(c: httpx.Client, sim: LabSim, goal, drop, timeout_s: float) -> dict:
    r = c.post("/trials", json={"mode": "hardware", "goal": list(goal), "start": True})
    if r.status_code != 201:
        raise SystemExit(f"POST /trials: {r.status_code} {r.text}")
    tid = r.json()["id"]
    dropper = None
    if drop is not None:
        name, at, dur = drop

        def do_drop():
            while c.get(f"/trials/{tid}").json().get("ticks", 0) < 5:
                time.sleep(0.05)
            time.sleep(at)
            sim.robots[name].drop_link()
            time.sleep(dur)
            sim.robots[name].restore_link()
        dropper = threading.Thread(target=do_drop, daemon=True)
        dropper.start()
    t0 = time.monotonic()
    while True:
        st = c.get(f"/trials/{tid}").json()
        if st["state"] in ("finished", "stopped", "estopped", "failed", "aborted"):
            break
        if time.monotonic() - t0 > timeout_s:
            c.post(f"/trials/{tid}/stop")
        time.sleep(0.5)
    events = c.get(f"/trials/{tid}/events").json()
    rows = []
    after = -1
    while True:
        chunk = c.get(f"/trials/{tid}/metrics", params={"after": after, "limit": 100000}).json()
        if not chunk:
            break
        rows += chunk
        after = chunk[-1]["tick"]
    ts = [row["t"] for row in rows]
    gaps = [b - a for a, b in zip(ts, ts[1:])]
    # The wall clock is deadline based (tick k is due at k x 0.1 s): a late tick
    # is jitter, a missing row shifts every later row by a whole period.  So:
    # the smallest lateness from tick k on must stay below half a period.
    lateness = [t - k * 0.1 for k, t in enumerate(ts)]
    floor_after, m = [], float("inf")
    for x in reversed(lateness):
        m = min(m, x)
        floor_after.append(m)
    shift = max(floor_after, default=0.0)
    summ = st.get("summary") or {}
    return {"id": tid, "state": st["state"], "error": st.get("error"), "delivered": bool(summ.get("delivered")),
            "ended_by": summ.get("ended_by"), "t_end": ts[-1] if ts else 0.0, "ticks": len(rows),
            "ticks_contiguous": [row["tick"] for row in rows] == list(range(len(rows))),
            "max_gap_s": max(gaps, default=0.0), "shift_s": shift,
            "events": [e["text"] for e in events],
            "jitter": summ.get("tick_jitter")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=10)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--radio", default="realistic", choices=("ideal", "realistic"))
    ap.add_argument("--goal", type=float, nargs=2, default=(0.65, 0.0))
    ap.add_argument("--drop", help="NAME@AT:FOR -- drop NAME's link AT s into the first trial for FOR s")
    ap.add_argument("--max-trials", type=int, default=100)
    ap.add_argument("--trial-timeout", type=float, default=240.0,
                    help="stop a trial that has not delivered after this many seconds")
    ap.add_argument("--nice", type=int, default=0,
                    help="scheduling priority of the twin and the server (e.g. -10 on a shared machine: "
                         "a lab PC runs nothing else)")
    ap.add_argument("--json", help="write the per-trial results here")
    args = ap.parse_args(argv)
    import signal

    def _term(*_):
        raise KeyboardInterrupt("SIGTERM")
    signal.signal(signal.SIGTERM, _term)       # so the server child and the twin are closed
    if args.nice:
        os.setpriority(os.PRIO_PROCESS, 0, args.nice)       # the server child inherits it
    drop = None
    if args.drop:
        name, rest = args.drop.split("@")
        at, dur = rest.split(":")
        drop = (name, float(at), float(dur))
    pose_port = free_port(socket.SOCK_DGRAM)
    world = mixed_world(args.robots, pose_port, args.radio)
    tmp = Path(tempfile.mkdtemp(prefix="bench-twin-"))
    sim = LabSim(world).start()
    srv = None
    results = []
    try:
        cfg = sim.lab_config(pose_port=pose_port)
        print("robots:", ", ".join(f"{r['name']}={r['protocol']}@{sim.ports[r['name']]}" for r in world["robots"]),
              flush=True)
        srv = Serve(tmp / "data", cfg)
        c = httpx.Client(base_url=srv.url, timeout=30.0)
        covered = 0.0
        k = 0
        while covered < args.minutes * 60 and k < args.max_trials:
            if k:
                reset_plant(sim)
                time.sleep(0.5)
            res = run_trial(c, sim, args.goal, drop if k == 0 else None, args.trial_timeout)
            results.append(res)
            covered += res["t_end"]
            lost = [e for e in res["events"] if e.startswith("link_lost")]
            restored = [e for e in res["events"] if e.startswith("link_restored")]
            print(f"trial {res['id']}: {res['state']} ({res['ended_by']}) delivered={res['delivered']} "
                  f"t={res['t_end']:.1f} s ticks={res['ticks']} contiguous={res['ticks_contiguous']} "
                  f"max gap {res['max_gap_s'] * 1000:.0f} ms link_lost={lost} link_restored={restored} "
                  f"jitter={res['jitter']}", flush=True)
            k += 1
    finally:
        if srv is not None:
            srv.close()
        sim.close()
    ok = True
    total_t = sum(r["t_end"] for r in results)
    total_ticks = sum(r["ticks"] for r in results)
    shift = max((r["shift_s"] for r in results), default=0.0)
    lost = [(r["id"], e) for r in results for e in r["events"] if e.startswith("link_lost")]
    restored = [(r["id"], e) for r in results for e in r["events"] if e.startswith("link_restored")]
    held = sum(1 for r in results for e in r["events"] if e.startswith("held"))
    print(f"\nradio={args.radio} robots={args.robots} trials={len(results)} covered {total_t:.1f} s "
          f"({total_t / 60:.2f} min) delivered {sum(r['delivered'] for r in results)}/{len(results)}")
    print(f"ticks recorded {total_ticks}; no tick missing: every row k at k x 0.1 s + jitter (largest "
          f"persistent shift {shift * 1000:.1f} ms, a missing row would make it >= 100 ms); max gap between recorded ticks "
          f"{max((r['max_gap_s'] for r in results), default=0) * 1000:.0f} ms; held events {held}")
    print(f"link_lost events: {lost}\nlink_restored events: {restored}")
    if drop is None and lost:
        print("GOAL MISSED: spurious link_lost")
        ok = False
    if drop is not None:
        want = f"link_lost: {drop[0]}"
        if [e for _, e in lost] != [want] or [e for _, e in restored] != [f"link_restored: {drop[0]}"]:
            print("GOAL MISSED: expected exactly one link_lost and one link_restored for", drop[0])
            ok = False
    # (a late tick -- jitter -- is not a missing one: the clock never skips a tick)
    if any(not r["ticks_contiguous"] or r["shift_s"] >= 0.05 for r in results):
        print("GOAL MISSED: ticks missing")
        ok = False
    if not all(r["delivered"] for r in results):
        print("GOAL MISSED: a trial did not deliver the object")
        ok = False
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
