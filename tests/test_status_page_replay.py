"""Replay from the status page (headless Chromium): the New trial form offers
every mode of POST /trials; a past trial is replayed from the Trials view with
its body map shown; an uploaded recording shows its rigid bodies and maps;
the Robots field's placeholder is shown whole.
``HIL_SCREENSHOTS=DIR`` also saves the form (status_replay_form.png)."""
from __future__ import annotations

import os
from pathlib import Path

from browser_util import need_browser, run_node
from test_server_util import Server, trial_state, wait_ended, wait_for

SCRIPT = r"""
(async () => {
  const [url, shots, exe, profile] = process.argv.slice(2);
  const browser = await launch(exe, profile);
  const out = { errors: [] };
  try {
    const page = await browser.newPage();
    page.on('pageerror', (e) => out.errors.push(String(e)));
    await page.goto(url);
    await page.click('.tab[data-view="new"]');
    out.modes = await page.evaluate(() => [...document.querySelectorAll('#mode option')].map((o) => o.value));
    // the placeholder fits its box
    out.placeholder = await page.evaluate(() => { const i = document.getElementById('robots'); const c = document.createElement('canvas').getContext('2d'); c.font = getComputedStyle(i).font; return { text: i.placeholder, text_px: c.measureText(i.placeholder).width, box_px: i.clientWidth }; });
    // an uploaded recording: its body map
    await page.selectOption('#mode', 'replay');
    await page.waitForFunction(() => document.querySelectorAll('#recording option').length > 0);
    await page.waitForFunction(() => document.querySelectorAll('#body-map [data-body]').length > 0);
    out.upload_map = await page.evaluate(() => [...document.querySelectorAll('#body-map [data-body]')].map((d) => d.textContent));
    // a past trial, from the Trials view
    await page.click('.tab[data-view="trials"]');
    await page.waitForSelector('#trials li[data-id="1"] button');
    await page.click('#trials li[data-id="1"] button');
    await page.waitForFunction(() => document.querySelectorAll('#body-map [data-body]').length === 4);
    out.trial_map = await page.evaluate(() => [...document.querySelectorAll('#body-map [data-body]')].map((d) => d.textContent));
    out.form_mode = await page.evaluate(() => document.getElementById('mode').value);
    if (shots) await page.screenshot({ path: `${shots}/status_replay_form.png` });
    await page.fill('#speed', '20');
    await page.click('#start');
    await page.waitForFunction(() => window.grfView.trial === 2 && window.grfView.ticks > 3, null, { timeout: 30000 });
    out.view = await page.evaluate(() => window.grfView.mode);
  } finally {
    await browser.close();
  }
  console.log(JSON.stringify(out));
})().catch((e) => { console.error(e); process.exit(1); });
"""


def test_replay_from_page(tmp_path):
    need_browser()
    shots = os.environ.get("HIL_SCREENSHOTS", "")
    if shots:
        Path(shots).mkdir(parents=True, exist_ok=True)
        shots = str(Path(shots).resolve())
    with Server(tmp_path / "data") as srv:
        c = srv.client()
        tid = c.post("/trials", json={"mode": "fallback", "robots": 3, "max_time_s": 20, "start": True}).json()["id"]
        wait_ended(c, tid, 60)
        csv = c.get(f"/trials/{tid}/poses.csv").text
        r = c.post("/recordings", params={"name": "lab_take.csv"}, content=csv.encode())
        assert r.status_code == 201, r.text
        info = c.get("/recordings/lab_take.csv").json()
        assert info["body_map"] == {"r0": "robot", "r1": "robot", "r2": "robot", "object": "object"}
        assert c.get("/recordings/nope.csv").status_code == 404
        out = run_node(tmp_path, SCRIPT, [srv.url + "/", shots])
        print("browser:", out)
        st = wait_for(lambda: (lambda s: s if s["state"] in ("running", "finished") else None)(trial_state(c, 2)), 30)
        assert st["request"]["mode"] == "replay" and st["request"]["replay_of"] == tid
        c.post("/trials/2/stop")
    assert out["errors"] == []
    assert out["modes"] == ["fallback", "hardware", "replay"]
    p = out["placeholder"]
    assert p["text_px"] <= p["box_px"], p
    assert out["upload_map"] == ["r0 → robot 0", "r1 → robot 1", "r2 → robot 2", "object → the object"]
    assert out["trial_map"] == out["upload_map"] and out["form_mode"] == "replay"
    assert out["view"] == "live"
