"""Helpers for the browser tests: headless Chromium through playwright-core
(set up by .ci/install_browser.sh), and a tiny loopback control server the
browser script calls to inject faults at a moment it chooses."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

from test_server_util import ROOT

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
NODE_MODULES = Path(os.environ.get("HIL_NODE_MODULES", ROOT / ".ci" / "node" / "node_modules"))

LAUNCH = r"""
const { chromium } = require('playwright-core');
async function launch(exe, profile) {
  return chromium.launchPersistentContext(profile, { executablePath: exe, headless: true,
    viewport: { width: 1280, height: 900 }, args: [
    '--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
    '--disable-background-networking', '--disable-component-update', '--disable-sync'] });
}
"""


def screenshot_dir(tmp_path: Path) -> Path:
    """Where a browser test saves its screenshots: $HIL_SCREENSHOTS (e.g.
    docs/screenshots, to refresh the committed ones), else the test's tmp folder."""
    d = Path(os.environ.get("HIL_SCREENSHOTS") or tmp_path)
    d.mkdir(parents=True, exist_ok=True)
    return d


def need_browser() -> None:
    if not Path(CHROMIUM).exists():
        pytest.skip("chromium is not installed (run .ci/install_browser.sh)")
    if not (NODE_MODULES / "playwright-core").is_dir() or shutil.which("node") is None:
        pytest.skip(f"playwright-core not found in {NODE_MODULES} (run .ci/install_browser.sh)")


def run_node(tmp_path: Path, script: str, args: list[str], timeout_s: float = 180) -> dict:
    """Run a playwright script (LAUNCH is prepended); its last stdout line is JSON."""
    path = tmp_path / "page_script.js"
    path.write_text(LAUNCH + script)
    env = dict(os.environ, NODE_PATH=str(NODE_MODULES))
    p = subprocess.run(["node", str(path), *args, CHROMIUM, str(tmp_path / "profile")],
                       capture_output=True, text=True, timeout=timeout_s, env=env)
    assert p.returncode == 0, p.stdout + p.stderr
    return json.loads(p.stdout.strip().splitlines()[-1])


class ControlServer:
    """``GET /<action>/<arg>`` on 127.0.0.1 calls ``actions[action](arg)``;
    the browser script uses it to drop a robot's link exactly when it wants."""

    def __init__(self, actions: dict):
        actions = dict(actions)

        class H(BaseHTTPRequestHandler):
            def do_GET(self):
                parts = self.path.strip("/").split("/")
                fn = actions.get(parts[0])
                if fn is None:
                    self.send_response(404)
                    self.end_headers()
                    return
                out = fn(*parts[1:])
                body = json.dumps(out if out is not None else {"ok": True}).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Access-Control-Allow-Origin", "*")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *a):
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), H)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()
