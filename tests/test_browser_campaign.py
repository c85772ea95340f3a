"""The status page's campaign panel in headless Chromium, on a real server
with the lab twin: runs done of total, the phase, what it waits for; a
low-battery pause and a lost-link pause shown (reason, events) and cleared
(``HIL_SCREENSHOTS=DIR`` keeps the screenshots)."""
from __future__ import annotations

import os
import socket
from pathlib import Path

from browser_util import ControlServer, need_browser, run_node
from sim_fallback.lab_sim import LabSim, default_world
from sim_fallback.virtual_epuck import BATTERY_FULL_RAW
from test_server_util import Server, free_port

SCRIPT = r"""
(async () => {
  const [url, ctrl, shots, exe, profile] = process.argv.slice(2);
  const browser = await launch(exe, profile);
  const out = { errors: [] };
  const shot = async (page, name) => { if (shots) await page.screenshot({ path: `${shots}/${name}.png`, fullPage: true }); };
  const waitText = (page, id, re, timeout) => page.waitForFunction(([i, r]) => new RegExp(r).test(document.getElementById(i).textContent), [id, re], { timeout });
  try {
    const page = await browser.newPage();
    page.on('pageerror', (e) => out.errors.push(String(e)));
    await page.goto(url);
    await page.waitForFunction(() => !document.getElementById('campaign-col').hidden, null, { timeout: 20000 });
    await waitText(page, 'campaign-state', 'running · runs \\d of 4 · phase: (reset|trial)', 60000);
    out.running = await page.evaluate(() => document.getElementById('campaign-state').textContent);
    await fetch(`${ctrl}/lowbattery/e1`);
    await waitText(page, 'campaign-wait', 'low battery: e1', 60000);
    out.battery_state = await page.evaluate(() => document.getElementById('campaign-state').textContent);
    out.battery_wait = await page.evaluate(() => document.getElementById('campaign-wait').textContent);
    await shot(page, 'campaign_low_battery');
    await fetch(`${ctrl}/battery/e1`);
    await waitText(page, 'campaign-state', '^running', 60000);
    await waitText(page, 'campaign-state', 'phase: (reset|trial)', 60000);
    await fetch(`${ctrl}/drop/e2`);
    await waitText(page, 'campaign-wait', 'lost link: e2', 60000);
    out.link_wait = await page.evaluate(() => document.getElementById('campaign-wait').textContent);
    await shot(page, 'campaign_lost_link');
    await fetch(`${ctrl}/restore/e2`);
    await waitText(page, 'campaign-state', '^running', 60000);
    await waitText(page, 'campaign-events', 'resumed', 10000);
    out.events = await page.evaluate(() => [...document.querySelectorAll('#campaign-events li')].map((li) => li.textContent));
    await shot(page, 'campaign_resumed');
  } catch (e) { out.errors.push(String(e)); }
  await browser.close();
  console.log(JSON.stringify(out));
})();
"""


def test_the_page_shows_the_campaign_and_its_battery_and_link_pauses(tmp_path):
    need_browser()
    shots = os.environ.get("HIL_SCREENSHOTS")
    if shots:
        Path(shots).mkdir(parents=True, exist_ok=True)
        shots = str(Path(shots).resolve())
    port = free_port(socket.SOCK_DGRAM)
    with LabSim({**default_world(5, port), "operator": {"delay_s": 1.0}}) as sim:
        def low(name):
            sim.robots[name].set_low_battery()

        def full(name):
            sim.robots[name].battery_raw = BATTERY_FULL_RAW
        actions = {"lowbattery": low, "battery": full, "drop": lambda n: sim.robots[n].drop_link(),
                   "restore": lambda n: sim.robots[n].restore_link()}
        with ControlServer(actions) as ctrl, Server(tmp_path / "data", sim.lab_config(pose_port=port)) as srv:
            c = srv.client()
            r = c.post("/campaigns", json={"experiment": "real-robot", "runs": 4, "reset_by": "operator",
                                           "set": ["max_time_s=20"], "reset_speed_mps": 0.12})
            assert r.status_code == 201, r.text
            out = run_node(tmp_path, SCRIPT, [srv.url + "/", ctrl.url, shots or ""], timeout_s=400)
            print("browser:", out)
            c.post(f"/campaigns/{r.json()['id']}/stop")
    assert out["errors"] == [], out["errors"]
    assert "of 4" in out["running"]
    assert out["battery_state"].startswith("paused") and "low battery: e1" in out["battery_wait"]
    assert "lost link: e2" in out["link_wait"]
    ev = " | ".join(out["events"])
    assert "paused: low battery: e1" in ev and "paused: lost link: e2" in ev and "resumed" in ev


HEALTH_SCRIPT = r"""
(async () => {
  const [url, shots, exe, profile] = process.argv.slice(2);
  const browser = await launch(exe, profile);
  const out = { errors: [] };
  const rows = (page) => page.evaluate(() => [...document.querySelectorAll('#health tbody tr')].map((tr) => ({
    name: tr.dataset.robot, link: tr.dataset.link, cells: [...tr.cells].map((td) => td.textContent) })));
  const source = (page) => page.evaluate(() => document.getElementById('health-source').textContent);
  try {
    const page = await browser.newPage();
    page.on('pageerror', (e) => out.errors.push(String(e)));
    await page.goto(url);
    const waitSource = (re) => page.waitForFunction((r) => new RegExp(r).test(document.getElementById('health-source').textContent)
      && [...document.querySelectorAll('#health tbody tr')].every((tr) => tr.dataset.link === 'ok'), re, { timeout: 90000 });
    await waitSource('^\\(campaign \\d+: (reset|waiting)\\)$');     // between trials: the reset's robots
    out.reset_source = await source(page);
    out.reset_rows = await rows(page);
    if (shots) await page.screenshot({ path: `${shots}/campaign_health_reset.png`, fullPage: true });
    await waitSource('^\\(campaign \\d+, trial \\d+: trial\\)$');     // in a run's trial
    out.trial_source = await source(page);
    out.trial_rows = await rows(page);
    if (shots) await page.screenshot({ path: `${shots}/campaign_health_trial.png`, fullPage: true });
  } catch (e) { out.errors.push(String(e)); out.last_source = await source(browser.contexts()[0].pages()[0]).catch(() => null); }
  await browser.close();
  console.log(JSON.stringify(out));
})();
"""


def test_the_health_panel_shows_the_campaigns_robots_in_its_resets_and_trials(tmp_path):
    """While a campaign runs, the health panel shows its robots (link ok,
    battery, pose age) in the reset as in the run's trial, never "not connected"."""
    need_browser()
    shots = os.environ.get("HIL_SCREENSHOTS")
    if shots:
        Path(shots).mkdir(parents=True, exist_ok=True)
        shots = str(Path(shots).resolve())
    port = free_port(socket.SOCK_DGRAM)
    with LabSim({**default_world(5, port), "operator": {"delay_s": 1.0}}) as sim, \
            Server(tmp_path / "data", sim.lab_config(pose_port=port)) as srv:
        c = srv.client()
        r = c.post("/campaigns", json={"experiment": "real-robot", "runs": 3, "reset_by": "operator",
                                       "set": ["max_time_s=8"], "reset_speed_mps": 0.12, "record_rrd": False})
        assert r.status_code == 201, r.text
        out = run_node(tmp_path, HEALTH_SCRIPT, [srv.url + "/", shots or ""], timeout_s=300)
        print("browser:", out)
        c.post(f"/campaigns/{r.json()['id']}/stop")
    assert out["errors"] == [], out
    names = sorted(sim.robots)
    for phase in ("reset", "trial"):
        rows = out[f"{phase}_rows"]
        assert sorted(r["name"] for r in rows) == names
        for row in rows:
            assert row["link"] == "ok", row
            battery, pose_age = row["cells"][3], row["cells"][4]
            assert battery.endswith(" V"), row            # a battery reading, not "–"
            assert pose_age.endswith(" ms"), row          # tracked, not "not seen"
    assert out["reset_source"].startswith("(campaign ") and "not connected" not in out["reset_source"]
    assert all(r["cells"][7] in ("reset", "waiting") for r in out["reset_rows"]), out["reset_rows"]
