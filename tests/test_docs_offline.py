"""/docs and /redoc render with every non-loopback request refused (a lab PC
on an isolated mocap network), and every field of the trial request is
described in /openapi.json."""
from __future__ import annotations

from browser_util import need_browser, run_node, screenshot_dir
from test_server_util import Server

SCRIPT = r"""
(async () => {
  const [url, shot, exe, profile] = process.argv.slice(2);
  const browser = await launch(exe, profile);
  const out = { blocked: [], served: [] };
  try {
    // networking off: anything that is not loopback is aborted (and listed)
    await browser.route('**/*', (route) => {
      const u = new URL(route.request().url());
      if (u.hostname === '127.0.0.1' || u.hostname === 'localhost') { out.served.push(u.pathname); return route.continue(); }
      out.blocked.push(u.href); return route.abort('internetdisconnected');
    });
    const page = await browser.newPage();
    page.on('pageerror', (e) => { out.pageerror = String(e); });
    page.on('console', (m) => { if (m.type() === 'error') (out.console = out.console || []).push(m.text()); });
    await page.goto(url + '/docs');
    await page.waitForSelector('.opblock', { timeout: 30000 }).catch(() => {});
    out.swagger_ops = await page.locator('.opblock').count();
    out.swagger_has_trials = await page.locator('.opblock-summary-path', { hasText: '/trials' }).count();
    await page.screenshot({ path: shot, fullPage: false });
    const p2 = await browser.newPage();
    p2.on('pageerror', (e) => { out.pageerror = String(e); });
    await p2.goto(url + '/redoc');
    await p2.waitForSelector('[data-role="redoc-summary"], li[data-item-id]', { timeout: 30000 }).catch(() => {});
    out.redoc_items = await p2.locator('li[data-item-id]').count();
    out.redoc_text = (await p2.textContent('body')).includes('POST');
    await p2.screenshot({ path: shot.replace('.png', '-redoc.png') });
  } finally {
    await browser.close();
  }
  console.log(JSON.stringify(out));
})().catch((e) => { console.error(e); process.exit(1); });
"""


def test_docs_and_redoc_render_with_networking_off(tmp_path):
    need_browser()
    shot = screenshot_dir(tmp_path) / "docs-offline.png"
    with Server(tmp_path / "data") as srv:
        out = run_node(tmp_path, SCRIPT, [srv.url, str(shot)])
    print("browser:", {k: v for k, v in out.items() if k != "served"})
    assert out["blocked"] == [], out["blocked"]            # nothing asked beyond loopback
    assert "pageerror" not in out, out
    assert out["swagger_ops"] >= 10 and out["swagger_has_trials"] >= 1, out
    assert out["redoc_items"] >= 10 and out["redoc_text"], out
    assert any(p.startswith("/docs-assets/") for p in out["served"]), out


def _refs(schema: dict, schemas: dict, seen: set):
    """Every (model, field, property) reachable from ``schema``."""
    ref = schema.get("$ref")
    if ref:
        name = ref.rsplit("/", 1)[1]
        if name in seen:
            return
        seen.add(name)
        for field, prop in schemas[name].get("properties", {}).items():
            yield name, field, prop
            yield from _refs(prop, schemas, seen)
        return
    for key in ("anyOf", "oneOf", "allOf"):
        for sub in schema.get(key, []):
            yield from _refs(sub, schemas, seen)
    for key in ("items", "additionalProperties"):
        if isinstance(schema.get(key), dict):
            yield from _refs(schema[key], schemas, seen)


def test_every_trial_request_field_is_described(tmp_path):
    with Server(tmp_path / "data") as srv:
        doc = srv.client().get("/openapi.json").json()
    body = doc["paths"]["/trials"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    fields = list(_refs(body, doc["components"]["schemas"], set()))
    top = [f for m, f, _ in fields if m == "TrialRequest"]
    assert len(top) >= 18, top
    missing = [f"{m}.{f}" for m, f, p in fields if not (p.get("description") or "").strip()]
    assert missing == [], missing
