"""schemathesis against the running server's OpenAPI: no input may give a 5xx."""
from __future__ import annotations

import shutil
import subprocess
import sys

import pytest

from test_server_util import ROOT, Server

pytest.importorskip("schemathesis")


def test_schemathesis_no_server_errors(tmp_path):
    exe = shutil.which("schemathesis") or shutil.which("st")
    if exe is None:
        pytest.skip("schemathesis CLI not installed")
    with Server(tmp_path / "data") as srv:
        cmd = [exe, "run", f"{srv.url}/openapi.json", "--checks", "not_a_server_error",
               "--max-examples", "12", "--request-timeout", "10", "--seed", "1"]
        p = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=240)
        tail = p.stdout[-3000:] + p.stderr[-1000:]
        print(tail)
        assert p.returncode == 0, tail
        # the server is still healthy afterwards
        c = srv.client()
        assert c.get("/api").status_code == 200
        for t in c.get("/trials", params={"limit": 1000}).json():
            if t["state"] in ("starting", "running"):
                c.post(f"/trials/{t['id']}/stop")
