// The clinic dashboard: polls the clinic service and draws on canvases. No library, no CDN:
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
  if (!r.ok) throw new Error(`${url}: HTTP ${r.status}`);
  return r.json();
}

async function refreshRobots() {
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
}

async function poll() {
  if (!view.robot) return;
  let u;
  try {
    u = await getJson(`/api/robots/${encodeURIComponent(view.robot)}/view?since=${view.version}`);
  } catch (e) {
    return;
  }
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
  $("frames").textContent = u.frames_received;
  $("missing").textContent = u.frames_missing;
  $("history").textContent = u.frames_from_history;
  const sel = $("session-select");
  const offered = (u.info && u.info.sessions) || [];
  if (sel.options.length !== offered.length) {
    sel.replaceChildren(...offered.map((s) => el("option", { value: s }, s)));
  }
  drawAll();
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

function fmt(v) {
  if (typeof v === "number") return Number.isInteger(v) ? String(v) : v.toPrecision(5);
  if (Array.isArray(v)) return v.map(fmt).join(", ");
  if (v && typeof v === "object" && typeof v.sae === "number") return fmt(v.sae) + " (SAE)";
  if (v && typeof v === "object") return JSON.stringify(v);
  return String(v);
}

function drawAll() {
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
  ], { equal: true });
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
  plot($("plot-adapt"), pts, t, [
    { label: "D̂1", color: COLORS.j1, ys: col((p) => p.d_hat[0]) },
    { label: "D̂2", color: COLORS.j2, ys: col((p) => p.d_hat[1]) },
    { label: "K̂1", color: COLORS.est, ys: col((p) => p.k_hat[0]), dash: [4, 3] },
    { label: "K̂2", color: COLORS.app, ys: col((p) => p.k_hat[1]), dash: [4, 3] },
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

$("cmd-start").onclick = () => command({ command: "start", session: $("session-select").value });
$("cmd-select").onclick = () => command({ command: "select_controller", controller: $("controller-select").value });
$("cmd-pause").onclick = () => command({ command: "pause" });
$("cmd-resume").onclick = () => command({ command: "resume" });
$("cmd-stop").onclick = () => command({ command: "stop" });
$("cmd-pstop").onclick = () => command({ command: "protective_stop" });

refreshRobots();
setInterval(refreshRobots, 1000);
setInterval(poll, 250);
