// The status page's campaign panel: the newest campaign (GET /campaigns, then
// GET /campaigns/{id} every second): runs done of total, the phase (reset,
// trial, waiting), what it waits for, the last results and its events.
(function () {
  const $ = (id) => document.getElementById(id);
  let current = null;

  function text(el, s) { el.textContent = s == null ? "" : String(s); }
  function cm(m) { return m == null ? "–" : (m * 100).toFixed(1); }

  function render(c) {
    $("campaign-col").hidden = false;
    text($("campaign-title"), `#${c.id} ${c.spec.experiment}, reset by ${c.spec.reset_by}`);
    const st = $("campaign-state");
    st.replaceChildren();
    const state = document.createElement("span");
    state.className = c.state;
    state.textContent = c.state;
    st.append(state, ` · runs ${c.runs_done} of ${c.runs_total}`,
              c.phase ? ` · phase: ${c.phase}` : "",
              c.current_run != null && c.state === "running" ? ` (run ${c.current_run + 1})` : "");
    const wait = [];
    if (c.reason) wait.push(c.reason);
    if (c.waiting_for) wait.push(`waiting for ${c.waiting_for}`);
    text($("campaign-wait"), wait.join(" · "));
    const tb = $("campaign-results").tBodies[0];
    tb.replaceChildren();
    for (const r of c.last_results || []) {
      const tr = tb.insertRow();
      for (const v of [r.run + 1, r.seed, r.delivered ? `delivered ${r.transport_time_s.toFixed(0)} s` : r.ended_by,
                       r.reset_s == null ? "–" : r.reset_s.toFixed(0), cm(r.reset_robots_max_error_m),
                       cm(r.reset_object_error_m)]) {
        tr.insertCell().textContent = v;
      }
    }
    const ul = $("campaign-events");
    ul.replaceChildren();
    for (const e of (c.events || []).slice(-12).reverse()) {
      const li = document.createElement("li");
      li.className = e.kind;
      li.textContent = `${new Date(e.wall_time * 1000).toLocaleTimeString()} ${e.text}`;
      ul.append(li);
    }
    $("campaign-pause").disabled = c.state !== "running";
    $("campaign-resume").disabled = c.state !== "paused";
    $("campaign-stop").disabled = c.state === "finished" || c.state === "stopped";
  }

  async function poll() {
    try {
      if (current == null) {
        const list = await fetch("/campaigns").then((r) => (r.ok ? r.json() : []));
        if (list.length) current = list[list.length - 1].id;
      }
      if (current != null) {
        const r = await fetch(`/campaigns/${current}`);
        if (r.ok) render(await r.json());
        const list = await fetch("/campaigns").then((r) => (r.ok ? r.json() : []));
        if (list.length && list[list.length - 1].id !== current) current = list[list.length - 1].id;
      }
    } catch (e) { /* the server restarting: try again */ }
    setTimeout(poll, 1000);
  }

  function control(what) {
    return async () => {
      if (current == null) return;
      const h = {};
      const tok = sessionStorage.getItem("hil-token");
      if (tok) h["Authorization"] = "Bearer " + tok;
      const r = await fetch(`/campaigns/${current}/${what}`, { method: "POST", headers: h });
      if (!r.ok) text($("message"), `campaign ${what}: ${(await r.json()).detail}`);
    };
  }
  $("campaign-pause").addEventListener("click", control("pause"));
  $("campaign-resume").addEventListener("click", control("resume"));
  $("campaign-stop").addEventListener("click", control("stop"));
  poll();
})();
