// The fastadapt dashboard: plain JavaScript against the API, with a dashboard key kept in this
// tab's sessionStorage. Three views: people (searchable, paginated), a person, the embedding map.
"use strict";

const PAGE = 25;
const $ = (id) => document.getElementById(id);
const state = { offset: 0, total: 0, query: "", selected: null, similar: [], map: null };

function key() { return sessionStorage.getItem("fastadapt-key"); }

async function api(path) {
  const r = await fetch(path, { headers: { Authorization: `Bearer ${key()}` } });
  if (r.status === 401 || r.status === 403) {
    sessionStorage.removeItem("fastadapt-key");
    showLogin(r.status === 403 ? "This key's role may not read the dashboard." : "Unknown or revoked key.");
    throw new Error(String(r.status));
  }
  if (!r.ok) throw new Error(`${r.status} ${(await r.json()).message || ""}`);
  return r.json();
}

function text(tag, value, cls) {
  const el = document.createElement(tag);
  el.textContent = value;
  if (cls) el.className = cls;
  return el;
}

function when(iso) { return new Date(iso).toLocaleString(); }
function pct(x) { return x === null || x === undefined ? "–" : `${(100 * x).toFixed(1)} %`; }

function show(view) {
  for (const id of ["people", "person", "map", "login"]) $(id).hidden = id !== view;
  for (const b of document.querySelectorAll("nav [data-view]")) b.setAttribute("aria-pressed", String(b.dataset.view === view));
}

function showLogin(message) {
  show("login");
  $("login-error").textContent = message || "";
  $("key").focus();
}

async function health() {
  let ready = "unknown";
  try {
    const r = await fetch("/readyz");
    const body = await r.json();
    ready = r.ok ? "ready" : `not ready: ${body.reason}`;
  } catch (e) { ready = "unreachable"; }
  let model = "";
  try {
    const m = await api("/model");
    model = `model ${m.model_version} (${m.method})`;
    const w = m.window_model;
    if (w) model += `, window model ${w.model_version} (H = ${w.window})`;
  } catch (e) { /* login */ }
  $("service").textContent = `${model} · service ${ready}`;
  $("service").className = ready === "ready" ? "ok" : "error";
}

async function loadSummary() {
  const s = await api("/dashboard/summary");
  const last = s.adaptations_per_day.at(-1);
  $("summary").textContent = `${s.people} people, ${s.versions} versions kept; median gain of adaptation ` +
    `${pct(s.median_gain)}` + (last ? `; ${last.adaptations} adaptations on ${last.day}` : "");
}

function personCell(userId) {
  const link = text("a", userId);
  link.href = `#person/${encodeURIComponent(userId)}`;
  const td = document.createElement("td");
  td.append(link);
  return td;
}

async function loadPeople() {
  const q = encodeURIComponent(state.query);
  const page = await api(`/users?offset=${state.offset}&limit=${PAGE}&q=${q}`);
  state.total = page.total;
  const rows = $("people-rows");
  rows.replaceChildren();
  for (const u of page.users) {
    const tr = document.createElement("tr");
    tr.append(personCell(u.user_id), text("td", u.current_version), text("td", when(u.updated_at)));
    rows.append(tr);
  }
  const last = Math.min(state.offset + PAGE, page.total);
  $("page-info").textContent = page.total ? `${state.offset + 1}–${last} of ${page.total}` : "nobody";
  $("prev").disabled = state.offset === 0;
  $("next").disabled = last >= page.total;
}

function exp(x) { return x === null || x === undefined ? "–" : x.toExponential(3); }

// Live quality: what this process scored and what the others published (the first page: those in
// drift first, then the most recently scored).
async function loadQuality() {
  const page = await api("/dashboard/quality?limit=100");
  const rows = $("live-rows");
  rows.replaceChildren();
  for (const q of page.people) {
    const tr = document.createElement("tr");
    if (q.drift.state === "drift") tr.className = "drift";
    const ratio = q.live_mse === null ? "–" : (q.live_mse / q.support_mse).toFixed(2);
    tr.append(personCell(q.user_id), text("td", q.drift.state.replace("_", " ")), text("td", exp(q.live_mse)),
      text("td", exp(q.support_mse)), text("td", ratio), text("td", pct(q.live_gain)), text("td", q.rows_in_span));
    rows.append(tr);
  }
  const drifting = page.people.filter((q) => q.drift.state === "drift").length;
  const shown = page.total > page.people.length ? `, the first ${page.people.length} shown` : "";
  $("live-info").textContent = page.people.length
    ? `${page.total} people streamed${shown}, ${drifting} of them in drift`
    : "nobody streamed yet";
}

async function openPerson(userId) {
  show("person");
  state.selected = userId;
  $("person-title").textContent = userId;
  const [reports, similar] = await Promise.all([
    api(`/users/${encodeURIComponent(userId)}/reports?limit=1000`),
    api(`/users/${encodeURIComponent(userId)}/similar?k=5`).catch(() => ({ similar: [] })),
  ]);
  const body = $("versions");
  body.replaceChildren();
  for (const r of reports.reports) {
    const tr = document.createElement("tr");
    for (const v of [r.version, r.model_version, r.support_mse_before.toExponential(3), r.support_mse_after.toExponential(3),
      pct(r.gain), r.n_support, r.created_by || "–", when(r.created_at)]) tr.append(text("td", v));
    body.append(tr);
  }
  state.similar = similar.similar.map((n) => n.user_id);
  const list = $("similar");
  list.replaceChildren();
  for (const n of similar.similar) {
    const li = document.createElement("li");
    const a = text("a", n.user_id);
    a.href = `#person/${encodeURIComponent(n.user_id)}`;
    li.append(a, ` (distance ${n.distance.toFixed(4)})`);
    list.append(li);
  }
  drawGains(reports.reports);
  try {
    const q = await api(`/users/${encodeURIComponent(userId)}/quality`);
    const drift = q.drift.state.replace("_", " ");
    // Rows scored earlier but none in the span (the stream stopped): the drift state still holds.
    $("person-live").textContent = q.rows_scored === 0 ? "No live rows scored yet for this version." :
      q.live_mse === null ? `No rows in the last ${q.span_s} s (${q.rows_scored} scored; ${drift})` :
      `Live MSE ${exp(q.live_mse)} against ${exp(q.support_mse)} on the support (${drift}), ` +
      `${q.rows_in_span} rows in the last ${q.span_s} s` + regionText(q.region);
    $("person-live").className = q.drift.state === "drift" ? "error" : "";
  } catch (e) { $("person-live").textContent = ""; }
}

// The streams' regions beside live quality: do they cover what they say? (docs/OPERATIONS.md)
function regionText(r) {
  if (!r) return "";
  return `; its ${(100 * r.level).toFixed(0)} % region covered ${(100 * r.coverage).toFixed(1)} % of ` +
    `${r.rows} next positions, mean radius ${r.mean_radius.toPrecision(3)}`;
}

function drawGains(reports) {
  const c = $("gain-chart");
  const g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  const pad = 36, w = c.width - 2 * pad, h = c.height - 2 * pad;
  const gains = reports.map((r) => r.gain);
  const lo = Math.min(0, ...gains), hi = Math.max(0.01, ...gains);
  const y = (v) => pad + h - ((v - lo) / (hi - lo)) * h;
  g.strokeStyle = "#d6dbe3"; g.fillStyle = "#5b6472"; g.font = "12px system-ui";
  g.beginPath(); g.moveTo(pad, y(0)); g.lineTo(pad + w, y(0)); g.stroke();
  g.fillText(pct(hi), 2, y(hi) + 4); g.fillText("0", 2, y(0) + 4);
  const bw = Math.max(4, Math.min(40, w / Math.max(1, gains.length) - 4));
  reports.forEach((r, i) => {
    const x = pad + (i + 0.5) * (w / gains.length) - bw / 2;
    g.fillStyle = r.gain >= 0 ? "#1f5fbf" : "#b42318";
    g.fillRect(x, Math.min(y(0), y(r.gain)), bw, Math.abs(y(r.gain) - y(0)));
    g.fillStyle = "#5b6472";
    g.fillText(`v${r.version}`, x, pad + h + 16);
  });
}

async function openMap() {
  show("map");
  state.map = await api("/dashboard/map");
  const ev = state.map.explained_variance;
  $("map-info").textContent = `${state.map.people} people · the two axes explain ${pct(ev[0])} and ${pct(ev[1])} ` +
    `of the embeddings' variance` + (state.selected ? ` · ${state.selected} in red, the 5 most similar in amber` : "");
  drawMap();
}

function mapLayout() {
  const c = $("map-canvas"), pts = state.map.points, pad = 24;
  const xs = pts.map((p) => p.x), ys = pts.map((p) => p.y);
  const [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
  const sx = (c.width - 2 * pad) / ((x1 - x0) || 1), sy = (c.height - 2 * pad) / ((y1 - y0) || 1);
  return pts.map((p) => ({ id: p.user_id, px: pad + (p.x - x0) * sx, py: c.height - pad - (p.y - y0) * sy }));
}

function drawMap() {
  const c = $("map-canvas"), g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  state.layout = mapLayout();
  const near = new Set(state.similar);
  for (const p of state.layout) {  // one canvas layer, however many people
    const chosen = p.id === state.selected, close = near.has(p.id);
    g.fillStyle = chosen ? "#b42318" : close ? "#f2b01e" : "rgba(31, 95, 191, 0.55)";
    g.beginPath(); g.arc(p.px, p.py, chosen || close ? 6 : 3, 0, 2 * Math.PI); g.fill();
  }
}

function pointAt(event) {
  const c = $("map-canvas"), box = c.getBoundingClientRect();
  const x = (event.clientX - box.left) * (c.width / box.width), y = (event.clientY - box.top) * (c.height / box.height);
  let best = null, bestD = 64;  // within 8 px
  for (const p of state.layout || []) {
    const d = (p.px - x) ** 2 + (p.py - y) ** 2;
    if (d < bestD) { best = p; bestD = d; }
  }
  return best;
}

function route() {
  if (!key()) return showLogin();
  const hash = decodeURIComponent(location.hash.slice(1));
  health();
  if (hash.startsWith("person/")) return openPerson(hash.slice(7));
  if (hash === "map") return openMap();
  show("people");
  loadSummary();
  loadQuality();
  return loadPeople();
}

setInterval(() => { if (key() && !$("people").hidden) loadQuality().catch(() => {}); }, 2000);

$("login").addEventListener("submit", (e) => {
  e.preventDefault();
  sessionStorage.setItem("fastadapt-key", $("key").value.trim());
  $("key").value = "";
  route();
});
$("logout").addEventListener("click", () => { sessionStorage.removeItem("fastadapt-key"); showLogin(); });
for (const b of document.querySelectorAll("nav [data-view]")) {
  b.addEventListener("click", () => { location.hash = b.dataset.view === "map" ? "map" : ""; route(); });
}
let typing;
$("search").addEventListener("input", (e) => {
  clearTimeout(typing);
  typing = setTimeout(() => { state.query = e.target.value.trim(); state.offset = 0; loadPeople(); }, 200);
});
$("prev").addEventListener("click", () => { state.offset = Math.max(0, state.offset - PAGE); loadPeople(); });
$("next").addEventListener("click", () => { state.offset += PAGE; loadPeople(); });
$("back").addEventListener("click", () => { location.hash = ""; });
$("show-on-map").addEventListener("click", () => { location.hash = "map"; });
$("map-canvas").addEventListener("mousemove", (e) => {
  const p = pointAt(e), tip = $("tooltip");
  tip.hidden = !p;
  if (p) { tip.textContent = p.id; tip.style.left = `${e.offsetX + 12}px`; tip.style.top = `${e.offsetY + 12}px`; }
});
$("map-canvas").addEventListener("click", (e) => {
  const p = pointAt(e);
  if (p) location.hash = `person/${encodeURIComponent(p.id)}`;
});
window.addEventListener("hashchange", route);
route();
