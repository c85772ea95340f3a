"""The status page as a new user meets it (headless Chromium, a real server, a
fallback trial): the configured goal drawn while idle, "Stop trial" only while
a trial runs, the e-stop saying what it stopped, the robots' dots idle once the
trial is over, heading marks, labels clear of each other when robots bunch,
the trials list with dates.  Screenshots during and after the trial."""
from __future__ import annotations

from browser_util import need_browser, run_node, screenshot_dir
from test_server_util import Server, wait_ended

GOAL = [0.55, -0.35]

SCRIPT = r"""
(async () => {
  const [url, shots, exe, profile] = process.argv.slice(2);
  const browser = await launch(exe, profile);
  const out = {};
  try {
    const page = await browser.newPage();
    page.on('pageerror', (e) => { out.pageerror = String(e); });
    await page.goto(url);
    await page.waitForFunction(() => document.querySelectorAll('#scenario option').length > 0);
    await page.waitForFunction(() => window.grfView.drawnGoal != null, null, { timeout: 10000 }).catch(() => {});
    out.idle_goal = await page.evaluate(() => window.grfView.drawnGoal);
    out.stop_visible_idle = await page.isVisible('#stop');
    // e-stop with nothing running
    await page.click('#estop');
    await page.waitForFunction(() => /E-STOP sent/.test(document.getElementById('message').textContent));
    out.estop_idle = await page.textContent('#message');
    // heading mark: a robot facing +x has dark pixels right of its rim, none above it
    out.heading = await page.evaluate(() => {
      const c = document.createElement('canvas'); c.width = c.height = 60; const g = c.getContext('2d');
      const dark = (x, y) => { const d = g.getImageData(x, y, 1, 1).data; return d[3] > 0 && d[0] + d[1] + d[2] < 200; };
      robotSymbol(g, 30, 30, 10, 'searching', 0);
      const east = dark(44, 30), north = dark(30, 16);
      g.clearRect(0, 0, 60, 60); robotSymbol(g, 30, 30, 10, 'searching', Math.PI / 2);
      return { east, north, north_after_turn: dark(30, 16), east_after_turn: dark(44, 30) };
    });
    // labels of 6 robots bunched within 4 px: no two overlap
    out.label_overlaps = await page.evaluate(() => {
      const g = document.createElement('canvas').getContext('2d');
      const items = [...Array(6).keys()].map((i) => ({ text: 'e' + (i + 1), x: 100 + (i % 3) * 2, y: 100 + Math.floor(i / 3) * 2 }));
      const placed = placeLabels(g, items, 6);
      let n = 0;
      for (let i = 0; i < placed.length; i++) for (let j = i + 1; j < placed.length; j++) {
        const a = placed[i].box, b = placed[j].box;
        if (a[0] < b[2] && b[0] < a[2] && a[1] < b[3] && b[1] < a[3]) n++;
      }
      return n;
    }).catch((e) => String(e));
    // a trial from the form
    await page.click('.tab[data-view="new"]');
    await page.fill('#robots', '5');
    await page.fill('#speed', '1');
    await page.click('#start');
    await page.waitForFunction(() => window.grfView.ticks >= 5, null, { timeout: 60000 });
    out.trial = await page.evaluate(() => window.grfView.trial);
    out.stop_visible_running = await page.isVisible('#stop');
    out.yaws = await page.evaluate(() => (window.grfView.last.yaws || []).length);
    out.roles_running = await page.evaluate(() => window.grfView.drawnRoles);
    await page.screenshot({ path: shots + '/status-during-trial.png' });
    await page.click('#estop');
    await page.waitForFunction(() => /e-stopped/.test(document.getElementById('message').textContent), null, { timeout: 10000 }).catch(() => {});
    out.estop_running = await page.textContent('#message');
    await page.waitForFunction(() => !window.grfView.last && window.grfView.ended, null, { timeout: 15000 }).catch(() => {});
    await page.waitForTimeout(500);
    out.roles_after = await page.evaluate(() => window.grfView.drawnRoles);
    out.stop_visible_after = await page.isVisible('#stop');
    out.status_after = await page.textContent('#status');
    out.goal_after = await page.evaluate(() => window.grfView.drawnGoal);
    await page.screenshot({ path: shots + '/status-after-trial.png' });
    await page.click('.tab[data-view="trials"]');
    await page.waitForFunction(() => [...document.querySelectorAll('#trials li')].some((li) => li.dataset.state === 'estopped' && /ended/.test(li.textContent)), null, { timeout: 15000 }).catch(() => {});
    out.listed = await page.textContent('#trials li');
  } finally {
    await browser.close();
  }
  console.log(JSON.stringify(out));
})().catch((e) => { console.error(e); process.exit(1); });
"""


def test_status_page_idle_running_and_after_a_trial(tmp_path):
    need_browser()
    shots = screenshot_dir(tmp_path)
    cfg = {"arena": {"width_m": 2.0, "height_m": 2.0, "goal": GOAL}}
    with Server(tmp_path / "data", config=cfg) as srv:
        out = run_node(tmp_path, SCRIPT, [srv.url + "/", str(shots)])
        print("browser:", out)
        st = wait_ended(srv.client(), out["trial"], 20)
    assert "pageerror" not in out, out
    assert out["idle_goal"] == GOAL, out                         # the configured goal, while idle
    assert out["stop_visible_idle"] is False and out["stop_visible_after"] is False, out
    assert out["stop_visible_running"] is True, out
    assert "none" not in out["estop_idle"] and "no trial or calibration was running" in out["estop_idle"], out
    assert f"trial #{out['trial']} e-stopped" in out["estop_running"], out
    assert out["heading"] == {"east": True, "north": False, "north_after_turn": True, "east_after_turn": False}, out
    assert out["label_overlaps"] == 0, out
    assert out["yaws"] == 5, out
    assert set(out["roles_running"]) - {"idle"}, out             # a running trial's roles
    assert out["roles_after"] and set(out["roles_after"]) == {"idle"}, out   # not "searching" any more
    assert f"trial {out['trial']} estopped" in out["status_after"], out
    assert out["goal_after"] is not None, out
    assert "created" in out["listed"] and "ended" in out["listed"], out
    assert st["state"] == "estopped"


IDLE_SCRIPT = r"""
(async () => {
  const [url, exe, profile] = process.argv.slice(2);
  const browser = await launch(exe, profile);
  const out = {};
  try {
    const page = await browser.newPage();
    page.on('pageerror', (e) => { out.pageerror = String(e); });
    await page.goto(url);
    await page.waitForFunction(() => window.grfView.drawnGoal != null, null, { timeout: 15000 }).catch(() => {});
    out.idle_goal = await page.evaluate(() => window.grfView.drawnGoal || null);
    out.stop_visible_idle = await page.isVisible('#stop');
  } finally {
    await browser.close();
  }
  console.log(JSON.stringify(out));
})().catch((e) => { console.error(e); process.exit(1); });
"""


def test_fresh_server_draws_the_scenario_goal_while_idle(tmp_path):
    """No lab file, no trial yet: the goal a trial of the chosen scenario will push to."""
    need_browser()
    with Server(tmp_path / "data") as srv:
        c = srv.client()
        sc = c.get("/scenarios/real-robot").json()
        assert c.get("/scenarios/no-such-scenario").status_code == 404
        out = run_node(tmp_path, IDLE_SCRIPT, [srv.url + "/"])
    print("browser:", out)
    assert "pageerror" not in out, out
    assert sc["goals"] and out["idle_goal"] == sc["goals"][0], (out, sc)
    assert out["stop_visible_idle"] is False, out
