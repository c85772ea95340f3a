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

The twin runs in the real-time round-robin class (``run_as_hardware``;
``--no-realtime`` turns it off): on the shared 2-core machine a twin at normal
priority got no CPU at all for 0.5-1.8 s at a time while other jobs ran, so
every robot fell silent at once (``--probe`` shows it).  The server runs at
normal priority: its own stalls count.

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
from sim_fallback.realtime import run_as_hardware, run_as_pc  # noqa: E402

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
                                     stdout=self.log, stderr=subprocess.STDOUT, preexec_fn=run_as_pc,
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


# ------------------------------------------------------------------ probe
# --probe FILE: what the twin process does second by second (how late its
# robot loop ran its timers, how far its plant lags the wall clock, garbage
# collector passes and their durations, CPU per thread of the twin and of the
# server, load average), plus a watchdog process that, when the twin's
# heartbeat stops for WATCH_GAP_S, writes the per-thread CPU of both processes
# over the gap and (when py-spy is installed) their Python stacks.
WATCH_GAP_S = 0.25


def _thread_cpu(pid: int) -> dict[int, float]:
    out = {}
    tick = os.sysconf("SC_CLK_TCK")
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            out[int(tid)] = (int(fields[11]) + int(fields[12])) / tick     # utime + stime
        except (OSError, IndexError, ValueError):
            pass
    return out


class Probe:
    def __init__(self, path: str, sim: LabSim) -> None:
        import gc
        self.gc = gc
        self.sim, self.f = sim, open(path, "a")
        self.server_pid = None
        self._gc_t0 = None
        self.gc_passes: list = []          # (gen, seconds) of the current second
        self.gc_worst = {0: 0.0, 1: 0.0, 2: 0.0}
        self.gc_full = 0
        gc.callbacks.append(self._on_gc)
        self._stop = threading.Event()
        self._hb = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._hb_port = free_port(socket.SOCK_DGRAM)
        self.watch = subprocess.Popen([sys.executable, __file__, "--_watch", str(self._hb_port),
                                       str(os.getpid()), path])
        self._t = threading.Thread(target=self._run, name="probe", daemon=True)

    def start(self, server_pid: int | None) -> None:
        self.server_pid = server_pid
        self._hb.sendto(f"server {server_pid or 0}".encode(), ("127.0.0.1", self._hb_port))
        self.write(kind="threads", threads={t.native_id: t.name for t in threading.enumerate()})
        self._t.start()

    def _on_gc(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._gc_t0 = time.perf_counter()
        elif self._gc_t0 is not None:
            d = time.perf_counter() - self._gc_t0
            g = info["generation"]
            self.gc_passes.append((g, d))
            self.gc_worst[g] = max(self.gc_worst[g], d)
            self.gc_full += g == 2

    def write(self, **rec) -> None:
        rec["mono"], rec["wall"] = round(time.monotonic(), 3), round(time.time(), 3)
        self.f.write(json.dumps(rec) + "\n")
        self.f.flush()

    def _run(self) -> None:
        t_wall0, t_sim0 = time.monotonic(), self.sim.plant.time_s
        sleep_late = 0.0
        last = time.monotonic()
        cpu0 = {"twin": _thread_cpu(os.getpid()), "server": _thread_cpu(self.server_pid or 0)}
        while not self._stop.is_set():
            t = time.monotonic()
            self._stop.wait(0.02)
            late = time.monotonic() - t - 0.02
            sleep_late = max(sleep_late, late)
            try:
                self._hb.sendto(b"hb", ("127.0.0.1", self._hb_port))
            except OSError:
                pass
            now = time.monotonic()
            if now - last < 1.0:
                continue
            last = now
            loop = self.sim.loop
            plant = self.sim.plant
            cpu = {"twin": _thread_cpu(os.getpid()), "server": _thread_cpu(self.server_pid or 0)}
            dcpu = {k: round(sum(cpu[k].values()) - sum(cpu0[k].get(i, 0.0) for i in cpu[k]), 3) for k in cpu}
            cpu0 = cpu
            passes, self.gc_passes = self.gc_passes, []
            self.write(kind="s", load=os.getloadavg()[0], sleep_late_ms=round(sleep_late * 1000, 1),
                       loop_late_max_ms=round(loop.max_lateness_s * 1000, 1), loop_late_n=len(loop.late),
                       timers=loop.timer_count(), plant_lag_s=round((now - t_wall0) - (plant.time_s - t_sim0), 3),
                       cpu_s=dcpu, gc=[(g, round(d * 1000, 1)) for g, d in passes if g or d > 0.005],
                       gc_counts=self.gc.get_count(), gc_full=self.gc_full,
                       history=sum(len(r.history) for r in self.sim.robots.values()),
                       speed_log=sum(len(v) for v in self.sim.speed_log.values()))
            sleep_late = 0.0

    def close(self) -> None:
        self._stop.set()
        if self._t.is_alive():
            self._t.join(2)
        self.watch.terminate()
        self.watch.wait(5)
        self.write(kind="end", loop_late=[(round(t, 3), round(x, 3)) for t, x in self.sim.loop.late],
                   gc_worst_ms={g: round(d * 1000, 1) for g, d in self.gc_worst.items()}, gc_full=self.gc_full)
        self.f.close()


def watch(port: int, twin_pid: int, path: str) -> int:
    """The watchdog process: heartbeat gaps of the twin -> CPU per thread over the gap, stacks."""
    import collections
    import select
    import shutil
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    server_pid = 0
    spy = shutil.which("py-spy")
    hist: collections.deque = collections.deque(maxlen=100)     # (mono, {pid: {tid: cpu}})
    last_hb, in_gap, last_dump = time.monotonic(), False, 0.0
    f = open(path, "a")
    while True:
        r, _, _ = select.select([sock], [], [], 0.05)
        now = time.monotonic()
        hist.append((now, {p: _thread_cpu(p) for p in (twin_pid, server_pid) if p}))
        if r:
            msg = sock.recv(100)
            if msg.startswith(b"server"):
                server_pid = int(msg.split()[1])
                continue
            if in_gap:
                a = next((c for t, c in hist if t >= last_hb - 0.06), hist[0][1])
                b = hist[-1][1]
                d = {str(p): {str(tid): round(b[p][tid] - a.get(p, {}).get(tid, 0.0), 3) for tid in b[p]
                              if b[p][tid] - a.get(p, {}).get(tid, 0.0) > 0}
                     for p in b}
                f.write(json.dumps({"kind": "gap_end", "mono": round(now, 3), "wall": round(time.time(), 3),
                                    "gap_s": round(now - last_hb, 3),
                                    "cpu_s": d, "load": os.getloadavg()[0]}) + "\n")
                f.flush()
            last_hb, in_gap = now, False
            continue
        if not in_gap and now - last_hb > WATCH_GAP_S:
            in_gap = True
            rec = {"kind": "gap", "mono": round(now, 3), "wall": round(time.time(), 3),
                   "since_hb_s": round(now - last_hb, 3)}
            if spy and now - last_dump > 5:
                last_dump = now
                for name, pid in (("twin", twin_pid), ("server", server_pid)):
                    if pid:
                        try:
                            rec[name] = subprocess.run([spy, "dump", "--nonblocking", "--pid", str(pid)],
                                                       capture_output=True, text=True, timeout=10).stdout
                        except (OSError, subprocess.SubprocessError) as e:
                            rec[name] = repr(e)
            f.write(json.dumps(rec) + "\n")
            f.flush()


def drive_speeds(cmd):
    """The wheel speeds a command sets (None: it sets none)."""
    from hil import epuck_codec as C
    if isinstance(cmd, C.SetSpeed):
        return cmd.left, cmd.right
    if isinstance(cmd, C.Stop):
        return 0, 0
    acts = getattr(cmd, "actuators", None)           # e-puck2 0xF7, WiFi request
    if acts is not None and not acts.settings & 0x04:
        return acts.left, acts.right
    return None


def run_trial(c: httpx.Client, sim: LabSim, goal, drop, timeout_s: float) -> dict:
    r = c.post("/trials", json={"mode": "hardware", "goal": list(goal), "start": True})
    if r.status_code != 201:
        raise SystemExit(f"POST /trials: {r.status_code} {r.text}")
    tid = r.json()["id"]
    dropper = None
    restored_at = []
    if drop is not None:
        name, at, dur = drop

        def do_drop():
            while c.get(f"/trials/{tid}").json().get("ticks", 0) < 5:
                time.sleep(0.05)
            time.sleep(at)
            sim.robots[name].drop_link()
            time.sleep(dur)
            t_back = sim.robots[name].clock()
            sim.robots[name].restore_link()
            time.sleep(3.0)          # what the robot heard first once its link was back
            first = [drive_speeds(cmd) for cmd in sim.robots[name].commands(since=t_back)]
            restored_at.append([sp for sp in first if sp is not None])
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
    after_drop = None
    if dropper is not None:
        dropper.join(10)
    if restored_at:
        first = restored_at[0]
        after_drop = {"first_speeds": first[0] if first else None, "stop_first": bool(first) and first[0] == (0, 0)}
    return {"id": tid, "after_drop": after_drop, "state": st["state"], "error": st.get("error"), "delivered": bool(summ.get("delivered")),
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
    ap.add_argument("--probe", help="write what the twin process does second by second here (JSON lines)")
    ap.add_argument("--no-realtime", action="store_true",
                    help="run the twin at normal priority (default: real-time round-robin, as robots run on "
                         "their own processors; the server always runs at normal priority)")
    ap.add_argument("--_watch", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._watch:
        return watch(int(args._watch[0]), int(args._watch[1]), args._watch[2])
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
    # the twin plays the robots, their radios and the tracker: real hardware that
    # the PC's (and here the shared machine's) load cannot stop (run_as_hardware)
    realtime = False if args.no_realtime else run_as_hardware(whole_process=True)
    pose_port = free_port(socket.SOCK_DGRAM)
    world = mixed_world(args.robots, pose_port, args.radio)
    tmp = Path(tempfile.mkdtemp(prefix="bench-twin-"))
    sim = LabSim(world).start()
    srv = None
    probe = Probe(args.probe, sim) if args.probe else None
    results = []
    try:
        cfg = sim.lab_config(pose_port=pose_port)
        print("robots:", ", ".join(f"{r['name']}={r['protocol']}@{sim.ports[r['name']]}" for r in world["robots"]),
              flush=True)
        srv = Serve(tmp / "data", cfg)
        if probe is not None:
            probe.start(srv.proc.pid)
        import gc
        gc.freeze()        # what exists now lives as long as the twin: later full passes skip it
        print(f"twin: {'real-time (SCHED_RR 1)' if realtime else 'normal priority'}; server: normal priority; "
              f"load average {os.getloadavg()[0]:.1f}", flush=True)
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
            print(f"trial {res['id']}: {res['state']} ({res['ended_by'] or res['error']}) delivered={res['delivered']} "
                  f"t={res['t_end']:.1f} s ticks={res['ticks']} contiguous={res['ticks_contiguous']} "
                  f"max gap {res['max_gap_s'] * 1000:.0f} ms link_lost={lost} link_restored={restored} "
                  f"jitter={res['jitter']}", flush=True)
            k += 1
    finally:
        if probe is not None:
            probe.close()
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
    late = list(sim.loop.late)
    print(f"twin ({'real-time' if realtime else 'normal priority'}): robot loop timers at most "
          f"{sim.loop.max_lateness_s * 1000:.0f} ms late, {len(late)} times > {sim.loop.LATE_S * 1000:.0f} ms; "
          f"load average at the end {os.getloadavg()[0]:.1f}")
    if drop is None and lost:
        print("GOAL MISSED: spurious link_lost")
        ok = False
    if drop is not None:
        want = f"link_lost: {drop[0]}"
        if [e for _, e in lost] != [want] or [e for _, e in restored] != [f"link_restored: {drop[0]}"]:
            print("GOAL MISSED: expected exactly one link_lost and one link_restored for", drop[0])
            ok = False
        ad = results[0].get("after_drop") if results else None
        print(f"{drop[0]} after its link came back: first wheel command {ad and ad['first_speeds']}")
        if not (ad and ad["stop_first"]):
            print("GOAL MISSED: the first command after the link came back was not a stop")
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
