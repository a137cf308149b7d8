// The operator console: every number on the page comes from an admin JSON route of this server
// (/admin/v1/console/*, /admin/v1/models/rollback, /admin/v1/fleet), called with the admin token.
// The token is typed by the operator or taken from the page's fragment (#token=...), kept in
// sessionStorage only, and sent as `Authorization: Bearer`.
"use strict";

const SVG = "http://www.w3.org/2000/svg";
const CELL = 14; // grid units per cell in the SVG's own coordinates
const MAP_WIDTH = 720; // pixels the map is drawn at (cells of 6 to 40 pixels)
// Grid steps of the moves (rows grow northwards, as in the city grid; SVG y grows downwards).
const STEP = { N: [1, 0], NE: [1, 1], E: [0, 1], SE: [-1, 1], S: [-1, 0], SW: [-1, -1], W: [0, -1], NW: [1, -1] };
const ORIGIN_COLOURS = { live: "#1a9850", historical: "#91bfdb", stale: "#fc8d59", missing: "#d73027" };

const $ = (id) => document.getElementById(id);
let token = sessionStorage.getItem("cac-admin-token") || "";
let lastMap = null;

function takeTokenFromFragment() {
  const m = location.hash.match(/token=([^&]+)/);
  if (m) {
    token = decodeURIComponent(m[1]);
    sessionStorage.setItem("cac-admin-token", token);
    history.replaceState(null, "", location.pathname); // the token leaves the address bar
  }
}

class Refused extends Error {}

async function api(method, path) {
  const resp = await fetch(path, { method, headers: { Authorization: `Bearer ${token}` } });
  const text = await resp.text();
  let body = null;
  try { body = JSON.parse(text); } catch (_) { body = { error: text }; }
  if (resp.status === 401 || resp.status === 403) throw new Refused(`refused (${resp.status}): ${body.error || ""}`);
  if (!resp.ok) throw new Error(`${method} ${path}: ${resp.status} ${body.error || ""}`);
  return body;
}

function setStatus(text, kind) {
  const s = $("status");
  s.textContent = text;
  s.dataset.kind = kind;
}

function el(tag, attrs, text) {
  const e = tag === "svg" || ["rect", "line", "circle", "path", "g", "title", "polygon"].includes(tag)
    ? document.createElementNS(SVG, tag) : document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
}

// A colour from white (0) to dark blue (1).
function shade(t) {
  const x = Math.max(0, Math.min(1, t));
  const mix = (a, b) => Math.round(a + (b - a) * x);
  return `rgb(${mix(247, 8)},${mix(251, 48)},${mix(255, 107)})`;
}

function mapQuery() {
  if ($("now").checked) return "";
  const [h, m] = $("time").value.split(":").map(Number);
  const slot = Math.min(287, Math.floor((h * 60 + m) / 5));
  return `?slot=${slot}&day=${$("day").value}`;
}

function cellFill(c, layer, map, max) {
  if (!c.accessible) return null; // shaded by the `blocked` class
  if (layer === "entropy") return shade(c.entropy / Math.log(map.actions.length));
  if (layer === "origin") return ORIGIN_COLOURS[c.origin];
  const ch = map.channels.indexOf(layer);
  if (!c.traffic) return "#ffffff";
  return shade(max[ch] > 0 ? c.traffic[ch] / max[ch] : 0);
}

function drawMap(map) {
  const svg = $("map");
  svg.replaceChildren();
  const w = map.cols * CELL, h = map.rows * CELL;
  svg.setAttribute("viewBox", `0 0 ${w} ${h}`);
  const px = Math.max(6, Math.min(40, Math.floor(MAP_WIDTH / map.cols)));
  svg.setAttribute("width", map.cols * px);
  svg.setAttribute("height", map.rows * px);
  const layer = $("layer").value;
  const max = map.channels.map((_, i) => Math.max(0, ...map.cells.map((c) => (c.traffic ? c.traffic[i] : 0))));
  const cells = el("g", { id: "cells" });
  const arrows = el("g", { id: "arrows" });
  const x = (c) => c.col * CELL, y = (c) => (map.rows - 1 - c.row) * CELL;
  for (const c of map.cells) {
    const r = el("rect", {
      class: c.accessible ? "cell" : "cell blocked", x: x(c), y: y(c), width: CELL, height: CELL,
      "data-cell": c.cell, "data-origin": c.origin,
    });
    const fill = cellFill(c, layer, map, max);
    if (fill) r.setAttribute("fill", fill);
    r.addEventListener("mouseenter", () => showCell(map, c));
    cells.append(r);
    if (!c.accessible) continue;
    const cx = x(c) + CELL / 2, cy = y(c) + CELL / 2;
    if (c.top_action === "PICKUP") {
      arrows.append(el("circle", { class: "pickup", cx, cy, r: 1 + 3 * c.top_prob }));
    } else if (STEP[c.top_action]) {
      const [dr, dc] = STEP[c.top_action];
      const len = CELL * c.top_prob / Math.hypot(dr, dc); // a sure move reaches the next cell's edge
      arrows.append(el("line", { class: "arrow", x1: cx, y1: cy, x2: cx + dc * len, y2: cy - dr * len }));
    } else {
      arrows.append(el("rect", { class: "stay", x: cx - 1.5, y: cy - 1.5, width: 3, height: 3 }));
    }
  }
  const pois = el("g", { id: "pois" });
  for (const p of map.pois) {
    const m = el("circle", { class: "poi", cx: p.col * CELL + CELL / 2, cy: (map.rows - 1 - p.row) * CELL + CELL / 2, r: 4 });
    m.append(el("title", {}, `${p.name} (${p.kind})`));
    pois.append(m);
  }
  svg.append(cells, arrows, pois);
  const when = map.now ? "now" : "chosen time";
  const hh = String(Math.floor(map.slot / 12)).padStart(2, "0"), mm = String((map.slot % 12) * 5).padStart(2, "0");
  const day = ["Mon", "Tue", "Wed", "Thu", "Fri", "Sat", "Sun"][map.day];
  if (map.now) { // the pickers show the time the map is of
    $("day").value = String(map.day);
    $("time").value = `${hh}:${mm}`;
  }
  $("map-caption").textContent =
    `${map.city}: ${map.rows} x ${map.cols} cells, ${day} ${hh}:${mm} (${when}), model ${map.model_version}, ` +
    `one forward pass of ${map.cells.filter((c) => c.accessible).length} cells in ${map.inference_ms.toFixed(1)} ms`;
  $("legend").textContent = layer === "origin"
    ? "green live · light blue historical · orange stale · red missing · grey inaccessible"
    : "arrow: most likely move (length = probability) · orange dot: PICKUP · square: STAY · purple: POI · grey: inaccessible";
}

function showCell(map, c) {
  const parts = [`cell ${c.cell} (row ${c.row}, col ${c.col})`];
  if (!c.accessible) parts.push("inaccessible");
  else {
    parts.push(`entropy ${c.entropy.toFixed(2)} nats`);
    parts.push(map.actions.map((a, i) => `${a} ${(c.probs[i] * 100).toFixed(0)}%`).join(" "));
  }
  parts.push(`traffic ${c.origin}` + (c.traffic ? ": " + map.channels.map((n, i) => `${n} ${c.traffic[i].toFixed(1)}`).join(", ") : ""));
  $("cell-info").textContent = parts.join(" · ");
}

function dl(target, rows) {
  const d = $(target);
  d.replaceChildren();
  for (const [k, v] of rows) d.append(el("dt", {}, k), el("dd", {}, v));
}

function drawModels(m) {
  const a = m.active;
  dl("model", [
    ["active", `${a.name}/${a.version}`], ["algorithm", a.algorithm], ["created", a.created_at],
    ["previous", m.previous ? `${m.previous.name}/${m.previous.version}` : "none"],
    ["candidate", m.candidate ? `${m.candidate.model.version} (${m.candidate.role})` : "none"],
  ]);
  const b = $("rollback");
  b.disabled = !m.previous;
  b.textContent = m.previous ? `Roll back to ${m.previous.version}` : "Roll back (no earlier model)";
  const r = $("report");
  r.disabled = !m.report;
  r.textContent = m.report ? "Evaluation report" : "Evaluation report (none bundled)";
  const ev = $("evaluation");
  ev.replaceChildren();
  const mixed = m.evaluation && m.evaluation.mixed;
  if (mixed && mixed.rows && mixed.rows.length) {
    // The measure that counts first: robotaxis beside the humans of the same runs.
    const t = el("table", { id: "mixed-table" });
    t.append(el("caption", {}, `mixed world${mixed.hail ? " with hails" : " without hails"}: robotaxi seek / seek of the humans beside them (below 1: faster)`));
    const head = el("tr");
    for (const h of ["", "robotaxi share", "robotaxi seek min", "human seek min", "ratio"]) head.append(el("th", {}, h));
    t.append(head);
    for (const v of mixed.rows) {
      const r = el("tr");
      const num = (x, d) => (typeof x === "number" ? x.toFixed(d) : "-");
      for (const cell of [v.name, `${Math.round(100 * v.robotaxi_share)} %`, num(v.robotaxi_seek_minutes, 2), num(v.human_seek_minutes, 2), num(v.ratio, 2)]) {
        r.append(el("td", {}, cell));
      }
      t.append(r);
    }
    ev.append(t);
  }
  const rows = Object.entries(m.evaluation || {}).filter(([, v]) => v && v.metrics && v.metrics.mean);
  if (rows.length) {
    const t = el("table", { id: "evaluation-table" });
    t.append(el("caption", {}, "DataEnv, the paper's world (mean over its episodes)"));
    const head = el("tr");
    for (const h of ["", "seek min", "Yuan/h", "success"]) head.append(el("th", {}, h));
    t.append(head);
    for (const [k, v] of rows) {
      const r = el("tr");
      const mean = v.metrics.mean;
      for (const cell of [v.name || k, mean.avg_seek_minutes.toFixed(2), mean.earning_efficiency.toFixed(2), mean.success_rate.toFixed(3)]) {
        r.append(el("td", {}, cell));
      }
      t.append(r);
    }
    ev.append(t);
  }
}

function drawStats(s) {
  const v = s.serving, r = s.readiness, l = v.latency_ms;
  dl("stats", [
    ["status", r.status],
    ["requests/s", v.requests_per_second.toFixed(1)],
    ["latency p50 / p90 / p99", l ? `${l.p50.toFixed(2)} / ${l.p90.toFixed(2)} / ${l.p99.toFixed(2)} ms` : "no requests"],
    ["429 (minute / total)", `${v.rejected_429} / ${v.rejected_429_total}`],
    ["5xx (minute / total)", `${v.errors_5xx} / ${v.errors_5xx_total}`],
    ["decisions dropped (minute / total)", `${v.decisions_dropped} / ${v.decisions_dropped_total}`],
    ["snapshot age", r.snapshot_age_seconds == null ? "never refreshed" : `${r.snapshot_age_seconds.toFixed(1)} s`],
    ["window", `${v.window_seconds.toFixed(0)} s`],
  ]);
}

function drawFleet(f) {
  const body = $("fleet").querySelector("tbody");
  body.replaceChildren();
  const now = Date.now();
  for (const r of f.replicas) {
    const tr = el("tr", { "data-replica": r.replica_id });
    const age = r.snapshot_age_ms == null ? "-" : `${(r.snapshot_age_ms / 1000).toFixed(1)} s`;
    for (const cell of [r.replica_id, `${r.model_name}/${r.model_version}`, r.status + (r.error ? ` (${r.error})` : ""),
      age, `${((now - r.heartbeat_at_ms) / 1000).toFixed(0)} s ago`]) tr.append(el("td", {}, cell));
    body.append(tr);
  }
}

// The off-policy gate's newest verdict on each candidate version (the fleet view's ope_verdicts).
function drawOpe(f) {
  const body = $("ope").querySelector("tbody");
  body.replaceChildren();
  const min = (v) => (v == null ? "-" : v.toFixed(2));
  for (const v of f.ope_verdicts || []) {
    const tr = el("tr", { "data-candidate": `${v.name}/${v.version}`, "data-passed": String(v.passed) });
    for (const cell of [`${v.name}/${v.version} (${v.estimator}, ${v.logs} logs)`, min(v.candidate_estimate),
      min(v.candidate_high), min(v.live_mean)]) tr.append(el("td", {}, cell));
    tr.append(el("td", { title: v.reason }, v.passed ? "passed" : `refused: ${v.reason}`));
    body.append(tr);
  }
}

async function refreshMap() {
  lastMap = await api("GET", "/admin/v1/console/map" + mapQuery());
  drawMap(lastMap);
}

async function refreshSide() {
  const [models, stats] = await Promise.all([api("GET", "/admin/v1/console/models"), api("GET", "/admin/v1/console/stats")]);
  drawModels(models);
  drawStats(stats);
  try {
    const fleet = await api("GET", "/admin/v1/fleet");
    drawFleet(fleet);
    drawOpe(fleet);
  } catch (e) { if (e instanceof Refused) throw e; }
}

async function guarded(what) {
  try {
    await what();
    setStatus(`Connected · updated ${new Date().toLocaleTimeString()}`, "ok");
  } catch (e) {
    setStatus(e instanceof Refused ? `The server ${e.message}` : String(e.message || e), e instanceof Refused ? "refused" : "error");
  }
}

async function rollback() {
  $("rollback").disabled = true;
  await guarded(async () => {
    const m = await api("POST", "/admin/v1/models/rollback");
    $("rollback-result").textContent = `now serving ${m.name}/${m.version}`;
    await refreshSide();
    await refreshMap();
  });
}

// The active model's report page, fetched with the token (a plain link could not send it) and opened from
// memory in a new tab.
async function openReport() {
  await guarded(async () => {
    const resp = await fetch("/admin/v1/console/report", { headers: { Authorization: `Bearer ${token}` } });
    if (!resp.ok) throw new Error(`report: ${resp.status}`);
    const page = new Blob([await resp.arrayBuffer()], { type: "text/html" });
    window.open(URL.createObjectURL(page), "_blank", "noopener");
  });
}

function start() {
  takeTokenFromFragment();
  $("token").value = token;
  $("login").addEventListener("submit", (ev) => {
    ev.preventDefault();
    token = $("token").value;
    sessionStorage.setItem("cac-admin-token", token);
    guarded(async () => { await refreshSide(); await refreshMap(); });
  });
  $("layer").addEventListener("change", () => lastMap && drawMap(lastMap));
  $("refresh").addEventListener("click", () => guarded(refreshMap));
  $("now").addEventListener("change", () => guarded(refreshMap));
  for (const id of ["day", "time"]) {
    $(id).addEventListener("change", () => { $("now").checked = false; guarded(refreshMap); });
  }
  $("rollback").addEventListener("click", rollback);
  $("report").addEventListener("click", openReport);
  if (token) guarded(async () => { await refreshSide(); await refreshMap(); });
  setInterval(() => token && guarded(refreshSide), 2000);
  setInterval(() => token && $("now").checked && guarded(refreshMap), 30000);
}

start();
