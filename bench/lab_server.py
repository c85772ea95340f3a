"""What the server benches share (not a bench itself): the lab twin (virtual
e-pucks on ptys, poses over loopback UDP) and ``hil serve`` as processes on
127.0.0.1, hardware trials started and stopped over REST, and each tick's
lateness read back from the trial's metrics.

    with LabServer(robots=5) as lab:
        st = lab.start_hardware(goal=[0.65, 0.0])
        ...
        st = lab.stop(st["id"])
"""
from __future__ import annotations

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

ROOT = Path(__file__).resolve().parents[1]


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def load_average() -> str:
    """The 1-minute load average and the cores, for printing beside a figure."""
    return f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"


def proc_cpu_s(pid: int, children: bool = False) -> float:
    """CPU seconds (user + system, all threads) of a running process (and, with
    ``children``, of the running processes it started), from /proc."""
    stats = {}
    for d in (Path("/proc").iterdir() if children else [Path(f"/proc/{pid}")]):
        if not d.name.isdigit():
            continue
        try:
            f = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        stats[int(d.name)] = (int(f[1]), int(f[11]) + int(f[12]))     # ppid, utime + stime
    mine, grew = {pid}, True
    while grew:
        new = {p for p, (pp, _) in stats.items() if pp in mine} - mine
        mine |= new
        grew = bool(new)
    return sum(stats[p][1] for p in mine if p in stats) / os.sysconf("SC_CLK_TCK")


class LabServer:
    """The lab twin and ``hil serve`` (its --config the twin's lab file) in a temp folder."""

    def __init__(self, robots: int = 5, prefix: str = "bench-server-", pose_source: str = "udp-json",
                 serve_args: tuple = ()):
        self.robots = robots
        self.serve_args = tuple(serve_args)       # more ``hil serve`` options
        self.pose_source = pose_source
        self.tmp = Path(tempfile.mkdtemp(prefix=prefix))
        self.procs: list[subprocess.Popen] = []
        self.ports: dict = {}
        self.http_port = free_port()
        self.url = f"http://127.0.0.1:{self.http_port}"
        self.c: httpx.Client | None = None

    def __enter__(self) -> "LabServer":
        try:
            pose_port, lab_yaml = free_port(socket.SOCK_DGRAM), self.tmp / "lab.yaml"
            sim = subprocess.Popen([sys.executable, "-m", "sim_fallback.lab_sim", "--robots", str(self.robots),
                                    "--pose-port", str(pose_port), "--pose-source", self.pose_source,
                                    "--write-lab", str(lab_yaml)],
                                   cwd=ROOT, stdout=subprocess.PIPE, text=True)
            self.procs.append(sim)
            self.ports = json.loads(sim.stdout.readline())["ports"]
            self.procs.append(subprocess.Popen([sys.executable, "-m", "hil.cli", "serve", "--port",
                                                str(self.http_port), "--data", str(self.tmp / "data"),
                                                "--config", str(lab_yaml), *self.serve_args], cwd=ROOT))
            self.c = httpx.Client(base_url=self.url, timeout=10.0)
            for _ in range(300):
                try:
                    if self.c.get("/api").status_code == 200:
                        break
                except httpx.HTTPError:
                    time.sleep(0.1)
            return self
        except BaseException:
            self.__exit__()
            raise

    def __exit__(self, *exc) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()

    def server_cpu_s(self) -> float:
        """CPU seconds (user + system) the ``hil serve`` process has used so far."""
        return proc_cpu_s(self.procs[1].pid)

    def start_hardware(self, goal, **request) -> dict:
        """Create and start a hardware trial; its status once it runs."""
        tid = self.c.post("/trials", json={"mode": "hardware", "goal": list(goal), "max_time_s": 600,
                                           "start": True, **request}).json()["id"]
        while (st := self.c.get(f"/trials/{tid}").json())["state"] != "running":
            if st["state"] in ("failed", "stopped", "estopped"):
                raise RuntimeError(f"trial {tid} {st['state']}: {st['error']}")
            time.sleep(0.05)
        return st

    def stop(self, tid: int) -> dict:
        """Stop a trial; its final status (summary with tick_jitter)."""
        self.c.post(f"/trials/{tid}/stop")
        while (st := self.c.get(f"/trials/{tid}").json())["state"] in ("starting", "running"):
            time.sleep(0.05)
        return st

    def tick_lateness_ms(self, tid: int, period_s: float = 0.1) -> np.ndarray:
        """Each tick's start against its deadline (ms), from the recorded ticks: the
        trial's WallClock starts at tick 0, so tick k starts at t = k x period + lateness."""
        rows, after = [], -1
        while True:
            got = self.c.get(f"/trials/{tid}/metrics", params={"after": after, "limit": 100000}).json()
            if not got:
                break
            rows += got
            after = got[-1]["tick"]
        return np.array([max(0.0, r["t"] - r["tick"] * period_s) * 1e3 for r in rows])
