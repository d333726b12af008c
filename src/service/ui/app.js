// The covplan dashboard: missions, plan jobs, models and the service, drawn from the public REST API
// only (the same calls any client makes). No library: canvases for the map and the chart.
"use strict";

// Script errors are kept (and shown in the status bar) so that an operator, and the browser test, see them.
window.covplanErrors = [];
function noteError(message) {
  window.covplanErrors.push(String(message));
  const status = document.getElementById("service-status");
  if (status) status.textContent = "script error: " + message;
}
window.addEventListener("error", (e) => noteError(e.message));
window.addEventListener("unhandledrejection", (e) => noteError((e.reason && e.reason.message) || e.reason));

const state = {
  token: sessionStorage.getItem("covplan-token") || "",
  view: "missions",
  pageToken: "",
  nextToken: "",
  missions: [],
  // The server's named sites (ListSites), fetched once.
  sites: null,
  models: [],
  selected: null,
  watch: null,
  // Counts openMission calls: one that a later call overtook while it waited stops there.
  opening: 0,
  jobs: new Map(),
  lastRates: null,
};

// ---- the API --------------------------------------------------------------------------------------

class ApiError extends Error {
  constructor(status, body) {
    super((body && body.error && body.error.message) || `HTTP ${status}`);
    this.status = status;
    this.body = body;
  }
}

function headers(extra) {
  const h = Object.assign({}, extra || {});
  if (state.token) h["Authorization"] = "Bearer " + state.token;
  return h;
}

async function api(method, path, body) {
  const init = { method, headers: headers(body ? { "Content-Type": "application/json" } : {}) };
  if (body) init.body = JSON.stringify(body);
  const r = await fetch(path, init);
  const text = await r.text();
  let json = null;
  try { json = text ? JSON.parse(text) : null; } catch (_) { json = null; }
  if (r.status === 401) { showLogin(); throw new ApiError(401, json); }
  if (!r.ok) throw new ApiError(r.status, json);
  return json === null ? text : json;
}

// Server-Sent Events through fetch, so that the bearer header goes with them (EventSource cannot
// send one). Calls `onEvent(id, data)` per event until `signal` aborts or the stream ends.
async function events(path, signal, onEvent) {
  const r = await fetch(path, { headers: headers({ Accept: "text/event-stream" }), signal });
  if (r.status === 401) { showLogin(); return; }
  if (!r.ok || !r.body) return;
  const reader = r.body.getReader();
  const decoder = new TextDecoder();
  let buffer = "";
  for (;;) {
    const { value, done } = await reader.read();
    if (done) return;
    buffer += decoder.decode(value, { stream: true });
    let end;
    while ((end = buffer.indexOf("\n\n")) >= 0) {
      const block = buffer.slice(0, end);
      buffer = buffer.slice(end + 2);
      let id = null, data = "";
      for (const line of block.split("\n")) {
        if (line.startsWith("id:")) id = line.slice(3).trim();
        else if (line.startsWith("data:")) data += line.slice(5).trim();
      }
      if (data) onEvent(id, JSON.parse(data));
    }
  }
}

const int = (v) => (typeof v === "string" ? Number(v) : v || 0);
const short = (enumName) => (enumName || "").replace(/^[A-Z]+_(STATUS_)?/, "").toLowerCase().replace(/_/g, "-");
const $ = (id) => document.getElementById(id);

function cell(tr, text) {
  const td = document.createElement("td");
  td.textContent = text;
  tr.appendChild(td);
  return td;
}

// ---- login and navigation ------------------------------------------------------------------------

function showLogin() {
  $("login").hidden = false;
  for (const s of document.querySelectorAll("[data-section]")) s.hidden = true;
  $("token").focus();
}

$("login-form").addEventListener("submit", async (e) => {
  e.preventDefault();
  state.token = $("token").value.trim();
  try {
    await api("GET", "/v1/models");
    sessionStorage.setItem("covplan-token", state.token);
    $("login").hidden = true;
    $("login-error").textContent = "";
    show(state.view);
  } catch (err) {
    $("login-error").textContent = err.status === 401 ? "That token was refused." : err.message;
  }
});

function show(view) {
  state.view = view;
  for (const s of document.querySelectorAll("[data-section]")) s.hidden = s.id !== view;
  for (const a of document.querySelectorAll("nav a")) {
    if (a.dataset.view === view) a.setAttribute("aria-current", "page"); else a.removeAttribute("aria-current");
  }
  refresh();
}

window.addEventListener("hashchange", () => show(location.hash.slice(1) || "missions"));

async function refresh() {
  if (!$("login").hidden) return;
  try {
    if (state.view === "missions") await refreshMissions();
    else if (state.view === "jobs") await refreshJobs();
    else if (state.view === "models") await refreshModels();
    else if (state.view === "service") await refreshService();
    const ready = await fetch("/readyz").then((r) => r.json()).catch(() => ({ status: "unreachable" }));
    $("service-status").textContent = "server: " + ready.status;
  } catch (err) {
    if (err.status !== 401) $("service-status").textContent = "error: " + err.message;
  }
}

// ---- missions ------------------------------------------------------------------------------------

async function refreshMissions() {
  const page = await api("GET", "/v1/missions?pageSize=20" + (state.pageToken ? "&pageToken=" + encodeURIComponent(state.pageToken) : ""));
  state.missions = page.missions || [];
  state.nextToken = page.nextPageToken || "";
  $("missions-next").disabled = !state.nextToken;
  const body = $("mission-table").tBodies[0];
  // Rows are rebuilt on every refresh: keyboard focus stays on the same mission.
  const focused = document.activeElement && document.activeElement.dataset && document.activeElement.dataset.mission;
  body.replaceChildren();
  for (const m of state.missions) {
    const tr = document.createElement("tr");
    tr.tabIndex = 0;
    tr.dataset.mission = m.id;
    tr.setAttribute("aria-selected", String(state.selected && state.selected.id === m.id));
    const s = m.state || {};
    cell(tr, m.id);
    cell(tr, short(s.status));
    cell(tr, short(m.task));
    cell(tr, short(m.controller));
    cell(tr, m.model);
    cell(tr, ((s.coverage || 0) * 100).toFixed(1) + " %");
    cell(tr, String(s.step || 0));
    const open = () => openMission(m.id).catch(problem);
    tr.addEventListener("click", open);
    tr.addEventListener("keydown", (e) => { if (e.key === "Enter" || e.key === " ") { e.preventDefault(); open(); } });
    body.appendChild(tr);
    if (focused === m.id) tr.focus();
  }
  if (!state.sites) state.sites = (await api("GET", "/v1/sites")).sites || [];
  fillSiteChoices();
  // Only while nothing was ever asked to open: a refresh that lands while a clicked mission is still
  // loading would otherwise overtake the click and open the first mission instead.
  if (!state.selected && state.opening === 0 && state.missions.length) {
    openMission(state.missions[0].id).catch(problem);
  }
}

function fillSiteChoices() {
  for (const id of ["create-site", "job-site"]) {
    const select = $(id);
    const keep = select.value;
    select.replaceChildren();
    const group = (label, entries) => {
      const g = document.createElement("optgroup");
      g.label = label;
      for (const [value, text] of entries) g.appendChild(new Option(text, value));
      select.appendChild(g);
    };
    group("Sites", (state.sites || []).map((s) => ["site:" + s.name, `${s.name} (${s.waypoints} waypoints)`]));
    group("A mission's site", state.missions.map((m) => ["mission:" + m.id, m.id]));
    if (keep) select.value = keep;
  }
}

// The snapshot a site choice (`site:NAME` or `mission:ID`) names.
function siteOf(choice) {
  const [kind, ...rest] = choice.split(":");
  const name = encodeURIComponent(rest.join(":"));
  return api("GET", kind === "site" ? "/v1/sites/" + name : "/v1/missions/" + name + "/site");
}

$("missions-next").addEventListener("click", () => { state.pageToken = state.nextToken; refreshMissions().catch(problem); });
$("missions-first").addEventListener("click", () => { state.pageToken = ""; refreshMissions().catch(problem); });

// A call that failed where nobody waits for it: said in the status bar (a 401 shows the login instead).
function problem(err) {
  if (err && err.status !== 401) $("service-status").textContent = "error: " + err.message;
}

// A site drawn on a canvas: positions scaled to fit, the static layer (edges, waypoints) drawn once
// into an offscreen canvas that visits update in place, robots drawn on top each frame.
class SiteView {
  // `visited`: the waypoint ids visited so far, and `discovered` those known so far (or null when all
  // are known): sets the caller grows.
  constructor(canvas, site, visited, discovered) {
    this.canvas = canvas;
    this.site = site;
    this.visited = visited || new Set();
    this.discovered = discovered || null;
    this.index = new Map();
    const ws = site.waypoints || [];
    let minX = Infinity, minY = Infinity, maxX = -Infinity, maxY = -Infinity;
    ws.forEach((w, i) => {
      this.index.set(String(w.id), i);
      minX = Math.min(minX, w.x || 0); maxX = Math.max(maxX, w.x || 0);
      minY = Math.min(minY, w.y || 0); maxY = Math.max(maxY, w.y || 0);
    });
    const pad = 12, W = canvas.width, H = canvas.height;
    const scale = Math.min((W - 2 * pad) / Math.max(maxX - minX, 1e-9), (H - 2 * pad) / Math.max(maxY - minY, 1e-9));
    this.project = (x, y) => [pad + (x - minX) * scale, H - pad - (y - minY) * scale];
    this.xy = ws.map((w) => this.project(w.x || 0, w.y || 0));
    this.radius = Math.max(1.2, Math.min(4, scale * 0.35 * Math.sqrt((maxX - minX) * (maxY - minY) / Math.max(ws.length, 1))));
    this.base = document.createElement("canvas");
    this.base.width = W;
    this.base.height = H;
    this.drawBase();
  }

  point(id) {
    const i = this.index.get(String(id));
    return i === undefined ? null : this.xy[i];
  }

  drawBase() {
    const g = this.base.getContext("2d");
    const css = getComputedStyle(document.documentElement);
    g.clearRect(0, 0, this.base.width, this.base.height);
    g.strokeStyle = css.getPropertyValue("--edge");
    g.lineWidth = 1;
    g.beginPath();
    for (const e of this.site.edges || []) {
      const a = this.point(e.a), b = this.point(e.b);
      if (a && b) { g.moveTo(a[0], a[1]); g.lineTo(b[0], b[1]); }
    }
    g.stroke();
    const colour = (name) => css.getPropertyValue(name);
    const known = this.discovered;
    // While discovery runs, the frontier is what is known next to what is not; else the site's flags.
    const frontier = new Set();
    if (known) {
      for (const e of this.site.edges || []) {
        const [a, b] = [String(e.a), String(e.b)];
        if (known.has(a) && !known.has(b)) frontier.add(a);
        if (known.has(b) && !known.has(a)) frontier.add(b);
      }
    }
    (this.site.waypoints || []).forEach((w, i) => {
      const id = String(w.id);
      if (known && !known.has(id)) { this.dot(g, this.xy[i], colour("--undiscovered")); return; }
      const state = this.visited.has(id) ? "--visited" : w.interest ? "--interest" : "--plain";
      this.dot(g, this.xy[i], colour(state));
      if (known ? frontier.has(id) : w.frontier) {
        g.strokeStyle = css.getPropertyValue("--frontier");
        g.beginPath(); g.arc(this.xy[i][0], this.xy[i][1], this.radius + 1.5, 0, 2 * Math.PI); g.stroke();
      }
    });
  }

  dot(g, p, colour) {
    g.fillStyle = colour;
    g.beginPath();
    g.arc(p[0], p[1], this.radius, 0, 2 * Math.PI);
    g.fill();
  }

  visit(ids) {
    const g = this.base.getContext("2d");
    const colour = getComputedStyle(document.documentElement).getPropertyValue("--visited");
    for (const id of ids) { const p = this.point(id); if (p) this.dot(g, p, colour); }
  }

  // Draws the base, then `paths` (walks) and `robots` ([x, y] each).
  frame(robots, paths) {
    const g = this.canvas.getContext("2d");
    g.clearRect(0, 0, this.canvas.width, this.canvas.height);
    g.drawImage(this.base, 0, 0);
    for (const [colour, points] of paths || []) {
      g.strokeStyle = colour;
      g.lineWidth = 2.5;
      g.beginPath();
      points.forEach((p, i) => (i ? g.lineTo(p[0], p[1]) : g.moveTo(p[0], p[1])));
      g.stroke();
    }
    const colour = getComputedStyle(document.documentElement).getPropertyValue("--robot");
    g.fillStyle = colour;
    for (const p of robots || []) { g.beginPath(); g.arc(p[0], p[1], this.radius + 2, 0, 2 * Math.PI); g.fill(); }
  }
}

// The open mission: its site, robots moving between the waypoints of consecutive events, and the
// coverage chart.
const live = {
  view: null, from: new Map(), to: new Map(), at: 0, gap: 500, series: [], frames: 0, fpsAt: 0, fps: 0,
};
window.covplanDashboard = live;

async function openMission(id) {
  const opening = ++state.opening;
  const site = await api("GET", "/v1/missions/" + encodeURIComponent(id) + "/site");
  const mission = await api("GET", "/v1/missions/" + encodeURIComponent(id));
  if (opening !== state.opening) return;
  if (state.watch) state.watch.abort();
  state.selected = mission;
  for (const tr of $("mission-table").tBodies[0].rows) tr.setAttribute("aria-selected", String(tr.dataset.mission === id));
  $("mission-view").hidden = false;
  $("mission-id").textContent = id;
  // A simulated exploration mission's events say what the robots discovered: the rest is drawn as
  // undiscovered. Other missions' sites are known whole.
  live.discovered = mission.task === "TASK_EXPLORATION" && mission.simulated ? new Set() : null;
  live.visited = new Set();
  live.view = new SiteView($("map"), site, live.visited, live.discovered);
  live.site = site;
  live.model = mission.model;
  live.decisions = null;
  live.series = [];
  live.from = new Map(); live.to = new Map(); live.fromXY = null; live.toXY = null;
  $("interest").textContent = String((site.waypoints || []).filter((w) => w.interest).length);
  const controller = new AbortController();
  state.watch = controller;
  live.first = true;
  // The watch's first event is the state now, with everything visited and discovered so far; then live.
  const path = "/v1/missions/" + encodeURIComponent(id) + "/events";
  events(path, controller.signal, (_, e) => {
    if (live.first) history(path, int(e.eventId), controller.signal).catch(() => {});
    onStep(e);
  }).catch(() => {});
}

// The chart's past: the episode's coverage from the stored log (a durable store keeps the last
// thousand events), read up to the state the view opened on and put before the live points.
async function history(path, upTo, signal) {
  const stop = new AbortController();
  signal.addEventListener("abort", () => stop.abort());
  let past = [];
  await events(path + "?afterEventId=0", stop.signal, (_, e) => {
    if (int(e.eventId) >= upTo) { stop.abort(); return; }
    if (int(e.step) === 0) past = [];
    past.push([int(e.step), (e.coverage || 0) * 100]);
  }).catch(() => {});
  if (signal.aborted || !past.length) return;
  const from = live.series.length ? live.series[0][0] : Infinity;
  live.series = past.filter((p) => p[0] < from).concat(live.series);
  drawChart();
}

function onStep(e) {
  const now = performance.now();
  if (live.at) live.gap = Math.min(2000, Math.max(50, now - live.at));
  live.at = now;
  live.from = live.to;
  live.to = new Map((e.robots || []).map((r) => [String(r.robot), String(r.waypoint)]));
  if (live.from.size === 0) live.from = live.to;
  // Continuous-time missions send each robot's position along its edge: glide between those instead.
  live.fromXY = live.toXY;
  live.toXY = new Map((e.robots || []).filter((r) => r.x !== undefined && r.y !== undefined).map((r) => [String(r.robot), [r.x, r.y]]));
  const found = (e.newlyDiscovered || []).map(String);
  const first = live.first;
  live.first = false;
  if (int(e.step) === 0) {
    // An episode starts (again): nothing visited, only what its start discovers known.
    live.series = [];
    live.visited.clear();
    if (live.discovered) live.discovered.clear();
  }
  if (live.discovered) for (const w of found) live.discovered.add(w);
  for (const w of e.newlyVisited || []) live.visited.add(String(w));
  // A step that discovered waypoints moves the frontier: the whole base again. Else only the visits.
  if (first || int(e.step) === 0 || (live.discovered && found.length)) live.view.drawBase();
  else live.view.visit(e.newlyVisited || []);
  live.decisions = null;
  live.series.push([int(e.step), (e.coverage || 0) * 100]);
  if (live.series.length > 5000) live.series.shift();
  $("step").textContent = String(int(e.step));
  $("coverage").textContent = ((e.coverage || 0) * 100).toFixed(1) + " %";
  $("visited").textContent = String(int(e.visited));
  $("mission-status").textContent = short(e.status);
  drawChart();
}

function robotPoints() {
  const t = Math.min(1, (performance.now() - live.at) / live.gap);
  const out = [];
  for (const [robot, w] of live.to) {
    const xy = live.toXY && live.toXY.get(robot);
    const b = xy ? live.view.project(xy[0], xy[1]) : live.view.point(w);
    const before = xy && live.fromXY && live.fromXY.get(robot);
    const a = before ? live.view.project(before[0], before[1]) : (live.view.point(live.from.get(robot) || w) || b);
    if (b) out.push([a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, robot, w]);
  }
  return out;
}

live.robotPoints = robotPoints;

function tick(now) {
  if (live.view && !$("mission-view").hidden && state.view === "missions") {
    live.view.frame(robotPoints());
    live.frames++;
  }
  if (now - live.fpsAt >= 1000) {
    live.fps = Math.round((live.frames * 1000) / (now - live.fpsAt || 1));
    live.frames = 0;
    live.fpsAt = now;
    $("fps").textContent = live.fps + " fps";
  }
  requestAnimationFrame(tick);
}
requestAnimationFrame(tick);

// A robot's decision as the mission's model makes it on the state now: a stateless NextActions call on
// the site with the robots where they stand and the visited waypoints no longer of interest. Made on
// hover, at most once per step.
async function decisions() {
  if (live.decisions) return live.decisions;
  const site = live.site;
  const snapshot = {
    waypoints: (site.waypoints || []).map((w) => Object.assign({}, w, { interest: w.interest && !live.visited.has(String(w.id)) })),
    edges: site.edges || [],
    robots: [...live.to].map(([robot, waypoint]) => ({ id: robot, waypoint })),
  };
  const answer = await api("POST", "/v1/next-actions", { snapshot, model: live.model });
  live.decisions = new Map((answer.actions || []).map((a) => [String(a.robot), a]));
  return live.decisions;
}

let hovering = null;
$("map").addEventListener("mousemove", (e) => {
  if (!live.view) return;
  const rect = e.target.getBoundingClientRect();
  const x = ((e.clientX - rect.left) * e.target.width) / rect.width, y = ((e.clientY - rect.top) * e.target.height) / rect.height;
  const near = robotPoints().find((p) => Math.hypot(p[0] - x, p[1] - y) < 8);
  if (!near) { hovering = null; $("robot-tip").textContent = "Hover a robot to see its candidates."; return; }
  if (hovering === near[2]) return;
  hovering = near[2];
  showDecision(near[2]).catch(problem);
});

async function showDecision(robot) {
  const at = live.to.get(robot);
  $("robot-tip").textContent = `robot ${robot} at waypoint ${at}: asking ${live.model}…`;
  const action = (await decisions()).get(robot);
  if (!action || hovering !== robot) return;
  const candidates = (action.candidates || [])
    .map((c) => `${c.waypoint}: ${((c.probability || 0) * 100).toFixed(0)} %`)
    .join(", ");
  $("robot-tip").textContent = `robot ${robot} at waypoint ${at} → ${action.nextWaypoint}; candidates ${candidates}`;
}

function drawChart() {
  const c = $("chart"), g = c.getContext("2d");
  const L = 62, R = 10, T = 10, B = 34, W = c.width - L - R, H = c.height - T - B;
  g.clearRect(0, 0, c.width, c.height);
  const maxStep = Math.max(1, ...live.series.map((p) => p[0]));
  g.strokeStyle = "#4a4a4a"; g.fillStyle = "#1a1a1a"; g.lineWidth = 1; g.font = "12px system-ui";
  g.beginPath(); g.moveTo(L, T); g.lineTo(L, T + H); g.lineTo(L + W, T + H); g.stroke();
  for (const v of [0, 25, 50, 75, 100]) {
    const y = T + H - (v / 100) * H;
    g.fillText(String(v), L - 28, y + 4);
  }
  g.fillText("step", L + W / 2 - 12, c.height - 6);
  g.fillText(String(maxStep), L + W - 24, T + H + 16);
  g.fillText("0", L - 3, T + H + 16);
  g.save(); g.translate(16, T + H / 2 + 36); g.rotate(-Math.PI / 2); g.fillText("coverage (%)", 0, 0); g.restore();
  g.strokeStyle = getComputedStyle(document.documentElement).getPropertyValue("--visited");
  g.lineWidth = 2;
  g.beginPath();
  live.series.forEach(([s, v], i) => {
    const x = L + (s / maxStep) * W, y = T + H - (v / 100) * H;
    if (i) g.lineTo(x, y); else g.moveTo(x, y);
  });
  g.stroke();
}

$("create-form").addEventListener("submit", async (e) => {
  e.preventDefault();
  const from = $("create-site").value;
  try {
    const site = await siteOf(from);
    const n = Math.max(1, Number($("create-robots").value));
    // The team starts where the site's robots started, then on waypoints spread over the site.
    const ws = site.waypoints || [];
    const starts = (site.robots || []).map((r) => r.waypoint);
    for (let i = 0; starts.length < n && i < ws.length; i++) {
      const w = ws[Math.floor((i * 7919) % ws.length)].id;
      if (!starts.includes(w)) starts.push(w);
    }
    site.robots = starts.slice(0, n).map((w, i) => ({ id: i + 1, waypoint: w }));
    const body = {
      snapshot: site,
      task: $("create-task").value,
      controller: $("create-controller").value,
      simulate: { tickHz: Number($("create-hz").value), horizon: Number($("create-steps").value) },
    };
    // Continuous time: robots glide along edges at this speed, deciding at 10 Hz of simulated time.
    if ($("create-speed").value) body.simulate.speed = Number($("create-speed").value);
    if ($("create-model").value) body.model = $("create-model").value;
    const m = await api("POST", "/v1/missions", body);
    $("create-result").textContent = "created " + m.id;
    await refreshMissions();
    await openMission(m.id);
  } catch (err) {
    $("create-result").textContent = "not created: " + err.message;
  }
});

// ---- plan jobs -----------------------------------------------------------------------------------

const PALETTE = ["#1c4ed8", "#c2255c", "#2b8a3e", "#e67700", "#6b21a8", "#0b7285", "#5f3dc4", "#a61e1e", "#364fc7", "#087f5b"];
let walkView = null;

$("job-form").addEventListener("submit", (e) => {
  e.preventDefault();
  planJob().catch(problem);
});

async function planJob() {
  const site = await siteOf($("job-site").value);
  const job = await api("POST", "/v1/plan-jobs", {
    snapshot: site,
    horizon: Number($("job-horizon").value),
    timeLimitMs: Math.round(Number($("job-time").value) * 1000),
    seed: 1,
  });
  state.jobs.set(job.id, { job, site });
  await refreshJobs();
}

async function refreshJobs() {
  if (!state.missions.length) await refreshMissions().catch(() => {});
  const body = $("job-table").tBodies[0];
  body.replaceChildren();
  for (const [id, entry] of state.jobs) {
    const ended = !["JOB_STATUS_QUEUED", "JOB_STATUS_RUNNING"].includes(entry.job.status);
    if (!(ended && entry.drawn)) {
      try { entry.job = await api("GET", "/v1/plan-jobs/" + encodeURIComponent(id)); } catch (_) { /* removed */ }
    }
    const j = entry.job;
    const tr = document.createElement("tr");
    tr.dataset.job = id;
    cell(tr, id);
    cell(tr, short(j.status));
    cell(tr, String(j.bestStops || 0));
    cell(tr, String(int(j.iterations)));
    cell(tr, ((j.elapsedMs || 0) / 1000).toFixed(1));
    cell(tr, j.result ? `${j.result.covered || 0} of ≤ ${j.result.upperBound || 0}` : "");
    body.appendChild(tr);
    if (j.result && !entry.drawn) { drawWalks(entry); entry.drawn = true; }
  }
}

function drawWalks(entry) {
  walkView = new SiteView($("walks"), entry.site);
  const paths = (entry.job.result.walks || []).map((w, i) => [PALETTE[i % PALETTE.length], (w.waypoints || []).map((id) => walkView.point(id)).filter(Boolean)]);
  walkView.frame([], paths);
  $("walks").dataset.walks = String(paths.length);
  const legend = $("walk-legend");
  legend.replaceChildren();
  (entry.job.result.walks || []).forEach((w, i) => {
    const li = document.createElement("li");
    li.innerHTML = `<span class="swatch" style="background:${PALETTE[i % PALETTE.length]}"></span>`;
    li.append("robot " + w.robot);
    legend.appendChild(li);
  });
}

// ---- models and service --------------------------------------------------------------------------

async function refreshModels() {
  const answer = await api("GET", "/v1/models");
  state.models = answer.models || [];
  const body = $("model-table").tBodies[0];
  body.replaceChildren();
  for (const m of state.models) {
    const tr = document.createElement("tr");
    cell(tr, m.name + (m.isDefault ? " (default)" : ""));
    cell(tr, m.version);
    cell(tr, short(m.task));
    cell(tr, short(m.architecture));
    cell(tr, String(m.k || 0));
    cell(tr, String(m.parameters || 0));
    let figures = "";
    try {
      const manifest = JSON.parse(m.manifestJson || "{}");
      const ev = manifest.evaluation || manifest.eval || {};
      figures = Object.entries(ev).slice(0, 4).map(([k, v]) => `${k}: ${typeof v === "object" ? JSON.stringify(v) : v}`).join("; ");
    } catch (_) { figures = ""; }
    cell(tr, figures);
    body.appendChild(tr);
  }
  const errors = $("model-errors");
  errors.replaceChildren();
  for (const e of answer.loadErrors || []) {
    const li = document.createElement("li");
    li.textContent = `${e.model}: ${e.error}`;
    errors.appendChild(li);
  }
  const select = $("create-model");
  const keep = select.value;
  select.replaceChildren(new Option("the task's default", ""));
  for (const m of state.models) select.appendChild(new Option(`${m.name}@${m.version}`, m.name));
  select.value = keep;
}

async function refreshService() {
  const ready = await fetch("/readyz").then((r) => r.json()).catch(() => ({ status: "unreachable" }));
  const text = await api("GET", "/metrics");
  const value = (name) => {
    const line = text.split("\n").find((l) => l.startsWith(name + " ") || l.startsWith(name + "{"));
    return line ? Number(line.split(" ").pop()) : 0;
  };
  const facts = {
    readiness: ready.status,
    store: ready.store || "",
    "default model": ready.default_model || "",
    "queue depth": value("covplan_queue_depth"),
    "plan jobs active": value("covplan_plan_jobs_active"),
    missions: value("covplan_missions"),
  };
  const dl = $("service-facts");
  dl.replaceChildren();
  for (const [k, v] of Object.entries(facts)) {
    const dt = document.createElement("dt"); dt.textContent = k;
    const dd = document.createElement("dd"); dd.textContent = String(v);
    dl.append(dt, dd);
  }
  const counts = new Map();
  for (const line of text.split("\n")) {
    const m = line.match(/^covplan_requests_total\{([^}]*)\} ([0-9.e+]+)/);
    if (!m) continue;
    const op = (m[1].match(/operation="([^"]*)"/) || [])[1] || "unknown";
    counts.set(op, (counts.get(op) || 0) + Number(m[2]));
  }
  const now = performance.now();
  const body = $("rate-table").tBodies[0];
  body.replaceChildren();
  for (const [op, n] of counts) {
    const before = state.lastRates && state.lastRates.counts.get(op);
    const rate = before === undefined ? 0 : ((n - before) * 1000) / (now - state.lastRates.at);
    const tr = document.createElement("tr");
    cell(tr, op);
    cell(tr, rate.toFixed(1));
    body.appendChild(tr);
  }
  state.lastRates = { counts, at: now };
}

// ---- start ---------------------------------------------------------------------------------------

show(location.hash.slice(1) || "missions");
refreshModels().catch(() => {});
setInterval(refresh, 2000);
