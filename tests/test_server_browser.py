"""The status page in headless Chromium (playwright-core, system chromium):
start a fallback trial from the page, see robots move, stop it with the
e-stop button.  Set up by .ci/install_browser.sh; skips only when chromium
(or playwright-core) is absent."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from test_server_util import ROOT, Server, trial_state, wait_ended

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
NODE_MODULES = Path(os.environ.get("HIL_NODE_MODULES", ROOT / ".ci" / "node" / "node_modules"))

SCRIPT = r"""
const { chromium } = require('playwright-core');
(async () => {
  const [url, exe, profile] = process.argv.slice(2);
  const browser = await chromium.launchPersistentContext(profile, { executablePath: exe, headless: true, args: [
    '--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
    '--disable-background-networking', '--disable-component-update', '--disable-sync'] });
  const out = {};
  try {
    const page = await browser.newPage();
    page.on('pageerror', (e) => { out.pageerror = String(e); });
    await page.goto(url);
    await page.waitForFunction(() => document.querySelectorAll('#scenario option').length > 0);
    await page.click('.tab[data-view="new"]');
    await page.fill('#robots', '4');
    await page.fill('#speed', '2');
    await page.click('#start');
    await page.waitForFunction(() => window.grfView.ticks >= 5, null, { timeout: 30000 });
    const p0 = await page.evaluate(() => JSON.stringify(window.grfView.last.robots));
    await page.waitForTimeout(1500);
    const p1 = await page.evaluate(() => JSON.stringify(window.grfView.last.robots));
    out.trial = await page.evaluate(() => window.grfView.trial);
    out.moved = Math.max(...JSON.parse(p0).map((a, i) => Math.hypot(a[0] - JSON.parse(p1)[i][0], a[1] - JSON.parse(p1)[i][1])));
    // something is drawn on the canvas
    out.painted = await page.evaluate(() => {
      const c = document.getElementById('arena'); const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
      let n = 0; for (let i = 3; i < d.length; i += 4) if (d[i]) n++; return n; });
    await page.click('#estop');
    await page.waitForFunction(() => /E-STOP sent/.test(document.getElementById('message').textContent), null, { timeout: 10000 });
    out.message = await page.textContent('#message');
    await page.waitForFunction(() => [...document.querySelectorAll('#trials li')].some((li) => li.dataset.state === 'estopped'), null, { timeout: 15000 });
    out.listed = true;
  } finally {
    await browser.close();
  }
  console.log(JSON.stringify(out));
})().catch((e) => { console.error(e); process.exit(1); });
"""


def test_status_page_start_watch_estop(tmp_path):
    if not Path(CHROMIUM).exists():
        pytest.skip("chromium is not installed (run .ci/install_browser.sh)")
    if not (NODE_MODULES / "playwright-core").is_dir() or shutil.which("node") is None:
        pytest.skip(f"playwright-core not found in {NODE_MODULES} (run .ci/install_browser.sh)")
    script = tmp_path / "page_test.js"
    script.write_text(SCRIPT)
    with Server(tmp_path / "data") as srv:
        env = dict(os.environ, NODE_PATH=str(NODE_MODULES))
        p = subprocess.run(["node", str(script), srv.url + "/", CHROMIUM, str(tmp_path / "profile")],
                           capture_output=True, text=True, timeout=120, env=env)
        assert p.returncode == 0, p.stdout + p.stderr
        out = json.loads(p.stdout.strip().splitlines()[-1])
        print("browser:", out)
        assert "pageerror" not in out, out
        assert out["moved"] > 0.005, out          # robots moved between two looks, 1.5 s apart
        assert out["painted"] > 1000
        c = srv.client()
        st = wait_ended(c, out["trial"], 10)
        assert st["state"] == "estopped" and st["request"]["mode"] == "fallback"
