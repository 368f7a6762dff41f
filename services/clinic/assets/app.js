// The clinic dashboard: follows the clinic service over a live WebSocket per robot and draws
// on canvases; a therapist guides the hand by dragging on the x–y plot. No library, no CDN:
// the clinic's machines are offline.
"use strict";
const $ = (id) => document.getElementById(id);
const view = { robot: null, version: 0, session: null, points: new Map(), events: [] };
const COLORS = { ref: "#8a93a3", des: "#e08a00", act: "#1565c0", j1: "#1565c0", j2: "#c62828", est: "#2e7d32", app: "#6a1b9a" };

function el(tag, attrs, text) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
}

async function getJson(url) {
  const r = await fetch(url, { cache: "no-store" });
  if (r.status === 401) { showLogin("your login lapsed: log in again"); throw new Error("not logged in"); }
  if (!r.ok) throw new Error(`${url}: HTTP ${r.status}`);
  return r.json();
}

// --- Login: the service keeps the login in an HttpOnly cookie; the page only asks who it is.
let me = null;

function showLogin(why) {
  me = null;
  $("login-panel").hidden = false;
  $("live-panel").hidden = true;
  $("patients-panel").hidden = true;
  $("logout").hidden = true;
  $("foxglove-link").hidden = true;
  $("foxglove-url").textContent = "";
  $("who").textContent = "";
  if (why) $("login-result").textContent = why;
}

function showApp(who) {
  me = who;
  $("login-panel").hidden = true;
  $("logout").hidden = false;
  $("foxglove-link").hidden = false;
  $("who").textContent = `${who.user} (${who.role})`;
  route();
}

async function boot() {
  const r = await fetch("/api/me", { cache: "no-store" });
  if (r.ok) showApp(await r.json()); else showLogin("");
}

$("login-form").onsubmit = async (ev) => {
  ev.preventDefault();
  const out = $("login-result");
  out.textContent = "logging in…";
  const r = await fetch("/api/login", {
    method: "POST", headers: { "content-type": "application/json" },
    body: JSON.stringify({ user: $("login-user").value, password: $("login-password").value }),
  });
  $("login-password").value = "";
  if (r.ok) { out.textContent = ""; showApp(await r.json()); return; }
  const a = await r.json().catch(() => ({}));
  out.textContent = `login refused — ${a.reason || "HTTP " + r.status}`;
};

$("foxglove-link").onclick = async () => {
  try { $("foxglove-url").textContent = (await getJson("/api/foxglove")).url; } catch (e) { $("foxglove-url").textContent = e.message; }
};

$("logout").onclick = async () => {
  await fetch("/api/logout", {
    method: "POST",
    headers: { "content-type": "application/json" },
    body: "{}",
  });
  showLogin("logged out");
};

// --- Pages: the live view (#live) and the patients' history (#patient/<id>).
function route() {
  if (!me) return;
  const h = location.hash;
  const patients = h.startsWith("#patient");
  $("live-panel").hidden = patients;
  $("patients-panel").hidden = !patients;
  if (patients) {
    const id = h.startsWith("#patient/") ? decodeURIComponent(h.slice(9)) : null;
    refreshPatients(id);
  }
}
window.addEventListener("hashchange", route);

async function refreshRobots() {
  if (!me || $("live-panel").hidden) return;
  let list;
  try {
    list = await getJson("/api/robots");
    $("conn").textContent = "connected to the clinic service";
  } catch (e) {
    $("conn").textContent = "clinic service unreachable: " + e.message;
    return;
  }
  const ul = $("robots");
  ul.replaceChildren();
  if (list.length === 0) ul.append(el("li", { class: "muted" }, "no robot seen yet"));
  for (const r of list) {
    const state = r.info ? r.info.state : "";
    const li = el("li", { "data-robot": r.robot_id, class: (r.online ? "online" : "offline") + (r.robot_id === view.robot ? " selected" : "") });
    const b = el("button");
    b.append(el("span", { class: "dot" }), document.createTextNode(`${r.robot_id} ${r.online ? state : "offline"}`));
    b.onclick = () => select(r.robot_id);
    li.append(b);
    ul.append(li);
  }
  if (!view.robot) {
    const first = list.find((r) => r.online);
    if (first) select(first.robot_id);
  }
}

function select(robot) {
  view.robot = robot;
  view.version = 0;
  view.session = null;
  view.points = new Map();
  view.events = [];
  $("robot-title").textContent = robot;
  poll();
  openLive(robot);
}

// One fetch of what is new: at selection, and while the live link is down.
async function poll() {
  if (!view.robot) return;
  let u;
  try {
    u = await getJson(`/api/robots/${encodeURIComponent(view.robot)}/view?since=${view.version}`);
  } catch (e) {
    return;
  }
  applyView(u);
}

function applyView(u) {
  if (u.robot_id !== view.robot) return;
  if (u.session_id !== view.session) {
    view.session = u.session_id;
    view.points = new Map();
    view.events = [];
  }
  view.version = u.version;
  for (const p of u.points) view.points.set(p.tick, p);
  view.events.push(...u.events);
  render(u);
}

function stateOf(u) {
  // The latest transition names the state during a session; the robot's info between them.
  for (let i = view.events.length - 1; i >= 0; i--) {
    if (view.events[i].type === "transition") return view.events[i].to;
  }
  return u.info ? u.info.state : "unknown";
}

function render(u) {
  const online = $("online");
  online.textContent = u.online ? "online" : "offline";
  online.className = "badge " + (u.online ? "on" : "off");
  const state = u.online ? stateOf(u) : "offline";
  $("state").textContent = state;
  $("state").className = "badge " + state;
  $("session-id").textContent = u.session_id || "—";
  const patient = u.info && u.info.patient_id;
  $("patient-link").textContent = patient || "—";
  $("patient-link").href = patient ? `#patient/${encodeURIComponent(patient)}` : "#patients";
  $("frames").textContent = u.frames_received;
  $("missing").textContent = u.frames_missing;
  $("history").textContent = u.frames_from_history;
  const sel = $("session-select");
  const offered = (u.info && u.info.sessions) || [];
  if (sel.options.length !== offered.length) {
    sel.replaceChildren(...offered.map((s) => el("option", { value: s }, s)));
  }
  // The controllers the robot offers (its info), not a list written into the page.
  const controllers = (u.info && u.info.controllers) || [];
  const option = (c) => el("option", { value: c.id, title: c.summary }, c.name);
  if ($("controller-select").options.length !== controllers.length) {
    $("controller-select").replaceChildren(...controllers.map(option));
    $("plan-controller").replaceChildren(el("option", { value: "" }, "the exercise's"), ...controllers.map(option));
  }
  drawAll(u.info || {});
  renderMovements();
  const ol = $("events");
  ol.replaceChildren(...view.events.slice(-200).reverse().map((e) =>
    el("li", { class: e.type }, `${e.tick !== undefined ? "tick " + e.tick + ": " : ""}${e.text || e.reason || e.type}`)));
  const t = $("metrics");
  t.replaceChildren();
  if (u.metrics) {
    const rows = [["state", u.metrics.state], ["tick", u.metrics.tick], ["missed ticks", u.metrics.missed_ticks]];
    for (const [k, v] of Object.entries(u.metrics.metrics || {})) rows.push([k, v]);
    for (const [k, v] of rows) {
      const tr = el("tr");
      tr.append(el("td", {}, k), el("td", { class: "num" }, fmt(v)));
      t.append(tr);
    }
  }
  $("summary").textContent = u.summary ? JSON.stringify(u.summary.metrics || u.summary, null, 1) : "the session has not finished";
}

// The measures of each completed movement (one lap), from the session's movement events.
const MEASURES = [
  ["#", (m) => m.index + 1], ["time (s)", (m) => m.movement_time_s], ["SPARC", (m) => m.sparc],
  ["LDLJ", (m) => m.ldlj], ["speed peaks", (m) => m.speed_peaks],
  ["peak speed (m/s)", (m) => m.peak_speed_m_per_s], ["path ratio", (m) => m.path_length_ratio],
  ["tracking RMS (mm)", (m) => 1000 * m.tracking_error_rms_m],
  ["ROM j1 (°)", (m) => m.range_of_motion_rad[0] * 180 / Math.PI],
  ["ROM j2 (°)", (m) => m.range_of_motion_rad[1] * 180 / Math.PI],
  ["robot's work share (%)", (m) => 100 * m.robot_work_share],
  ["robot braking (J)", (m) => m.robot_braking_work_j],
];

function measuresTable(table, rows, lead) {
  table.replaceChildren();
  const head = el("tr");
  for (const [k] of lead) head.append(el("th", {}, k));
  for (const [k] of MEASURES.slice(1)) head.append(el("th", {}, k));
  table.append(head);
  for (const r of rows) {
    const tr = el("tr", r.attrs || {});
    for (const [, f] of lead) tr.append(el("td", {}, String(f(r))));
    for (const [, f] of MEASURES.slice(1)) {
      const v = r.m ? f(r.m) : NaN;
      tr.append(el("td", { class: "num" }, Number.isFinite(v) ? fmt(v) : "—"));
    }
    table.append(tr);
  }
}

function renderMovements() {
  const ms = view.events.filter((e) => e.type === "movement").map((e) => e.measures);
  const t = $("movements");
  t.dataset.movements = String(ms.length);
  if (ms.length === 0) {
    t.replaceChildren(el("tr", {}, ""));
    t.firstChild.append(el("td", { class: "muted" }, "no movement completed yet"));
    return;
  }
  measuresTable(t, ms.map((m) => ({ m, attrs: { class: "movement" } })), [["movement", (r) => r.m.index + 1]]);
}

// --- The patients' history and trends.
async function refreshPatients(selected) {
  let list;
  try { list = await getJson("/api/patients"); } catch (e) { return; }
  const ul = $("patients");
  ul.replaceChildren();
  if (list.length === 0) ul.append(el("li", { class: "muted" }, "no session stored yet"));
  for (const p of list) {
    const li = el("li", { "data-patient": p.patient_id, class: p.patient_id === selected ? "selected" : "" });
    const a = el("a", { href: `#patient/${encodeURIComponent(p.patient_id)}` }, `${p.patient_id} (${p.sessions})`);
    li.append(a);
    ul.append(li);
  }
  if (selected) showPatient(selected);
}

async function showPatient(id) {
  $("patient-title").textContent = `Patient ${id}`;
  let sessions;
  try { sessions = await getJson(`/api/patients/${encodeURIComponent(id)}/sessions`); } catch (e) { return; }
  const rows = sessions.map((s) => ({
    s, m: s.measures && s.measures.session,
    attrs: { class: "stored-session", "data-session": s.session_id },
  }));
  measuresTable($("patient-sessions"), rows, [
    ["started", (r) => new Date(r.s.started_ms).toLocaleString()], ["robot", (r) => r.s.robot_id],
    ["exercise", (r) => r.s.exercise], ["controller", (r) => r.s.controller],
    ["outcome", (r) => r.s.outcome], ["movements", (r) => (r.s.measures && r.s.measures.repetitions) || 0],
  ]);
  $("patient-sessions").dataset.sessions = String(sessions.length);
  const xs = sessions.map((_, i) => i + 1);
  const pts = sessions.map((s, i) => ({ tick: i }));
  const m = (f) => sessions.map((s) => (s.measures && s.measures.session ? f(s.measures.session) : NaN));
  plot($("trend-sparc"), pts, xs, [{ label: "SPARC", color: COLORS.act, ys: m((x) => x.sparc) }]);
  plot($("trend-rom"), pts, xs, [
    { label: "joint 1", color: COLORS.j1, ys: m((x) => x.range_of_motion_rad[0] * 180 / Math.PI) },
    { label: "joint 2", color: COLORS.j2, ys: m((x) => x.range_of_motion_rad[1] * 180 / Math.PI) },
  ]);
  plot($("trend-share"), pts, xs, [{ label: "robot's share", color: COLORS.des, ys: m((x) => 100 * x.robot_work_share) }]);
  plot($("trend-tracking"), pts, xs, [{ label: "RMS", color: COLORS.est, ys: m((x) => 1000 * x.tracking_error_rms_m) }]);
}

function fmt(v) {
  if (typeof v === "number") return Number.isInteger(v) ? String(v) : v.toPrecision(5);
  if (Array.isArray(v)) return v.map(fmt).join(", ");
  if (v && typeof v === "object" && typeof v.sae === "number") return fmt(v.sae) + " (SAE)";
  if (v && typeof v === "object") return JSON.stringify(v);
  return String(v);
}

function drawAll(info) {
  const pts = [...view.points.values()].sort((a, b) => a.tick - b.tick);
  const t = pts.map((p) => p.t);
  const col = (f) => pts.map(f);
  for (const j of [0, 1]) {
    plot($("plot-theta" + (j + 1)), pts, t, [
      { label: "θ_r", color: COLORS.ref, ys: col((p) => p.theta_r[j]), dash: [4, 3] },
      { label: "θ_d", color: COLORS.des, ys: col((p) => p.theta_d[j]) },
      { label: "θ", color: COLORS.act, ys: col((p) => p.theta[j]) },
    ]);
  }
  plot($("plot-path"), pts, col((p) => p.endpoint_r[0]), [
    { label: "exercise ellipse", color: COLORS.ref, ys: col((p) => p.endpoint_r[1]), dash: [4, 3] },
    { label: "hand", color: COLORS.act, ys: col((p) => p.endpoint[1]), xs: col((p) => p.endpoint[0]) },
  ], { equal: true, target: live.dragging ? live.target : null });
  plot($("plot-tau"), pts, t, [
    { label: "τ1", color: COLORS.j1, ys: col((p) => p.tau[0]) },
    { label: "τ2", color: COLORS.j2, ys: col((p) => p.tau[1]) },
  ]);
  plot($("plot-tauh"), pts, t, [
    { label: "τ_h1", color: COLORS.app, ys: col((p) => p.tau_h[0]), dash: [4, 3] },
    { label: "τ̂_h1", color: COLORS.j1, ys: col((p) => p.tau_h_hat[0]) },
    { label: "τ_h2", color: COLORS.est, ys: col((p) => p.tau_h[1]), dash: [4, 3] },
    { label: "τ̂_h2", color: COLORS.j2, ys: col((p) => p.tau_h_hat[1]) },
  ]);
  // The controller's two states, named as its registry entry names them (D̂, K̂ for HAIPC).
  const running = (info.controllers || []).find((c) => c.id === info.controller);
  const [d, k] = running ? running.state_names : ["D̂", "K̂"];
  $("adapt-caption").textContent = `The controller's states${running ? " (" + running.name + ")" : ""}: ${d} (N·m·s/rad), ${k} (N·m/rad)`;
  plot($("plot-adapt"), pts, t, [
    { label: `${d}1`, color: COLORS.j1, ys: col((p) => p.d_hat[0]) },
    { label: `${d}2`, color: COLORS.j2, ys: col((p) => p.d_hat[1]) },
    { label: `${k}1`, color: COLORS.est, ys: col((p) => p.k_hat[0]), dash: [4, 3] },
    { label: `${k}2`, color: COLORS.app, ys: col((p) => p.k_hat[1]), dash: [4, 3] },
  ]);
}

// A line plot with autoscaled axes, grid and legend; `xs` defaults to the shared x values.
function plot(canvas, pts, xs0, series, opts = {}) {
  const ctx = canvas.getContext("2d");
  const W = canvas.width, H = canvas.height, L = 52, R = 8, T = 8, B = 22;
  ctx.clearRect(0, 0, W, H);
  canvas.dataset.points = String(pts.length);
  canvas.dataset.lastTick = pts.length ? String(pts[pts.length - 1].tick) : "";
  let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
  for (const s of series) {
    const xs = s.xs || xs0;
    for (let i = 0; i < s.ys.length; i++) {
      const x = xs[i], y = s.ys[i];
      if (!Number.isFinite(x) || !Number.isFinite(y)) continue;
      x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y);
    }
  }
  ctx.font = "11px sans-serif";
  ctx.fillStyle = "#6b7385";
  if (!Number.isFinite(x0)) { ctx.fillText("waiting for samples…", L + 10, H / 2); return; }
  if (x1 - x0 < 1e-9) { x1 = x0 + 1; }
  if (y1 - y0 < 1e-9) { y0 -= 0.5; y1 += 0.5; }
  const pad = 0.06 * (y1 - y0); y0 -= pad; y1 += pad;
  if (opts.equal) {
    // Same metres per pixel on both axes, so that the ellipse looks like one.
    const sx = (x1 - x0) / (W - L - R), sy = (y1 - y0) / (H - T - B), s = Math.max(sx, sy);
    const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
    x0 = cx - s * (W - L - R) / 2; x1 = cx + s * (W - L - R) / 2;
    y0 = cy - s * (H - T - B) / 2; y1 = cy + s * (H - T - B) / 2;
  }
  const X = (x) => L + (x - x0) / (x1 - x0) * (W - L - R);
  const Y = (y) => H - B - (y - y0) / (y1 - y0) * (H - T - B);
  // The scale, for a pointer's position back in metres (dragging the target).
  canvas._frame = { x0, x1, y0, y1, L, R, T, B, W, H };
  ctx.strokeStyle = "#e4e7ec"; ctx.lineWidth = 1;
  for (let k = 0; k <= 4; k++) {
    const yv = y0 + (y1 - y0) * k / 4, xv = x0 + (x1 - x0) * k / 4;
    ctx.beginPath(); ctx.moveTo(L, Y(yv)); ctx.lineTo(W - R, Y(yv)); ctx.stroke();
    ctx.beginPath(); ctx.moveTo(X(xv), T); ctx.lineTo(X(xv), H - B); ctx.stroke();
    ctx.fillText(yv.toPrecision(3), 2, Y(yv) + 4);
    ctx.fillText(xv.toPrecision(4), X(xv) - 14, H - 6);
  }
  let lx = L + 6;
  for (const s of series) {
    const xs = s.xs || xs0;
    ctx.strokeStyle = s.color; ctx.lineWidth = 1.5; ctx.setLineDash(s.dash || []);
    ctx.beginPath();
    let pen = false;
    for (let i = 0; i < s.ys.length; i++) {
      const x = xs[i], y = s.ys[i];
      if (!Number.isFinite(x) || !Number.isFinite(y)) { pen = false; continue; }
      if (pen) ctx.lineTo(X(x), Y(y)); else { ctx.moveTo(X(x), Y(y)); pen = true; }
    }
    ctx.stroke();
    ctx.setLineDash([]);
    ctx.fillStyle = s.color; ctx.fillRect(lx, T + 4, 12, 3);
    ctx.fillText(s.label, lx + 15, T + 10);
    lx += 22 + ctx.measureText(s.label).width;
  }
  if (opts.target) {
    // The target being dragged: a cross.
    const [tx, ty] = [X(opts.target.x), Y(opts.target.y)];
    ctx.strokeStyle = "#c62828"; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.moveTo(tx - 6, ty); ctx.lineTo(tx + 6, ty); ctx.moveTo(tx, ty - 6); ctx.lineTo(tx, ty + 6); ctx.stroke();
  }
}

async function command(body) {
  const out = $("cmd-result");
  if (!view.robot) { out.textContent = "select a robot first"; return; }
  out.textContent = "sending…";
  try {
    const r = await fetch(`/api/robots/${encodeURIComponent(view.robot)}/cmd`, {
      method: "POST", headers: { "content-type": "application/json" }, body: JSON.stringify(body),
    });
    const a = await r.json();
    out.textContent = `${body.command}: ${a.accepted ? "accepted" : "rejected"} — ${a.reason}`;
    out.dataset.accepted = String(a.accepted);
  } catch (e) {
    out.textContent = `${body.command}: failed — ${e.message}`;
    out.dataset.accepted = "false";
  }
  poll();
}

$("cmd-start").onclick = () => {
  // The therapy plan: who the session is for, and the controller and duration if chosen.
  const body = { command: "start", session: $("session-select").value };
  const patient = $("plan-patient").value.trim();
  if (patient) body.patient_id = patient;
  if ($("plan-controller").value) body.controller = $("plan-controller").value;
  const d = parseFloat($("plan-duration").value);
  if (Number.isFinite(d)) body.duration_s = d;
  command(body);
};
$("cmd-select").onclick = () => command({ command: "select_controller", controller: $("controller-select").value });
$("cmd-pause").onclick = () => command({ command: "pause" });
$("cmd-resume").onclick = () => command({ command: "resume" });
$("cmd-stop").onclick = () => command({ command: "stop" });
$("cmd-pstop").onclick = () => command({ command: "protective_stop" });

boot();
// The history's database away (PostgreSQL down): the live view and commands go on; the page
// says the history is unavailable, and how many writes wait for it.
async function refreshHistoryStatus() {
  if (!me) return;
  let s;
  try { s = await getJson("/api/history/status"); } catch (e) { return; }
  const b = $("history-status");
  b.hidden = s.available && s.pending === 0;
  b.textContent = !s.available
    ? `history unavailable: the database does not answer (${s.pending} write(s) waiting; live view and commands work)`
    : `history catching up: ${s.pending} write(s) waiting`;
}

setInterval(refreshRobots, 1000);
setInterval(refreshHistoryStatus, 2000);
// The live link pushes the view; a page whose link is down fetches it once a second.
setInterval(() => { if (me && !$("live-panel").hidden && !(live.ws && live.ws.readyState === WebSocket.OPEN)) poll(); }, 1000);

// --- The live link: one WebSocket per selected robot (`/api/robots/<id>/live`). The clinic
// pushes the view ~30 times a second; the page pings for the round trip and, when the
// therapist guides, streams the dragged target. No message for 150 ms: the banner says so
// (while guiding, the robot itself holds after 100 ms without a command).
const TELEOP_STATES = ["idle", "leased", "active", "holding", "lost", "handing back"];
const CLAMP_FLAGS = 1 | 2 | 4 | 16 | 32;
const live = { ws: null, last: 0, rtt: null, lease: null, dragging: false, wasGuiding: false, target: null, timer: null, sent: 0, pingAt: 0 };

function openLive(robot) {
  if (live.ws) { const old = live.ws; live.ws = null; old.close(); }
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${proto}://${location.host}/api/robots/${encodeURIComponent(robot)}/live`);
  live.ws = ws;
  live.last = performance.now();
  ws.onmessage = (ev) => {
    if (live.ws !== ws) return;
    live.last = performance.now();
    live.wasGuiding = false;
    const m = JSON.parse(ev.data);
    if (m.op === "view") {
      applyView(m);
      document.body.dataset.views = String(Number(document.body.dataset.views || 0) + 1);
    }
    else if (m.op === "pong") { live.rtt = performance.now() - m.t; }
    else if (m.op === "status") teleopStatus(m);
  };
  ws.onclose = () => {
    if (live.ws !== ws) return;
    live.wasGuiding = live.wasGuiding || live.lease !== null || live.dragging;
    live.ws = null;
    live.lease = null;
    stopDrag();
    setTimeout(() => { if (view.robot === robot && !live.ws && me) openLive(robot); }, 1000);
  };
}

function sendLive(m) {
  if (live.ws && live.ws.readyState === WebSocket.OPEN) { live.ws.send(JSON.stringify(m)); return true; }
  return false;
}

function teleopStatus(m) {
  const lease = /under lease (\d+)/.exec(m.message);
  if (lease) live.lease = Number(lease[1]);
  if (/released|refused the lease/.test(m.message)) live.lease = null;
  const out = $("teleop-result");
  out.textContent = m.message;
  out.dataset.level = String(m.level);
  $("teleop-guide").textContent = live.lease ? "Stop guiding" : "Guide the hand";
}

// The banner and the teleop line, every 50 ms: the link is down after 150 ms of silence (the
// clinic pushes every 33 ms), so the banner is up within 200 ms. The silence it was raised
// after is kept on the banner (`data-silent-ms`), for the tests.
setInterval(() => {
  const lostFor = performance.now() - live.last;
  const down = view.robot && me && !$("live-panel").hidden && (!live.ws || live.ws.readyState !== WebSocket.OPEN || lostFor > 150);
  const b = $("link-banner");
  if (down && b.hidden) b.dataset.silentMs = String(Math.round(lostFor));
  b.hidden = !down;
  const guiding = live.lease || live.dragging || live.wasGuiding;
  b.textContent = guiding ? "connection lost — robot holding" : "connection lost — the robot runs its exercise on its own";
  const pts = [...view.points.values()];
  const p = pts.length ? pts.reduce((a, c) => (c.tick > a.tick ? c : a)) : null;
  const state = p ? TELEOP_STATES[p.teleop_state] || "?" : "—";
  const clamp = p && (p.teleop_flags & CLAMP_FLAGS) ? ", clamped by the robot's limits" : "";
  $("teleop-state").textContent = `guidance ${state}${clamp}` +
    (live.lease ? ` · lease ${live.lease}` : "") + (live.rtt !== null ? ` · round trip ${live.rtt.toFixed(1)} ms` : "");
  $("teleop-state").dataset.state = state;
}, 50);
setInterval(() => { if (sendLive({ op: "ping", t: performance.now() })) live.pingAt = performance.now(); }, 500);

// Dragging the target on the x–y plot: pointer events, the target re-sent at 25 Hz while the
// pointer is down; pointer up, a lost capture, a blurred window or a hidden tab end the stream.
function toMetres(canvas, ev) {
  const f = canvas._frame;
  if (!f) return null;
  const r = canvas.getBoundingClientRect();
  const px = (ev.clientX - r.left) * canvas.width / r.width, py = (ev.clientY - r.top) * canvas.height / r.height;
  return { x: f.x0 + (px - f.L) / (f.W - f.L - f.R) * (f.x1 - f.x0), y: f.y0 + (f.H - f.B - py) / (f.H - f.T - f.B) * (f.y1 - f.y0) };
}

function sendTarget() {
  if (!live.target || !live.dragging) return;
  if (sendLive({ op: "target", x: live.target.x, y: live.target.y })) {
    live.sent++;
    $("plot-path").dataset.sent = String(live.sent);
  }
}

function stopDrag() {
  if (!live.dragging) return;
  live.dragging = false;
  clearInterval(live.timer);
  live.timer = null;
  sendLive({ op: "end" });
  $("plot-path").dataset.dragging = "false";
}

const pathCanvas = $("plot-path");
pathCanvas.addEventListener("pointerdown", (ev) => {
  if (!live.lease) { $("teleop-result").textContent = "press “Guide the hand” first"; return; }
  const t = toMetres(pathCanvas, ev);
  if (!t) return;
  pathCanvas.setPointerCapture(ev.pointerId);
  live.dragging = true;
  live.target = t;
  pathCanvas.dataset.dragging = "true";
  pathCanvas.dataset.target = `${t.x},${t.y}`;
  sendTarget();
  live.timer = setInterval(sendTarget, 40);
});
pathCanvas.addEventListener("pointermove", (ev) => {
  if (!live.dragging) return;
  const t = toMetres(pathCanvas, ev);
  if (t) { live.target = t; pathCanvas.dataset.target = `${t.x},${t.y}`; }
});
for (const e of ["pointerup", "pointercancel", "lostpointercapture"]) pathCanvas.addEventListener(e, stopDrag);
window.addEventListener("blur", stopDrag);
document.addEventListener("visibilitychange", () => { if (document.hidden) stopDrag(); });

$("teleop-guide").onclick = () => {
  if (live.lease) { stopDrag(); sendLive({ op: "release" }); live.lease = null; $("teleop-guide").textContent = "Guide the hand"; return; }
  if (!sendLive({ op: "acquire", mode: $("teleop-mode").value })) $("teleop-result").textContent = "no live link to the clinic";
};
