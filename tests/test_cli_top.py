"""The top of the ``hil`` command line, as a user meets it, in subprocesses:
``hil`` alone, ``hil --version``, and what ``hil serve`` says it found."""
from __future__ import annotations

import re
import socket
import subprocess
import sys
from importlib.metadata import version

from test_server_util import ROOT, Server, free_port, lab_twin

COMMANDS = ("demo", "replay", "experiment", "calibrate", "serve", "sim2real")


def hil(*args: str, timeout_s: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout_s)


def test_hil_alone_prints_the_usage_and_every_command_and_exits_2():
    p = hil()
    assert p.returncode == 2, p
    assert p.stdout == ""
    assert p.stderr.startswith("usage: hil"), p.stderr
    assert "the following arguments are required" not in p.stderr
    for c in COMMANDS:
        assert re.search(rf"^\s+{c}\b", p.stderr, re.M), (c, p.stderr)
    assert "Traceback" not in p.stderr


def test_hil_version_prints_the_package_version_and_exits_0():
    p = hil("--version")
    assert p.returncode == 0, p
    assert p.stdout.strip() == f"hil (grf-hil) {version('grf-hil')}", p.stdout
    assert p.stderr == ""


def test_serve_names_the_robots_it_found_and_those_it_did_not(tmp_path):
    listening = socket.create_server(("127.0.0.1", 0))          # a network robot that answers
    closed = free_port()                                         # and one that does not
    try:
        with lab_twin(2) as (sim, cfg):
            cfg["robots"] += [
                {"name": "e3", "rigid_body": "epuck3", "protocol": "epuck1-binary", "port": "/dev/ttyUSB97"},
                {"name": "e4", "rigid_body": "epuck4", "protocol": "epuck1-binary",
                 "port": f"socket://127.0.0.1:{listening.getsockname()[1]}"},
                {"name": "e5", "rigid_body": "epuck5", "protocol": "epuck1-binary",
                 "port": f"socket://127.0.0.1:{closed}"},
            ]
            srv = Server(tmp_path / "data", config=cfg)
            with srv:
                pass
            log = srv.log.read_text()
    finally:
        listening.close()
    print(log)
    found = next(line for line in log.splitlines() if "robots found:" in line)
    missing = next(line for line in log.splitlines() if "robots missing:" in line)
    assert "robots found: 3 of 5" in found, found
    for name in ("e1", "e2", "e4"):
        assert f"{name} (" in found and f"{name} (" not in missing, (name, found, missing)
    assert "robots missing: 2" in missing, missing
    assert "e3 (/dev/ttyUSB97: no serial (tty) device there)" in missing, missing
    assert f"e5 (socket://127.0.0.1:{closed}: no answer" in missing, missing
    assert "e3 (" not in found and "e5 (" not in found
