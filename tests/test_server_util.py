"""Helpers for the server tests: a real uvicorn process on a free loopback port."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import httpx
import yaml

ROOT = Path(__file__).resolve().parents[1]


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``hil serve`` in a child process (the real uvicorn)."""

    def __init__(self, data: Path, config: dict | None = None, env: dict | None = None, extra=()):
        self.data = Path(data)
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.cmd = [sys.executable, "-m", "hil.cli", "serve", "--port", str(self.port), "--data", str(self.data),
                    *extra]
        if config is not None:
            cfg_path = self.data.parent / f"lab-{self.port}.yaml"
            cfg_path.write_text(yaml.safe_dump(config))
            self.cmd += ["--config", str(cfg_path)]
        self.env = dict(os.environ, **(env or {}))
        self.proc = None
        self.log = self.data.parent / f"server-{self.port}.log"

    def start(self, timeout_s: float = 30.0) -> "Server":
        if self.proc is not None and self.proc.poll() is None:
            return self                  # already running: never start (and orphan) a second one
        self._logf = open(self.log, "ab")
        self.proc = subprocess.Popen(self.cmd, cwd=ROOT, env=self.env, stdout=self._logf, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited: {self.log.read_text()[-2000:]}")
            try:
                if httpx.get(self.url + "/api", timeout=0.5).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise RuntimeError("server did not come up")

    def client(self, **kw) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=10.0, **kw)

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if getattr(self, "_logf", None):
            self._logf.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()


def wait_for(pred, timeout_s: float, every_s: float = 0.05, what: str = "condition"):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(every_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def robots_moving(sim) -> bool:
    """Whether any robot of a lab simulator has non-zero wheel speeds."""
    return any(l != 0 or r != 0 for l, r in sim.commanded().values())


def trial_state(c: httpx.Client, tid: int) -> dict:
    return c.get(f"/trials/{tid}").json()


def wait_ended(c: httpx.Client, tid: int, timeout_s: float = 60.0) -> dict:
    return wait_for(lambda: (lambda s: s if s["state"] in ("finished", "stopped", "estopped", "failed",
                                                           "aborted") else None)(trial_state(c, tid)),
                    timeout_s, 0.1, f"trial {tid} to end")


def csv_rows(path_or_text) -> int:
    """Data rows of a Motive CSV (7 header lines)."""
    text = path_or_text if isinstance(path_or_text, str) else Path(path_or_text).read_text()
    lines = [ln for ln in text.splitlines()[7:] if ln.strip()]
    return len(lines)


def lab_world(n_robots: int, pose_port: int) -> dict:
    from sim_fallback.lab_sim import default_world
    return default_world(n_robots, pose_port)


@contextmanager
def lab_twin(n_robots: int = 3):
    """The lab twin with n robots on ptys and poses over loopback UDP, running;
    yields (twin, its lab configuration as a dict) and closes it after."""
    from sim_fallback.lab_sim import LabSim
    port = free_port(socket.SOCK_DGRAM)
    sim = LabSim(lab_world(n_robots, port)).start()
    try:
        yield sim, sim.lab_config(pose_port=port)
    finally:
        sim.close()


def ws_url(server: Server, trial: int | None = None) -> str:
    return f"ws://127.0.0.1:{server.port}/ws" + (f"?trial={trial}" if trial else "")


def recv_json(ws, timeout_s: float):
    return json.loads(ws.recv(timeout=timeout_s))


def health_message(server: "Server", timeout_s: float = 10.0) -> dict:
    """The next ``health`` message of the status page's WebSocket (``/ws?health=1``)."""
    from websockets.sync.client import connect
    with connect(f"ws://127.0.0.1:{server.port}/ws?health=1") as ws:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = json.loads(ws.recv(timeout=timeout_s))
            if m.get("type") == "health" and m.get("source") is not None:
                return m
    raise AssertionError("no health message")
