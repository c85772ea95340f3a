"""Replay with a body map given on the status page (headless Chromium,
playwright-core): the New trial form takes the map as YAML or JSON text, or
from a file, shows it, and sends it as the request's ``body_map``; a map the
page cannot read is one message and no request.  The recording here names
its bodies RobotA, RobotB, RobotC and Box, so a replay without the map is
refused (no body named 'object'): only the page's map makes it run."""
from __future__ import annotations

import json

from browser_util import need_browser, run_node
from test_server_util import Server, trial_state, wait_ended, wait_for

RENAME = {"r0": "RobotA", "r1": "RobotB", "r2": "RobotC", "object": "Box"}
MAP = {"RobotA": "r0", "RobotB": "r1", "RobotC": "r2", "Box": "object"}

SCRIPT = r"""
(async () => {
  const [url, mapFile, exe, profile] = process.argv.slice(2);
  const browser = await launch(exe, profile);
  const out = { errors: [] };
  const shown = (page) => page.evaluate(() => [...document.querySelectorAll('#body-map [data-body]')].map((d) => d.textContent));
  const trials = (page) => page.evaluate(() => fetch('/trials').then((r) => r.json()).then((ts) => ts.length));
  try {
    const page = await browser.newPage();
    page.on('pageerror', (e) => out.errors.push(String(e)));
    await page.goto(url);
    await page.click('.tab[data-view="new"]');
    await page.selectOption('#mode', 'replay');
    await page.waitForFunction(() => [...document.querySelectorAll('#recording option')].some((o) => o.value === 'renamed.csv'));
    await page.selectOption('#recording', 'renamed.csv');
    await page.waitForFunction(() => /no 'object' body/.test(document.getElementById('body-map').textContent));
    out.default_map = await shown(page);
    // a map the page cannot read: one message, nothing sent
    const before = await trials(page);
    await page.fill('#body-map-text', 'RobotA r0');
    await page.click('#start');
    await page.waitForFunction(() => /body map line 1/.test(document.getElementById('message').textContent));
    out.bad_message = await page.textContent('#message');
    out.bad_sent = (await trials(page)) - before;
    // a map file (JSON): it fills the text box
    await page.setInputFiles('#body-map-file', mapFile);
    await page.waitForFunction(() => document.getElementById('body-map-text').value.includes('RobotA'));
    out.file_map = await shown(page);
    await page.fill('#speed', '20');
    await page.click('#start');
    await page.waitForFunction(() => window.grfView.mode === 'live' && window.grfView.trial === 2 && window.grfView.ticks > 3, null, { timeout: 30000 });
    // typed YAML (block lines, a comment, quotes)
    await page.click('.tab[data-view="new"]');
    await page.selectOption('#mode', 'replay');
    await page.waitForFunction(() => document.querySelectorAll('#recording option').length > 0);
    await page.selectOption('#recording', 'renamed.csv');
    await page.fill('#body-map-text', "# lab take\nRobotA: r0\n'RobotB': r1\nRobotC: \"r2\"\nBox: object  # the box\n");
    await page.waitForFunction(() => document.querySelectorAll('#body-map [data-body]').length === 4 && /given/.test(document.getElementById('body-map').textContent));
    out.yaml_map = await shown(page);
    await page.fill('#speed', '20');
    await page.click('#start');
    await page.waitForFunction(() => window.grfView.trial === 3, null, { timeout: 30000 });
  } finally {
    await browser.close();
  }
  console.log(JSON.stringify(out));
})().catch((e) => { console.error(e); process.exit(1); });
"""


def renamed_csv(csv: str) -> str:
    """The poses.csv with its rigid bodies renamed (the Name header row only)."""
    lines = csv.split("\n")
    for i, line in enumerate(lines):
        cells = line.split(",")
        if len(cells) > 1 and cells[1] == "Name":
            lines[i] = ",".join(RENAME.get(c, c) for c in cells)
            break
    else:
        raise AssertionError("no Name row in poses.csv")
    return "\n".join(lines)


def test_replay_with_body_map_from_page(tmp_path):
    need_browser()
    with Server(tmp_path / "data") as srv:
        c = srv.client()
        tid = c.post("/trials", json={"mode": "fallback", "robots": 3, "max_time_s": 20, "start": True}).json()["id"]
        wait_ended(c, tid, 60)
        r = c.post("/recordings", params={"name": "renamed.csv"},
                   content=renamed_csv(c.get(f"/trials/{tid}/poses.csv").text).encode())
        assert r.status_code == 201, r.text
        assert sorted(r.json()["rigid_bodies"]) == sorted(RENAME.values())
        # without a map the server refuses this recording (what the page used to send)
        bad = c.post("/trials", json={"mode": "replay", "recording": "renamed.csv", "start": True})
        assert bad.status_code == 422 and "object" in bad.json()["detail"], bad.text
        map_file = tmp_path / "map.json"
        map_file.write_text(json.dumps(MAP))
        out = run_node(tmp_path, SCRIPT, [srv.url + "/", str(map_file)])
        print("browser:", out)
        sts = {}
        for t in (2, 3):
            sts[t] = wait_for(lambda: (lambda s: s if s["state"] in ("running", "finished") else None)(
                trial_state(c, t)), 30, what=f"replay {t} running or finished")
            if sts[t]["state"] == "running":
                c.post(f"/trials/{t}/stop")
        ids = [t["id"] for t in c.get("/trials").json()]
    assert out["errors"] == []
    assert out["default_map"] == [f"{b} → robot {i}" for i, b in enumerate(RENAME.values())]
    assert "body map line 1" in out["bad_message"] and out["bad_sent"] == 0
    shown = ["RobotA → robot r0", "RobotB → robot r1", "RobotC → robot r2", "Box → the object"]
    assert out["file_map"] == shown and out["yaml_map"] == shown
    assert sorted(ids) == [1, 2, 3]             # the unreadable map sent nothing
    for t in (2, 3):
        req = sts[t]["request"]
        assert req["mode"] == "replay" and req["recording"] == "renamed.csv" and req["body_map"] == MAP, req
        assert sts[t]["robot_names"] == ["r0", "r1", "r2"]
