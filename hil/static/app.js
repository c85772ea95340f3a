// GRF server status page: live arena over the WebSocket, trial controls, e-stop.
"use strict";
const $ = (id) => document.getElementById(id);
const COLOURS = { searching: "#508cff", sees_object: "#ffc800", touching: "#28c83c", dead: "#787878", lost: "#ff00ff" };
const view = { arena: [2, 2], last: null, trial: null, ticks: 0 };
window.grfView = view;   // for tests and the curious

function headers() {
  const h = { "Content-Type": "application/json" };
  const tok = $("token").value || sessionStorage.getItem("hil-token");
  if (tok) { h["Authorization"] = "Bearer " + tok; sessionStorage.setItem("hil-token", tok); }
  return h;
}

async function api(method, path, body) {
  const r = await fetch(path, { method, headers: headers(), body: body === undefined ? undefined : JSON.stringify(body) });
  const data = await r.json().catch(() => ({}));
  if (!r.ok) { $("message").textContent = `${method} ${path}: ${r.status} ${data.detail || ""}`; throw new Error(data.detail); }
  $("message").textContent = "";
  return data;
}

function draw() {
  const c = $("arena"), g = c.getContext("2d");
  const [w, h] = view.arena;
  const s = Math.min(c.width / w, c.height / h) * 0.95;
  const X = (x) => c.width / 2 + x * s, Y = (y) => c.height / 2 - y * s;
  g.clearRect(0, 0, c.width, c.height);
  g.strokeStyle = "#999"; g.lineWidth = 2;
  g.strokeRect(X(-w / 2), Y(h / 2), w * s, h * s);
  const m = view.last;
  if (!m) return;
  if (m.goal) {
    g.fillStyle = "rgba(255,60,60,0.35)";
    g.beginPath(); g.arc(X(m.goal[0]), Y(m.goal[1]), 0.1 * s, 0, 2 * Math.PI); g.fill();
  }
  if (m.outline) {
    g.fillStyle = "rgba(255,120,0,0.6)"; g.beginPath();
    m.outline.forEach(([x, y], i) => (i ? g.lineTo(X(x), Y(y)) : g.moveTo(X(x), Y(y))));
    g.closePath(); g.fill();
  }
  (m.robots || []).forEach(([x, y], i) => {
    g.fillStyle = COLOURS[(m.states || [])[i]] || "#508cff";
    g.beginPath(); g.arc(X(x), Y(y), Math.max(3, 0.035 * s), 0, 2 * Math.PI); g.fill();
  });
}

function showStatus() {
  const m = view.last;
  $("status").textContent = m
    ? `trial ${m.trial} (${m.mode}) t=${m.t.toFixed(1)} s, ${m.distance_to_goal_m == null ? "?" : m.distance_to_goal_m.toFixed(2)} m to goal${m.delivered ? ", delivered" : ""}`
    : "no trial running";
}

function connect() {
  // A browser cannot set headers on a WebSocket: the token rides as a subprotocol (the server picks "hil").
  const tok = $("token").value || sessionStorage.getItem("hil-token");
  const ws = new WebSocket((location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws",
                           tok ? ["hil", "hil-token." + tok] : undefined);
  ws.onmessage = (ev) => {
    const m = JSON.parse(ev.data);
    if (m.type === "hello") { if (m.arena) view.arena = [m.arena.width_m, m.arena.height_m]; if (m.active.length) view.trial = m.active[m.active.length - 1].id; }
    else if (m.type === "tick") {
      if (m.arena) view.arena = m.arena;
      view.last = m; view.trial = m.trial; view.ticks += 1;
      showStatus(); draw();
    } else if (m.type === "state") { refreshTrials(); if (m.trial === view.trial) $("status").dataset.state = m.state; }
  };
  ws.onclose = () => setTimeout(connect, 1000);
}

async function refreshTrials() {
  try {
    const ts = await fetch("/trials?limit=10").then((r) => r.json());
    $("trials").innerHTML = "";
    for (const t of ts) {
      const li = document.createElement("li");
      li.textContent = `#${t.id} ${t.mode} ${t.state}${t.ended_by ? " (" + t.ended_by + ")" : ""}`;
      li.dataset.state = t.state; li.dataset.id = t.id;
      $("trials").appendChild(li);
    }
  } catch (e) { /* server restarting */ }
}

async function init() {
  const sc = await fetch("/scenarios").then((r) => r.json());
  for (const n of sc) { const o = document.createElement("option"); o.textContent = n; $("scenario").appendChild(o); }
  $("scenario").value = "real-robot";
  $("start").onclick = async () => {
    const req = { mode: $("mode").value, scenario: $("scenario").value, seed: +$("seed").value || 0, start: true };
    if ($("robots").value && req.mode === "fallback") req.robots = +$("robots").value;
    if (+$("speed").value > 0) req.realtime_factor = +$("speed").value;
    if (req.mode === "hardware") delete req.realtime_factor;
    const r = await api("POST", "/trials", req);
    view.trial = r.id; refreshTrials();
  };
  $("stop").onclick = () => view.trial && api("POST", `/trials/${view.trial}/stop`);
  $("estop").onclick = async () => {
    const r = await fetch("/estop", { method: "POST" }).then((r) => r.json());
    $("message").textContent = `E-STOP sent (trials ${r.trials.join(", ") || "none"})`;
    refreshTrials();
  };
  draw(); connect(); refreshTrials();
  setInterval(refreshTrials, 3000);
}
init();
