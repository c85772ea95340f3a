// GRF server status page: the arena live over the WebSocket (with its legend and
// plots), robot health, trial controls for every mode, the trial list, e-stop.
"use strict";
const $ = (id) => document.getElementById(id);
const view = {
  arena: [2, 2], obstacles: [], idle: null, last: null, trial: null, ticks: 0,
  series: { trial: null, t: [], dist: [], speed: [] }, health: null, healthAt: 0, healthCount: 0,
  liveRerun: {}, mode: "live",
};
window.grfView = view;   // for tests and the curious

// ----------------------------------------------------------------- symbols
// What each robot does (TrialRunner._roles); older servers send only states.
const ROLES = {
  pushing:   { fill: "#28c83c", label: "pushing the object" },
  circling:  { fill: "#ffc800", label: "circling (sees the object)" },
  searching: { fill: "#508cff", label: "searching" },
  held:      { hollow: "#666", label: "held still (pose stale / not tracked)" },
  idle:      { hollow: "#508cff", label: "no trial: tracked pose (standby)" },
  failed:    { fill: "#555", cross: "#fff", label: "failed (stopped for good)" },
  lost:      { fill: "#ff00ff", ring: "#800080", label: "link lost" },
};
const FROM_STATE = { touching: "pushing", sees_object: "circling", searching: "searching", dead: "failed", lost: "lost" };
const LEGEND = [
  ...Object.entries(ROLES).map(([k, r]) => ({ key: k, label: r.label, draw: (g, x, y, s) => robotSymbol(g, x, y, s, k) })),
  { key: "object", label: "object (tracked pose)", draw: (g, x, y, s) => { g.fillStyle = "rgba(255,120,0,0.6)"; g.strokeStyle = "#c85a00"; g.fillRect(x - s, y - s * 0.6, 2 * s, 1.2 * s); g.strokeRect(x - s, y - s * 0.6, 2 * s, 1.2 * s); } },
  { key: "goal", label: "goal (current)", draw: (g, x, y, s) => goalSymbol(g, x, y, s) },
  { key: "waypoint", label: "waypoint (numbered)", draw: (g, x, y, s) => waypointSymbol(g, x, y, s * 0.8, 1) },
  { key: "obstacle", label: "obstacle", draw: (g, x, y, s) => { g.fillStyle = "#5a5a5a"; g.fillRect(x - s, y - s, 2 * s, 2 * s); } },
  { key: "arena", label: "arena walls", draw: (g, x, y, s) => { g.strokeStyle = "#999"; g.lineWidth = 2; g.strokeRect(x - s, y - s, 2 * s, 2 * s); } },
];

function robotSymbol(g, x, y, r, role, yaw) {
  const st = ROLES[role] || ROLES.searching;
  g.beginPath(); g.arc(x, y, r, 0, 2 * Math.PI);
  if (st.hollow) { g.fillStyle = "#fff"; g.fill(); g.lineWidth = Math.max(2, r / 3); g.strokeStyle = st.hollow; g.stroke(); }
  else { g.fillStyle = st.fill; g.fill(); }
  if (st.ring) { g.beginPath(); g.arc(x, y, r * 1.45, 0, 2 * Math.PI); g.lineWidth = 2; g.strokeStyle = st.ring; g.setLineDash([3, 2]); g.stroke(); g.setLineDash([]); }
  if (st.cross) {
    const d = r * 0.6; g.strokeStyle = st.cross; g.lineWidth = 2; g.beginPath();
    g.moveTo(x - d, y - d); g.lineTo(x + d, y + d); g.moveTo(x + d, y - d); g.lineTo(x - d, y + d); g.stroke();
  }
  if (Number.isFinite(yaw)) headingMark(g, x, y, r, yaw);
}
// The robot's heading: a dark line from the centre past the rim (canvas y points down).
function headingMark(g, x, y, r, yaw) {
  const c = Math.cos(yaw), s = -Math.sin(yaw);
  g.strokeStyle = "#111"; g.lineWidth = Math.max(1.5, r / 4); g.beginPath();
  g.moveTo(x, y); g.lineTo(x + c * r * 1.6, y + s * r * 1.6); g.stroke();
}
// Name labels placed clear of each other: each tries 8 spots around its robot
// and takes the first that overlaps no label placed before it.
function placeLabels(g, items, r) {
  const boxes = [], out = [];
  const spots = [[1, -1], [1, 1], [-1, -1], [-1, 1], [1, 0], [-1, 0], [0, -1.6], [0, 1.6]];
  g.font = "10px sans-serif";
  for (const it of items) {
    const w = g.measureText(it.text).width, h = 10;
    let best = null;
    for (let ring = 1; ring <= 3 && !best; ring++) {
      for (const [dx, dy] of spots) {
        const bx = it.x + dx * (r + 3) * ring - (dx < 0 ? w : dx === 0 ? w / 2 : 0);
        const by = it.y + dy * (r + 3) * ring - (dy < 0 ? 0 : -h) - (dy === 0 ? -h / 2 : 0);
        const box = [bx, by - h, bx + w, by];
        if (!boxes.some((b) => box[0] < b[2] && b[0] < box[2] && box[1] < b[3] && b[1] < box[3])) { best = box; break; }
      }
    }
    if (!best) best = [it.x + r + 3, it.y - r - 3 - h, it.x + r + 3 + w, it.y - r - 3];
    boxes.push(best); out.push({ text: it.text, box: best });
    g.fillStyle = "rgba(255,255,255,0.75)"; g.fillRect(best[0] - 1, best[1] - 1, w + 2, h + 3);
    g.fillStyle = "#222"; g.fillText(it.text, best[0], best[3]);
  }
  return out;
}
function goalSymbol(g, x, y, r) {
  g.fillStyle = "rgba(255,60,60,0.30)"; g.beginPath(); g.arc(x, y, r, 0, 2 * Math.PI); g.fill();
  g.strokeStyle = "#d22"; g.lineWidth = 2; g.beginPath(); g.arc(x, y, r, 0, 2 * Math.PI); g.stroke();
  g.beginPath(); g.moveTo(x - r * 0.4, y); g.lineTo(x + r * 0.4, y); g.moveTo(x, y - r * 0.4); g.lineTo(x, y + r * 0.4); g.stroke();
}
function waypointSymbol(g, x, y, r, n) {
  g.strokeStyle = "#b00"; g.lineWidth = 2; g.beginPath();
  g.moveTo(x - r, y - r); g.lineTo(x + r, y + r); g.moveTo(x + r, y - r); g.lineTo(x - r, y + r); g.stroke();
  g.fillStyle = "#b00"; g.font = "11px sans-serif"; g.fillText(String(n), x + r + 2, y - r);
}

function buildLegend() {
  const ul = $("legend"); ul.innerHTML = "";
  for (const e of LEGEND) {
    const li = document.createElement("li"); li.dataset.key = e.key;
    const c = document.createElement("canvas"); c.width = 26; c.height = 22;
    e.draw(c.getContext("2d"), 13, 11, 7);
    li.appendChild(c); li.appendChild(document.createTextNode(e.label)); ul.appendChild(li);
  }
}

// ---------------------------------------------------------------- geometry
function outlineOf(shape, size, vertices) {
  let v;
  const reg = (n, r, ph) => [...Array(n).keys()].map((k) => [r * Math.cos(ph + 2 * Math.PI * k / n), r * Math.sin(ph + 2 * Math.PI * k / n)]);
  const s = Array.isArray(size) ? size : [size];
  if (shape === "rectangle") { const [w, h] = s; v = [[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]]; }
  else if (shape === "octagon") v = reg(8, s[0], Math.PI / 8);
  else if (shape === "triangle") v = reg(3, s[0], Math.PI / 2);
  else v = (vertices || []).map((p) => [p[0], p[1]]);
  if (v.length < 3) return null;
  // centre on the area centroid, as hil.model.ObjectSpec does
  let a = 0, cx = 0, cy = 0;
  v.forEach(([x0, y0], i) => { const [x1, y1] = v[(i + 1) % v.length]; const c = x0 * y1 - x1 * y0; a += c; cx += (x0 + x1) * c; cy += (y0 + y1) * c; });
  if (Math.abs(a) < 1e-12) return v;
  cx /= 3 * a; cy /= 3 * a;
  return v.map(([x, y]) => [x - cx, y - cy]);
}
function transform(outline, [px, py, yaw]) {
  const c = Math.cos(yaw), s = Math.sin(yaw);
  return outline.map(([x, y]) => [px + c * x - s * y, py + s * x + c * y]);
}

// ------------------------------------------------------------------ arena
function draw() {
  const c = $("arena"), g = c.getContext("2d");
  const [w, h] = view.arena;
  const s = Math.min(c.width / w, c.height / h) * 0.95;
  const X = (x) => c.width / 2 + x * s, Y = (y) => c.height / 2 - y * s;
  g.clearRect(0, 0, c.width, c.height);
  g.strokeStyle = "#999"; g.lineWidth = 2;
  g.strokeRect(X(-w / 2), Y(h / 2), w * s, h * s);
  const m = view.last, idle = view.idle;
  const scene = (m && m.scene) || idle || {};
  const poly = (pts) => { g.beginPath(); pts.forEach(([x, y], i) => (i ? g.lineTo(X(x), Y(y)) : g.moveTo(X(x), Y(y)))); g.closePath(); };
  g.fillStyle = "#5a5a5a";
  for (const o of scene.obstacles || []) { poly(o); g.fill(); }
  const wps = scene.waypoints || [];
  if (wps.length > 1) wps.forEach(([x, y], i) => waypointSymbol(g, X(x), Y(y), 6, i + 1));
  // idle: the goal typed in the form, else the configured one, else the chosen scenario's
  const sg = view.scenarioGoals && view.scenarioGoals[0];
  const goal = (m && m.goal) || formGoal() || (wps.length ? wps[0] : null) || sg || (view.ended && view.ended.goal);
  view.drawnGoal = goal || null;
  if (goal) goalSymbol(g, X(goal[0]), Y(goal[1]), 0.1 * s);
  // no trial: where the pose source sees the robots and the object (standby health)
  const hs = !m && view.health && view.health.source === "standby"
    && (view.health.robots || []).some((r) => r.pose) ? view.health : null;
  let outline = m ? m.outline : (view.ended && view.ended.outline) || (idle && idle.outline);
  if (hs && hs.object_pose && view.idleBase) outline = transform(view.idleBase, hs.object_pose);
  if (outline) {
    g.fillStyle = "rgba(255,120,0,0.6)"; g.strokeStyle = "#c85a00"; g.lineWidth = 1.5;
    poly(outline); g.fill(); g.stroke();
  }
  const rr = Math.max(4, 0.035 * s), labels = [];
  view.drawnRoles = [];
  if (hs) {
    for (const r of hs.robots || []) {
      if (!r.pose) continue;
      const role = r.link === "ok" || r.link === "none" ? "idle" : "lost";
      robotSymbol(g, X(r.pose[0]), Y(r.pose[1]), rr, role, r.pose[2]);
      view.drawnRoles.push(role);
      labels.push({ text: r.name, x: X(r.pose[0]), y: Y(r.pose[1]) });
    }
  } else if (!m && view.ended) {
    // the trial is over: its robots where it left them, no longer searching or pushing
    const e = view.ended, names = (e.scene && e.scene.robot_names) || [];
    (e.robots || []).forEach(([x, y], i) => {
      robotSymbol(g, X(x), Y(y), rr, "idle", (e.yaws || [])[i]);
      view.drawnRoles.push("idle");
      labels.push({ text: names[i] || `r${i}`, x: X(x), y: Y(y) });
    });
  }
  if (m) {
    const roles = m.roles || (m.states || []).map((st) => FROM_STATE[st] || "searching");
    const names = (m.scene && m.scene.robot_names) || [];
    (m.robots || []).forEach(([x, y], i) => {
      robotSymbol(g, X(x), Y(y), rr, roles[i], (m.yaws || [])[i]);
      view.drawnRoles.push(roles[i]);
      labels.push({ text: names[i] || `r${i}`, x: X(x), y: Y(y) });
    });
  }
  view.labels = placeLabels(g, labels, rr);
}
function formGoal() {
  const gx = $("goal-x"), gy = $("goal-y");
  return gx && gy && gx.value !== "" && gy.value !== "" ? [+gx.value, +gy.value] : null;
}
const FINAL = ["finished", "stopped", "estopped", "failed", "aborted"];
// The trial on the page has ended: its robots are drawn idle where it left
// them, the status says how it ended, and "Stop trial" goes away.
function trialEnded(id, state) {
  if (id !== view.trial) return;
  if (view.last && view.last.trial === id) { view.ended = Object.assign({}, view.last, { state }); view.last = null; }
  else if (!view.ended || view.ended.trial !== id) view.ended = { trial: id, state };
  else view.ended.state = state;
  view.running = false;
  showStatus(); showStop(); draw();
}
function showStop() { $("stop").hidden = !(view.running && view.trial != null); }

// ------------------------------------------------------------------ plots
function plot(canvasId, ts, ys, colour, unit) {
  const c = $(canvasId), g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  const L = 38, R = 6, T = 6, B = 16, W = c.width - L - R, H = c.height - T - B;
  g.strokeStyle = "#bbb"; g.lineWidth = 1; g.strokeRect(L, T, W, H);
  g.fillStyle = "#555"; g.font = "10px sans-serif";
  if (!ts.length) { g.fillText("no trial running", L + 8, T + H / 2); return; }
  const t0 = ts[0], t1 = Math.max(ts[ts.length - 1], t0 + 1);
  const finite = ys.filter(Number.isFinite);
  const y1 = Math.max(1e-6, ...finite) * 1.05, y0 = Math.min(0, ...finite);
  const X = (t) => L + (t - t0) / (t1 - t0) * W, Y = (y) => T + H - (y - y0) / (y1 - y0) * H;
  g.fillText(y1.toFixed(y1 < 1 ? 2 : 0), 2, T + 8); g.fillText(y0.toFixed(0), 2, T + H);
  g.fillText(`${t0.toFixed(0)} s`, L, c.height - 3); g.fillText(`${t1.toFixed(0)} s`, L + W - 24, c.height - 3);
  g.strokeStyle = colour; g.lineWidth = 1.5; g.beginPath();
  let started = false;
  ts.forEach((t, i) => { if (!Number.isFinite(ys[i])) return; if (started) g.lineTo(X(t), Y(ys[i])); else { g.moveTo(X(t), Y(ys[i])); started = true; } });
  g.stroke();
  const last = finite[finite.length - 1];
  if (last !== undefined) { g.fillStyle = colour; g.fillText(`${last.toFixed(unit === "m" ? 3 : 1)} ${unit}`, L + W - 60, T + 12); }
}
function addToSeries(m) {
  const S = view.series;
  if (S.trial !== m.trial) { S.trial = m.trial; S.t = []; S.dist = []; S.speed = []; S.prev = null; }
  if (S.t.length && m.t <= S.t[S.t.length - 1]) return;
  let v = NaN;
  if (S.prev && m.object && m.t > S.prev.t) v = Math.hypot(m.object[0] - S.prev.o[0], m.object[1] - S.prev.o[1]) / (m.t - S.prev.t) * 1000;
  if (m.object) S.prev = { t: m.t, o: m.object };
  S.t.push(m.t); S.dist.push(m.distance_to_goal_m == null ? NaN : m.distance_to_goal_m); S.speed.push(v);
  if (S.t.length > 5000) { S.t.shift(); S.dist.shift(); S.speed.shift(); }
}
function drawPlots() {
  const S = view.series;
  plot("plot-dist", S.t, S.dist, "#c22", "m");
  plot("plot-speed", S.t, S.speed, "#2261c2", "mm/s");
}

// ----------------------------------------------------------------- health
const fmt = (v, d = 1, unit = "") => (v == null || !Number.isFinite(v) ? "–" : v.toFixed(d) + unit);
function showHealth(m) {
  view.health = m; view.healthAt = performance.now(); view.healthCount += 1;
  if (m.error && !m.robots) { $("health-error").textContent = m.error; return; }
  $("health-source").textContent = m.source === "trial" ? `(trial ${m.trial})`
    : m.source === "campaign" ? `(campaign ${m.campaign}${m.trial ? ", trial " + m.trial : ""}${m.phase ? ": " + m.phase : ""})`
    : m.source === "standby" ? "(standby: links open, no trial)" : "(not connected)";
  const tb = $("health").tBodies[0];
  tb.innerHTML = "";
  for (const r of m.robots || []) {
    const tr = document.createElement("tr");
    tr.dataset.robot = r.name; tr.dataset.link = r.link;
    const cells = [
      r.name, r.link + (r.estopped ? " (e-stopped)" : ""),
      fmt(r.latency_ms, 1, " ms"),
      r.battery_v == null ? "–" : `${r.battery_v.toFixed(2)} V${r.battery_low ? " LOW" : ""}`,
      r.pose_age_s == null ? "not seen" : fmt(r.pose_age_s * 1000, 0, " ms"),
      `${r.tracking}`,
      r.speeds ? `${r.speeds[0]} / ${r.speeds[1]}` : "–",
      r.trial_state || (r.in_trial ? "" : "idle"),
    ];
    cells.forEach((text, i) => {
      const td = document.createElement("td"); td.textContent = text;
      if (i === 1) td.className = "link";
      if (i === 3 && r.battery_low) td.className = "warn";
      if (i === 4 && (r.pose_age_s == null || r.pose_age_s > 0.5)) td.className = "warn";
      tr.appendChild(td);
    });
    if (r.last_error && r.link !== "ok") tr.title = r.last_error;
    if (r.extra) tr.title = (tr.title ? tr.title + "\n" : "") + Object.entries(r.extra).map(([k, v]) => `${k}: ${v}`).join(", ");
    tb.appendChild(tr);
  }
  const p = m.pose_source || {};
  const ps = $("pose-source");
  ps.textContent = p.kind === "none" || !p.kind ? "pose source: none configured"
    : `pose source ${p.kind}: ${fmt(p.rate_hz, 1, " frames/s")}, last frame ${fmt(p.last_frame_age_ms, 0, " ms")} ago` +
      (p.latency_ms != null ? `, latency ${fmt(p.latency_ms, 1, " ms")}` : "") +
      (p.rejected_datagrams ? `, ${p.rejected_datagrams} datagrams rejected` : "");
  ps.className = p.kind && p.kind !== "none" && (p.last_frame_age_ms == null || p.last_frame_age_ms > 500) ? "warn" : "";
  $("health-error").textContent = m.error || "";
  if (!view.last && m.source === "standby") draw();
  for (const [id, url] of Object.entries(m.live_rerun || {})) view.liveRerun[id] = url;
  showLiveRerun();
}

function showLiveRerun() {
  const url = view.trial != null ? view.liveRerun[view.trial] : null;
  $("live-rerun").hidden = !url;
  if (url) $("live-rerun-cmd").textContent = `rerun --connect ${url}`;
}

// ----------------------------------------------------------------- status
function showStatus() {
  const m = view.last;
  const e = view.ended;
  $("status").textContent = m
    ? `trial ${m.trial} (${m.mode}) t=${m.t.toFixed(1)} s, ${m.distance_to_goal_m == null ? "?" : m.distance_to_goal_m.toFixed(2)} m to goal${m.delivered ? ", delivered" : ""}`
    : e && e.state ? `no trial running (trial ${e.trial} ${e.state}${e.t != null ? ` at t=${e.t.toFixed(1)} s` : ""})`
    : "no trial running";
}

function headers(extra) {
  const h = Object.assign({ "Content-Type": "application/json" }, extra || {});
  const tok = $("token").value || sessionStorage.getItem("hil-token");
  if (tok) { h["Authorization"] = "Bearer " + tok; sessionStorage.setItem("hil-token", tok); }
  return h;
}
async function api(method, path, body, raw) {
  const r = await fetch(path, { method, headers: headers(raw ? { "Content-Type": "text/csv" } : null),
                                body: raw ? body : body === undefined ? undefined : JSON.stringify(body) });
  const data = await r.json().catch(() => ({}));
  if (!r.ok) { $("message").textContent = `${method} ${path}: ${r.status} ${data.detail || ""}`; throw new Error(data.detail); }
  $("message").textContent = "";
  return data;
}
const getJSON = (p) => fetch(p).then((r) => (r.ok ? r.json() : Promise.reject(new Error(`${p}: ${r.status}`))));

// --------------------------------------------------------------- websocket
function connect() {
  // A browser cannot set headers on a WebSocket: the token rides as a subprotocol (the server picks "hil").
  const tok = $("token").value || sessionStorage.getItem("hil-token");
  const ws = new WebSocket((location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws?health=1",
                           tok ? ["hil", "hil-token." + tok] : undefined);
  ws.onopen = () => { $("conn").dataset.state = "open"; $("conn").textContent = "live"; };
  ws.onmessage = (ev) => {
    const m = JSON.parse(ev.data);
    if (m.type === "hello") {
      if (m.arena) view.arena = [m.arena.width_m, m.arena.height_m];
      if (m.active.length) { view.trial = m.active[m.active.length - 1].id; view.running = true; showStop(); }
    } else if (m.type === "tick") {
      if (m.arena) view.arena = m.arena;
      if (view.ended && view.ended.trial === m.trial) return;   // a late tick of an ended trial
      view.last = m; view.trial = m.trial; view.ticks += 1; view.running = true; view.ended = null; showStop();
      addToSeries(m); showStatus(); draw(); drawPlots(); showLiveRerun();
    } else if (m.type === "health") {
      showHealth(m);
    } else if (m.type === "live") {
      view.liveRerun[m.trial] = m.live_rerun_url; showLiveRerun();
    } else if (m.type === "state") {
      refreshTrials();
      if (m.trial === view.trial) $("status").dataset.state = m.state;
      if (["starting", "running"].includes(m.state) && m.trial === view.trial) { view.running = true; showStop(); }
      if (FINAL.includes(m.state)) {
        delete view.liveRerun[m.trial]; showLiveRerun(); trialEnded(m.trial, m.state);
      }
    }
  };
  ws.onclose = () => { $("conn").dataset.state = "closed"; $("conn").textContent = "reconnecting…"; setTimeout(connect, 1000); };
}

// -------------------------------------------------------------- idle scene
async function loadIdleScene() {
  try {
    const cfg = await getJSON("/config");
    const a = cfg.arena || {};
    view.arena = [a.width_m || 2, a.height_m || 2];
    const o = (cfg.objects || [])[0];
    const base = o ? outlineOf(o.shape, o.size, o.vertices) : null;
    view.idleBase = base;
    view.idle = {
      obstacles: a.obstacles || [],
      waypoints: a.waypoints && a.waypoints.length ? a.waypoints : a.goal ? [a.goal] : [],
      outline: base ? transform(base, o.pose || [0, 0, 0]) : null,
    };
    draw();
  } catch (e) { /* server restarting */ }
}

async function loadScenarioGoal() {
  try {
    const sc = await getJSON(`/scenarios/${encodeURIComponent($("scenario").value)}`);
    view.scenarioGoals = sc.goals;
  } catch (e) { view.scenarioGoals = null; }
  if (!view.last) draw();
}

// ------------------------------------------------------------------ trials
async function refreshTrials() {
  try {
    const ts = await getJSON("/trials?limit=20");
    $("trials").innerHTML = "";
    for (const t of ts) {
      const li = document.createElement("li");
      const run = t.campaign_id != null ? ` campaign ${t.campaign_id} run ${t.campaign_run + 1}` : "";
      li.textContent = `#${t.id} ${t.mode}${run} ${t.state}${t.ended_by ? " (" + t.ended_by + ")" : ""}`;
      li.dataset.state = t.state; li.dataset.id = t.id;
      const when = document.createElement("span"); when.className = "when";
      when.textContent = trialTimes(t); li.appendChild(when);
      const final = FINAL.includes(t.state);
      if (final && t.id === view.trial && (view.running || view.last)) trialEnded(t.id, t.state);
      if (final) {
        const b = document.createElement("button"); b.textContent = "replay"; b.type = "button";
        b.onclick = () => chooseReplayOf(t.id);
        li.appendChild(b);
        for (const [f, label] of [["poses.csv", "poses"], ["recording.rrd", ".rrd"]]) {
          const a = document.createElement("a"); a.href = `/trials/${t.id}/${f}`; a.textContent = label; li.appendChild(a);
        }
      }
      $("trials").appendChild(li);
    }
    const sel = $("replay-of"), keep = sel.value;
    sel.innerHTML = "";
    for (const t of ts.filter((t) => ["finished", "stopped", "estopped"].includes(t.state))) {
      const o = document.createElement("option"); o.value = t.id; o.textContent = `#${t.id} ${t.mode} (${t.ended_by || t.state})`; sel.appendChild(o);
    }
    if (keep) sel.value = keep;
  } catch (e) { /* server restarting */ }
}

// "created 24 Dec 12:51:03, ended 12:51:40 (37 s)": local time, the date once
function trialTimes(t) {
  const d = (s) => (s == null ? null : new Date(s * 1000));
  const c = d(t.created_at), e = d(t.ended_at);
  if (!c) return "";
  const day = (x) => x.toLocaleDateString(undefined, { day: "numeric", month: "short", year: "numeric" });
  const time = (x) => x.toLocaleTimeString(undefined, { hour12: false });
  let out = ` created ${day(c)} ${time(c)}`;
  if (e) out += `, ended ${day(e) === day(c) ? "" : day(e) + " "}${time(e)} (${Math.round((t.ended_at - (t.started_at || t.created_at)))} s)`;
  return out;
}

async function refreshRecordings(pick) {
  try {
    const names = await getJSON("/recordings");
    const sel = $("recording"), keep = pick || sel.value;
    sel.innerHTML = "";
    for (const n of names) { const o = document.createElement("option"); o.value = o.textContent = n; sel.appendChild(o); }
    if (keep && names.includes(keep)) sel.value = keep;
  } catch (e) { /* none yet */ }
}

// The replay's body map as the user gives it (YAML or JSON text; empty: null).
// JSON, a YAML flow mapping ({Robot1: r0, Box: object}) or "name: role" lines
// (# comments, quotes); anything else is an Error naming the line.
function parseBodyMap(text) {
  const src = (text || "").replace(/^\uFEFF/, "").trim();
  if (!src) return null;
  const unq = (v) => { v = v.trim(); const q = v[0]; return (q === '"' || q === "'") && v.endsWith(q) && v.length > 1 ? v.slice(1, -1) : v; };
  let map;
  try { map = JSON.parse(src); } catch (e) { map = undefined; }
  if (map === undefined) {
    map = {};
    let body = src;
    const flow = body.startsWith("{") && body.endsWith("}");
    const items = flow ? body.slice(1, -1).split(",") : body.split(/\r?\n/);
    items.forEach((raw, i) => {
      const line = raw.replace(/\s+#.*$|^#.*$/, "").trim();
      if (!line || line === "---") return;
      const m = line.match(/^("[^"]*"|'[^']*'|[^:]+?)\s*:\s*(.+)$/);
      if (!m) throw new Error(`body map ${flow ? "entry" : "line"} ${i + 1}: "${line}" is not "recorded body: role"`);
      const k = unq(m[1]);
      if (Object.prototype.hasOwnProperty.call(map, k)) throw new Error(`body map: "${k}" given twice`);
      map[k] = unq(m[2]);
    });
  }
  if (map === null || typeof map !== "object" || Array.isArray(map)) throw new Error("body map: give a mapping of recorded body → robot name or object");
  const keys = Object.keys(map);
  if (!keys.length) throw new Error("body map: empty");
  for (const k of keys) {
    if (typeof map[k] !== "string" || !map[k]) throw new Error(`body map: "${k}" must map to a robot name or object`);
  }
  return map;
}

async function showBodyMap() {
  const box = $("body-map");
  try {
    let bodies = null, robots = [];
    let given = null;
    try { given = parseBodyMap($("body-map-text").value); } catch (e) { box.textContent = e.message; box.dataset.error = "1"; return; }
    delete box.dataset.error;
    if (given) {
      box.textContent = "";
      const h = document.createElement("div"); h.textContent = "body map given (rigid body → role):"; box.appendChild(h);
      for (const [b, role] of Object.entries(given)) {
        const d = document.createElement("div"); d.dataset.body = b;
        d.textContent = role === "object" ? `${b} → the object` : `${b} → robot ${role}`;
        box.appendChild(d);
      }
      if (!Object.values(given).includes("object")) { const d = document.createElement("div"); d.className = "warn"; d.textContent = "no body mapped to 'object': the server will refuse it"; box.appendChild(d); }
      return;
    }
    if ($("replay-kind").value === "recording") {
      if (!$("recording").value) { box.textContent = "no uploaded recording: upload a Motive CSV"; return; }
      const info = await getJSON(`/recordings/${encodeURIComponent($("recording").value)}`);
      bodies = info.rigid_bodies;
      robots = bodies.filter((b) => b !== "object");
    } else {
      if (!$("replay-of").value) { box.textContent = "no finished trial to replay"; return; }
      const st = await getJSON(`/trials/${$("replay-of").value}`);
      robots = st.robot_names || (st.request && st.request.robot_names) || [];
      bodies = robots.length ? [...robots, "object"] : null;
      if (!bodies) { box.textContent = `trial ${st.id}: its poses.csv names its bodies (the robots and "object")`; return; }
    }
    box.textContent = "";
    const h = document.createElement("div"); h.textContent = "body map (rigid body → role):"; box.appendChild(h);
    for (const b of bodies) {
      const d = document.createElement("div"); d.dataset.body = b;
      d.textContent = b === "object" ? `${b} → the object` : `${b} → robot ${robots.indexOf(b)}`;
      box.appendChild(d);
    }
    if (!bodies.includes("object")) { const d = document.createElement("div"); d.className = "warn"; d.textContent = "no 'object' body: give a body map below saying which body is the object"; box.appendChild(d); }
  } catch (e) { box.textContent = String(e.message || e); }
}

async function chooseReplayOf(id) {
  switchView("new");
  $("mode").value = "replay"; $("replay-kind").value = "trial";
  await refreshTrials();
  $("replay-of").value = String(id);
  await showModeFields(); showReplayKind();
}

// -------------------------------------------------------------- the form
async function showModeFields() {
  const mode = $("mode").value;
  for (const el of document.querySelectorAll("#trial-form .modes")) el.hidden = !el.classList.contains(mode);
  $("live-rerun-on").checked = true;
  if (mode === "replay") { await refreshRecordings(); await showBodyMap(); }
}
function showReplayKind() {
  const rec = $("replay-kind").value === "recording";
  for (const el of document.querySelectorAll(".replay-recording")) el.hidden = !rec;
  for (const el of document.querySelectorAll(".replay-trial")) el.hidden = rec;
  showBodyMap();
}

async function loadRobots() {
  try {
    const rs = await getJSON("/robots");
    const box = $("robot-names");
    box.innerHTML = rs.length ? "" : "none configured (PUT /config)";
    for (const r of rs) {
      const l = document.createElement("label");
      const c = document.createElement("input"); c.type = "checkbox"; c.checked = true; c.value = r.name; c.className = "robot-name";
      l.appendChild(document.createTextNode(`${r.name} (${r.protocol}, ${r.tracking})`)); l.appendChild(c);
      box.appendChild(l);
    }
  } catch (e) { /* server restarting */ }
}

function trialRequest() {
  const mode = $("mode").value;
  const req = { mode, seed: +$("seed").value || 0, start: true };
  if (mode !== "replay") req.scenario = $("scenario").value;
  if ($("max-time").value) req.max_time_s = +$("max-time").value;
  if (mode !== "hardware" && +$("speed").value > 0) req.realtime_factor = +$("speed").value;
  if (mode === "fallback" && $("robots").value) req.robots = +$("robots").value;
  if (mode === "hardware") {
    const names = [...document.querySelectorAll(".robot-name")].filter((c) => c.checked).map((c) => c.value);
    if (names.length) req.robot_names = names;
  }
  if (mode !== "replay" && $("goal-x").value !== "" && $("goal-y").value !== "") req.goal = [+$("goal-x").value, +$("goal-y").value];
  if (mode === "replay") {
    if ($("replay-kind").value === "recording") req.recording = $("recording").value;
    else req.replay_of = +$("replay-of").value;
    const map = parseBodyMap($("body-map-text").value);     // throws with the line at fault
    if (map) req.body_map = map;
  }
  req.live_rerun = $("live-rerun-on").checked;
  return req;
}

// What the e-stop stopped, in words: "E-STOP sent: trial 3 e-stopped; calibration 2
// cancelled; stop sent to the configured robots" (or that nothing was running).
function estopText(r) {
  const parts = [];
  const list = (xs) => xs.map((x) => `#${x}`).join(", ");
  if ((r.trials || []).length) parts.push(`${r.trials.length === 1 ? "trial" : "trials"} ${list(r.trials)} e-stopped`);
  if ((r.calibrations || []).length) parts.push(`${r.calibrations.length === 1 ? "calibration" : "calibrations"} ${list(r.calibrations)} cancelled`);
  if (r.configured_robots_stop_sent) parts.push("stop sent to the configured robots");
  return parts.length ? `E-STOP sent: ${parts.join("; ")}` : "E-STOP sent: no trial or calibration was running and no robot is configured";
}

// ------------------------------------------------------------------ views
function switchView(name) {
  view.mode = name;
  for (const t of document.querySelectorAll(".tab")) t.classList.toggle("active", t.dataset.view === name);
  for (const v of document.querySelectorAll(".view")) v.classList.toggle("active", v.id === `view-${name}`);
  if (name === "trials") refreshTrials();
  if (name === "new") loadRobots();
}

async function init() {
  buildLegend();
  for (const t of document.querySelectorAll(".tab")) t.onclick = () => switchView(t.dataset.view);
  $("mode").onchange = showModeFields;
  $("replay-kind").onchange = showReplayKind;
  $("recording").onchange = showBodyMap;
  $("replay-of").onchange = showBodyMap;
  $("upload").onchange = async () => {
    const f = $("upload").files[0];
    if (!f) return;
    const r = await api("POST", `/recordings?name=${encodeURIComponent(f.name)}`, await f.arrayBuffer(), true);
    $("message").textContent = `uploaded ${r.name}: ${r.rigid_bodies.length} rigid bodies`;
    await refreshRecordings(r.name); showBodyMap();
  };
  $("body-map-text").oninput = showBodyMap;
  $("body-map-file").onchange = async () => {
    const f = $("body-map-file").files[0];
    if (!f) return;
    if (f.size > 1 << 20) { $("message").textContent = `${f.name}: over 1 MiB; not a body map`; return; }
    $("body-map-text").value = await f.text();
    showBodyMap();
  };
  $("start").onclick = async () => {
    let req;
    try { req = trialRequest(); } catch (e) { $("message").textContent = e.message; return; }
    const r = await api("POST", "/trials", req);
    view.trial = r.id; refreshTrials(); switchView("live");
  };
  $("stop").onclick = () => view.trial && api("POST", `/trials/${view.trial}/stop`);
  $("goal-x").oninput = $("goal-y").oninput = () => { if (!view.last) draw(); };
  $("copy-rerun").onclick = () => navigator.clipboard && navigator.clipboard.writeText($("live-rerun-cmd").textContent);
  $("estop").onclick = async () => {
    const r = await fetch("/estop", { method: "POST" }).then((r) => r.json());
    $("message").textContent = estopText(r);
    refreshTrials();
  };
  showModeFields(); showReplayKind(); showStop();
  draw(); drawPlots(); connect(); refreshTrials(); loadIdleScene(); loadRobots();
  try {
    const sc = await getJSON("/scenarios");
    for (const n of sc) { const o = document.createElement("option"); o.textContent = n; $("scenario").appendChild(o); }
    $("scenario").value = "real-robot";
    $("scenario").onchange = loadScenarioGoal;
    await loadScenarioGoal();
  } catch (e) { /* server restarting */ }
  setInterval(refreshTrials, 3000);
}
init();
