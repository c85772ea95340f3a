"""Helpers for the server tests: a real uvicorn process on a free loopback port."""
from __future__ import annotations

import json
import os
import re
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
        self.undocumented: list[str] = []     # answers of client() requests that /openapi.json does not list
        self._operations = None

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
                    self._read_operations()
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise RuntimeError("server did not come up")

    def client(self, **kw) -> httpx.Client:
        """A client of this server; every answer it gets is checked against the
        server's own OpenAPI document (an undocumented status fails the test
        when the server's ``with`` block ends)."""
        hooks = kw.pop("event_hooks", {})
        hooks = {**hooks, "response": [*hooks.get("response", []), self._check_documented]}
        return httpx.Client(base_url=self.url, timeout=10.0, event_hooks=hooks, **kw)

    def _read_operations(self) -> None:
        """The operations of the server's /openapi.json, literal paths first."""
        doc = httpx.get(self.url + "/openapi.json", timeout=10.0).json()
        self._operations = sorted(
            ((re.compile("^" + re.sub(r"\\\{[^}]+\\\}", "[^/]+", re.escape(path)) + "$"),
              path.count("{"), path, item) for path, item in doc["paths"].items()), key=lambda t: t[1])

    def _check_documented(self, response: httpx.Response) -> None:
        if self._operations is None:
            return
        path, method = response.request.url.path, response.request.method.lower()
        for rx, _, template, item in self._operations:     # literal paths before templated ones
            if rx.match(path):
                op = item.get(method)
                if op is not None and str(response.status_code) not in op.get("responses", {}):
                    response.read()                   # a hook sees the answer before its body is read
                    self.undocumented.append(f"{method.upper()} {template} answered {response.status_code}: "
                                             f"{response.text[:200]}")
                return

    def assert_documented(self) -> None:
        assert not self.undocumented, "answers the OpenAPI document does not list:\n" + "\n".join(self.undocumented)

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
        if exc[0] is None:
            self.assert_documented()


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


def event_kind(text: str) -> str:
    """The kind of a trial event from its stored text ("link_lost: e1" -> "link_lost")."""
    return str(text).split(":")[0].split(" ")[0]


def trial_story(c: httpx.Client, tid: int, last: int = 12) -> str:
    """What a trial did, for an assertion message: its state and summary
    figures, its events counted by kind, and the last few of them."""
    import collections
    st = trial_state(c, tid)
    summ = st.get("summary") or {}
    try:
        events = c.get(f"/trials/{tid}/events").json()
    except (httpx.HTTPError, ValueError) as e:
        events = [{"text": f"(events unreadable: {e})"}]
    kinds = collections.Counter(event_kind(e.get("text", "?")) for e in events)
    brief = {k: v for k, v in summ.items() if not isinstance(v, (list, dict))}
    return (f"trial {tid} {st.get('state')} {brief} error={st.get('error')!r}; events {dict(kinds)}; "
            f"last: {events[-last:]}")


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
