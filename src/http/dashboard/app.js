// The hilt dashboard: plain JS over the public HTTP API (api/openapi.yaml), no framework.
// The token lives in sessionStorage; every API call sends it as a bearer token; a 401 asks again.
"use strict";

const TOKEN_KEY = "hilt.token";
const CURVES_KEY = "hilt.curves.";
const REFRESH_MS = 3000;
// Browsers open at most 6 HTTP/1.1 connections to a host: leave some for the API calls.
const MAX_STREAMS = 3;
// Beyond this many points a curve keeps every other one (the plot has far fewer pixels).
const MAX_POINTS = 20000;
// An episode the policy does not end by then is stopped here.
const MAX_EPISODE_STEPS = 2000;
const SVG_NS = "http://www.w3.org/2000/svg";

const $ = (id) => document.getElementById(id);

/** Builds an element; strings become text nodes (never HTML: names come from users). */
function h(tag, attrs, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") el.className = v;
    else if (k === "text") el.textContent = v;
    else if (k.startsWith("on")) el.addEventListener(k.slice(2), v);
    else if (k.startsWith("data-")) el.dataset[k.slice(5).replace(/-(.)/g, (_, c) => c.toUpperCase())] = v;
    else el.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children.flat()) {
    if (c === null || c === undefined || c === false) continue;
    el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return el;
}

function svg(tag, attrs, text) {
  const el = document.createElementNS(SVG_NS, tag);
  for (const [k, v] of Object.entries(attrs || {})) el.setAttribute(k, v);
  if (text !== undefined) el.textContent = text;
  return el;
}

const fmtInt = (n) => (n === null || n === undefined ? "–" : Number(n).toLocaleString("en-US"));
const fmtPct = (x) => (x === null || x === undefined ? "–" : (100 * x).toFixed(x === 1 ? 0 : 1) + "%");
function fmtNum(x) {
  if (x === null || x === undefined || !Number.isFinite(x)) return "–";
  const a = Math.abs(x);
  if (a !== 0 && (a < 0.01 || a >= 1e5)) return x.toExponential(2);
  return x.toFixed(a < 10 ? 3 : a < 100 ? 2 : 1);
}
function fmtDuration(s) {
  if (s === null || s === undefined || !Number.isFinite(s)) return "–";
  if (s < 60) return Math.round(s) + " s";
  if (s < 3600) return Math.floor(s / 60) + " min " + String(Math.round(s % 60)).padStart(2, "0") + " s";
  return Math.floor(s / 3600) + " h " + String(Math.round((s % 3600) / 60)).padStart(2, "0") + " min";
}
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

// ---------------------------------------------------------------- API and token

class AuthError extends Error {}
class ApiError extends Error {
  constructor(status, detail, problem) {
    super(detail);
    this.status = status;
    this.problem = problem;
  }
}

const auth = {
  get token() { return sessionStorage.getItem(TOKEN_KEY); },
  set token(t) {
    if (t) sessionStorage.setItem(TOKEN_KEY, t);
    else sessionStorage.removeItem(TOKEN_KEY);
  },
};

async function problemOf(res) {
  try {
    const p = await res.json();
    return { detail: (p.detail || res.statusText) + (p.pointer ? ` (${p.pointer})` : ""), problem: p };
  } catch (_) {
    return { detail: `${res.status} ${res.statusText}`, problem: null };
  }
}

async function api(method, path, body, signal) {
  const token = auth.token;
  if (!token) throw new AuthError("no token");
  const headers = { Authorization: `Bearer ${token}` };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const res = await fetch(path, {
    method, headers, signal, cache: "no-store",
    body: body === undefined ? undefined : JSON.stringify(body),
  });
  if (res.status === 401) {
    const { detail } = await problemOf(res);
    askForToken(`The server refused the token: ${detail}`);
    throw new AuthError(detail);
  }
  if (!res.ok) {
    const { detail, problem } = await problemOf(res);
    throw new ApiError(res.status, detail, problem);
  }
  return res.status === 204 ? null : res.json();
}

/** Every item of a paginated listing. */
async function listAll(path) {
  const items = [];
  let cursor = null;
  for (;;) {
    const sep = path.includes("?") ? "&" : "?";
    const page = await api("GET", `${path}${sep}limit=500${cursor ? `&cursor=${encodeURIComponent(cursor)}` : ""}`);
    items.push(...page.items);
    if (!page.next_cursor) return items;
    cursor = page.next_cursor;
  }
}

function askForToken(message) {
  stopAll();
  auth.token = null;
  const err = $("login-error");
  err.hidden = !message;
  err.textContent = message || "";
  $("token").value = "";
  const dialog = $("login");
  if (!dialog.open) dialog.showModal();
  $("token").focus();
}

async function signIn(event) {
  event.preventDefault();
  const token = $("token").value.trim();
  if (!token) return;
  $("login-submit").disabled = true;
  auth.token = token;
  try {
    await api("GET", "/v1/datasets?limit=1");
    $("login").close();
    $("login-error").hidden = true;
    start();
  } catch (e) {
    if (!(e instanceof AuthError)) {
      auth.token = null;
      $("login-error").hidden = false;
      $("login-error").textContent = `Cannot reach the API: ${e.message}`;
    }
  } finally {
    $("login-submit").disabled = false;
  }
}

// ---------------------------------------------------------------- state

const state = {
  datasets: new Map(),
  jobs: new Map(),
  policies: new Map(),
  curves: new Map(), // job id -> { loss: [[step, value]], val: [[step, value]] }
  streams: new Map(), // job id -> AbortController
  selectedJob: null,
  pinnedJob: false, // the user chose a job: do not follow the newest one
  timer: null,
  running: false,
};

function stopAll() {
  state.running = false;
  clearTimeout(state.timer);
  for (const c of state.streams.values()) c.abort();
  state.streams.clear();
}

function start() {
  stopAll();
  state.running = true;
  refresh();
}

async function refresh() {
  clearTimeout(state.timer);
  if (!state.running) return;
  try {
    const [datasets, jobs, policies] = await Promise.all([
      listAll("/v1/datasets"), listAll("/v1/jobs"), listAll("/v1/policies"),
    ]);
    state.datasets = new Map(datasets.map((d) => [d.id, d]));
    for (const j of jobs) {
      const known = state.jobs.get(j.id);
      // A live stream may be ahead of the listing: keep the newer progress.
      if (known && state.streams.has(j.id) && known.progress.step > j.progress.step && j.status === known.status) {
        j.progress = known.progress;
      }
      state.jobs.set(j.id, j);
      restoreCurve(j.id);
      addPoint(j.id, j.progress, j);
    }
    for (const id of [...state.jobs.keys()]) if (!jobs.some((j) => j.id === id)) state.jobs.delete(id);
    state.policies = new Map(policies.map((p) => [p.id, p]));
    loadEnvModules();
    setStatus(true, `updated ${new Date().toLocaleTimeString("en-GB")}`);
    pickJob();
    followJobs();
    render();
  } catch (e) {
    if (e instanceof AuthError) return;
    setStatus(false, e.message);
  }
  clearTimeout(state.timer);
  if (state.running) state.timer = setTimeout(refresh, REFRESH_MS);
}

function setStatus(ok, text) {
  const pill = $("server-status");
  pill.className = `pill ${ok ? "ok" : "bad"}`;
  pill.textContent = ok ? "connected" : "unreachable";
  $("updated").textContent = text;
}

function pickJob() {
  if (state.pinnedJob && state.jobs.has(state.selectedJob)) return;
  const jobs = [...state.jobs.values()].sort((a, b) => b.id - a.id);
  const running = jobs.find((j) => j.status === "running");
  state.selectedJob = (running || jobs[0] || { id: null }).id;
}

// ---------------------------------------------------------------- curves

function curveOf(id) {
  if (!state.curves.has(id)) state.curves.set(id, { loss: [], val: [], saved: 0 });
  return state.curves.get(id);
}

function restoreCurve(id) {
  if (state.curves.has(id)) return;
  const c = curveOf(id);
  try {
    const saved = JSON.parse(sessionStorage.getItem(CURVES_KEY + id) || "null");
    if (saved && Array.isArray(saved.loss) && Array.isArray(saved.val)) {
      c.loss = saved.loss;
      c.val = saved.val;
      c.attempt = saved.attempt;
    }
  } catch (_) { /* a corrupt entry is dropped */ }
}

function saveCurve(id, c, now = Date.now()) {
  if (now - c.saved < 2000) return;
  c.saved = now;
  try {
    sessionStorage.setItem(CURVES_KEY + id, JSON.stringify({ loss: c.loss, val: c.val, attempt: c.attempt }));
  } catch (_) { /* storage full: the curve still lives in memory */ }
}

/** Records one progress report of `job` (a report repeats the last validation score). */
function addPoint(id, p, job) {
  // HVIL's curve is its KL (the negative ELBO); the baselines have none: their loss.
  const y = (p && p.kl !== null && p.kl !== undefined) ? p.kl : (p && p.loss);
  if (!p || !(p.step > 0) || y === null || y === undefined) return;
  const c = curveOf(id);
  if (c.attempt !== undefined && job.attempt > c.attempt) {
    // A new attempt resumes from a checkpoint and redoes the steps after it.
    while (c.loss.length && c.loss[c.loss.length - 1][0] >= p.step) c.loss.pop();
    while (c.val.length && c.val[c.val.length - 1][0] >= p.step) c.val.pop();
  }
  c.attempt = Math.max(c.attempt || 0, job.attempt || 0);
  const last = c.loss[c.loss.length - 1];
  // An older report (a listing read before the last event) adds nothing.
  if (last && last[0] >= p.step) return;
  c.loss.push([p.step, y]);
  if (p.validation_exact_match !== null && p.validation_exact_match !== undefined) {
    const every = (job.config && job.config.eval_every) || 1;
    const lastVal = c.val[c.val.length - 1];
    const bucket = Math.floor(p.step / every);
    const newScore = !lastVal || Math.floor(lastVal[0] / every) !== bucket || lastVal[1] !== p.validation_exact_match;
    if (newScore) c.val.push([p.step, p.validation_exact_match]);
  }
  if (c.loss.length > MAX_POINTS) c.loss = c.loss.filter((_, i) => i % 2 === 0 || i === c.loss.length - 1);
  saveCurve(id, c);
}

// ---------------------------------------------------------------- live job events (SSE)

function followJobs() {
  // The selected job first, then the running ones, then the queued ones next in line (a
  // stream opened early sees a job's first reports).
  const rank = (j) => (j.id === state.selectedJob ? 0 : j.status === "running" ? 1 : 2);
  const wanted = [...state.jobs.values()]
    .filter((j) => j.status === "running" || j.status === "queued")
    .sort((a, b) => rank(a) - rank(b) || (rank(a) === 2 ? a.id - b.id : b.id - a.id))
    .slice(0, MAX_STREAMS)
    .map((j) => j.id);
  for (const [id, ctrl] of state.streams) {
    if (!wanted.includes(id)) { ctrl.abort(); state.streams.delete(id); }
  }
  for (const id of wanted) if (!state.streams.has(id)) follow(id);
}

/** Reads `GET /v1/jobs/{id}/events` with fetch (EventSource cannot send a bearer token). */
async function follow(id) {
  const ctrl = new AbortController();
  state.streams.set(id, ctrl);
  try {
    const res = await fetch(`/v1/jobs/${id}/events`, {
      headers: { Authorization: `Bearer ${auth.token}`, Accept: "text/event-stream" },
      signal: ctrl.signal, cache: "no-store",
    });
    if (res.status === 401) {
      askForToken(`The server refused the token: ${(await problemOf(res)).detail}`);
      return;
    }
    if (!res.ok) throw new Error(`${res.status}`);
    const reader = res.body.pipeThrough(new TextDecoderStream()).getReader();
    let buffer = "";
    for (;;) {
      const { value, done } = await reader.read();
      if (done) break;
      buffer += value.replace(/\r\n?/g, "\n");
      let cut;
      while ((cut = buffer.indexOf("\n\n")) >= 0) {
        const block = buffer.slice(0, cut);
        buffer = buffer.slice(cut + 2);
        onEvent(id, parseEvent(block));
      }
    }
  } catch (e) {
    if (e.name === "AbortError") return;
  } finally {
    if (state.streams.get(id) === ctrl) state.streams.delete(id);
    if (state.curves.has(id)) saveCurve(id, state.curves.get(id), Infinity);
  }
}

/** One server-sent event block: `event:` and `data:` lines; `:` lines are keep-alive comments. */
function parseEvent(block) {
  let event = "message";
  const data = [];
  for (const line of block.split("\n")) {
    if (!line || line.startsWith(":")) continue;
    const colon = line.indexOf(":");
    const field = colon < 0 ? line : line.slice(0, colon);
    const value = colon < 0 ? "" : line.slice(colon + 1).replace(/^ /, "");
    if (field === "event") event = value;
    else if (field === "data") data.push(value);
  }
  return { event, data: data.join("\n") };
}

function onEvent(id, { event, data }) {
  let body;
  try { body = JSON.parse(data); } catch (_) { return; }
  const job = state.jobs.get(id);
  if (event === "history" && job && Array.isArray(body)) {
    // The job's stored curve up to the moment the stream opened (kept in the database, so it
    // is there for ended jobs and for jobs that a `hilt worker` process trains): it replaces
    // what this page recorded from its first step on.
    const c = curveOf(id);
    if (body.length) {
      const from = body[0].step;
      while (c.loss.length && c.loss[c.loss.length - 1][0] >= from) c.loss.pop();
      while (c.val.length && c.val[c.val.length - 1][0] >= from) c.val.pop();
    }
    for (const p of body) addPoint(id, p, job);
  } else if (event === "progress" && job) {
    job.progress = body;
    addPoint(id, body, job);
  } else if (event === "status" || event === "end") {
    state.jobs.set(id, body);
    addPoint(id, body.progress, body);
    if (event === "end") refresh(); // its policy, and the next job to follow
  }
  scheduleRender();
}

// ---------------------------------------------------------------- rendering

let renderPending = false;
function scheduleRender() {
  if (renderPending) return;
  renderPending = true;
  setTimeout(() => { renderPending = false; render(); }, 150);
}

function render() {
  renderTiles();
  renderDatasets();
  renderJobs();
  renderCurves();
  renderPolicies();
  renderPolicyChoice();
}

/**
 * Puts `rows` (new <tr>s with a `data-key`) in `tbody`, reusing the row already there for a key:
 * a row the user is clicking stays the same element while its cells update.
 */
function syncRows(tbody, rows) {
  const old = new Map([...tbody.rows].map((r) => [r.dataset.key, r]));
  tbody.replaceChildren(...rows.map((row) => {
    const kept = old.get(row.dataset.key);
    if (!kept) return row;
    kept.className = row.className;
    Object.assign(kept.dataset, row.dataset);
    kept.replaceChildren(...row.childNodes);
    return kept;
  }));
}

function renderTiles() {
  const ds = [...state.datasets.values()];
  $("tile-datasets").textContent = fmtInt(ds.length);
  $("tile-traces").textContent = fmtInt(ds.reduce((s, d) => s + d.trace_count, 0));
  $("tile-running").textContent = fmtInt([...state.jobs.values()].filter((j) => j.status === "running").length);
  $("tile-policies").textContent = fmtInt(state.policies.size);
}

function actionNames(schema) {
  return (schema.actions || []).map((a) => (typeof a === "string" ? a : a.name));
}

function renderDatasets() {
  const rows = [...state.datasets.values()].sort((a, b) => b.id - a.id).map((d) =>
    h("tr", { "data-key": d.id, "data-dataset-id": d.id },
      h("td", { text: d.id }),
      h("td", { class: "name", text: d.name }),
      h("td", { class: "num traces", text: fmtInt(d.trace_count) }),
      h("td", { class: "num", text: fmtInt(d.step_count) }),
      h("td", { class: "num", text: fmtInt(d.annotated_count) }),
      h("td", { class: "schema", title: actionNames(d).join(", ") },
        `obs ${d.observation_dim} · ${actionNames(d).length} actions · task ${d.task_dim}`)));
  syncRows($("datasets").tBodies[0], rows);
  $("datasets-empty").hidden = rows.length > 0;
}

function datasetName(id) {
  const d = state.datasets.get(id);
  return d ? d.name : `#${id}`;
}

function renderJobs() {
  const jobs = [...state.jobs.values()].sort((a, b) => b.id - a.id);
  const rows = jobs.map((j) => {
    const p = j.progress || {};
    const frac = p.total_steps ? Math.min(1, p.step / p.total_steps) : 0;
    const fill = h("div", { class: "bar-fill" });
    fill.style.width = `${(100 * frac).toFixed(1)}%`;
    const live = j.status === "running";
    return h("tr", {
      "data-key": j.id, "data-job-id": j.id, "data-status": j.status,
      class: j.id === state.selectedJob ? "selected" : "",
      onclick: () => { state.selectedJob = j.id; state.pinnedJob = true; followJobs(); render(); },
    },
    h("td", { text: j.id }),
    h("td", { text: j.algorithm }),
    h("td", { text: datasetName(j.dataset_id) }),
    h("td", {}, h("span", { class: `badge ${j.status}`, text: j.status, title: j.error || "" })),
    h("td", {}, h("div", { class: "progress" },
      h("div", { class: "bar" }, fill),
      h("span", { class: "bar-text", text: `${fmtInt(p.step)} / ${fmtInt(p.total_steps)}` }))),
    h("td", { class: "num", text: fmtNum(p.kl ?? p.loss) }),
    h("td", { class: "num", text: fmtPct(p.validation_exact_match) }),
    h("td", { class: "num", text: live ? fmtNum(p.traces_per_second) : "–" }),
    h("td", { class: "num", text: live ? fmtDuration(p.eta_seconds) : "–" }),
    h("td", { text: j.policy_id ? `#${j.policy_id}` : "–" }));
  });
  syncRows($("jobs").tBodies[0], rows);
  $("jobs-empty").hidden = rows.length > 0;
}

function renderCurves() {
  const j = state.jobs.get(state.selectedJob);
  const box = $("curves");
  box.dataset.jobId = j ? j.id : "";
  // Without a job there is nothing to plot.
  box.hidden = !j;
  if (!j) return;
  const c = curveOf(j.id);
  $("curves-title").textContent = `Job #${j.id} · ${j.algorithm} on ${datasetName(j.dataset_id)}`;
  $("curves-status").replaceChildren(h("span", { class: `badge ${j.status}`, text: j.status }));
  const hvil = j.algorithm === "hvil";
  $("loss-caption").textContent = hvil
    ? "Negative ELBO (KL) per trace, against training traces seen"
    : "Loss (cross-entropy) per trace, against training traces seen";
  $("curves-note").textContent = c.loss.length
    ? `${fmtInt(c.loss.length)} report${c.loss.length === 1 ? "" : "s"}, from the job's live event stream`
    : "Drawn from the job's live event stream while this page is open.";
  const total = (j.progress && j.progress.total_steps) || (j.config && j.config.steps) || 1;
  drawChart($("chart-loss"), c.loss, { xMax: total, cls: "", smooth: true });
  const split = j.config && j.config.validation_split;
  drawChart($("chart-val"), c.val, {
    xMax: total, yMin: 0, yMax: 1, percent: true, cls: "val", dots: true,
    empty: split ? "no validation yet" : "no validation split (config.validation_split is 0)",
  });
}

/** Nice tick values covering [lo, hi]. */
function ticks(lo, hi, count) {
  const span = hi - lo || 1;
  const raw = span / count;
  const mag = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 2.5, 5, 10].map((m) => m * mag).find((s) => span / s <= count) || 10 * mag;
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) out.push(+v.toPrecision(12));
  return out;
}

const fmtTick = (v) => (Math.abs(v) >= 1000 ? (v / 1000).toLocaleString("en-US") + "k" : String(+v.toPrecision(4)));

/** An exponential moving average whose window is about a twentieth of the points. */
function smooth(points) {
  const alpha = Math.min(1, 20 / Math.max(20, points.length));
  let m = points[0][1];
  return points.map(([px, py]) => { m += alpha * (py - m); return [px, m]; });
}

/** A line chart of `points` ([x, y] pairs) into `el` (an <svg>), drawn from scratch. */
function drawChart(el, points, o) {
  const W = 560, H = 190, L = 46, R = 14, T = 12, B = 26;
  el.setAttribute("viewBox", `0 0 ${W} ${H}`);
  el.dataset.points = String(points.length);
  el.dataset.firstStep = points.length ? String(points[0][0]) : "";
  el.replaceChildren();
  const xMax = o.xMax || Math.max(1, ...points.map((p) => p[0]));
  let yMin = o.yMin, yMax = o.yMax;
  const ys = points.map((p) => p[1]);
  // A loss falling over orders of magnitude reads better on a log axis.
  const log = yMin === undefined && ys.length > 1 && Math.min(...ys) > 0 && Math.max(...ys) / Math.min(...ys) > 30;
  const f = log ? Math.log10 : (v) => v;
  if (yMin === undefined) {
    yMin = ys.length ? Math.min(...ys.map(f)) : 0;
    yMax = ys.length ? Math.max(...ys.map(f)) : 1;
    if (!log) yMin = Math.min(0, yMin);
    if (yMax - yMin < 1e-9) yMax = yMin + 1;
    if (log) { yMin = Math.floor(yMin); yMax = Math.ceil(yMax); }
    else yMax += (yMax - yMin) * 0.05;
  }
  const x = (v) => L + (W - L - R) * (v / xMax);
  const y = (v) => T + (H - T - B) * (1 - (f(v) - yMin) / (yMax - yMin));

  const yt = log ? Array.from({ length: yMax - yMin + 1 }, (_, i) => 10 ** (yMin + i)) : ticks(yMin, yMax, 4);
  for (const v of yt) {
    el.append(svg("line", { class: "grid", x1: L, x2: W - R, y1: y(v), y2: y(v) }));
    const label = o.percent ? `${Math.round(v * 100)}%` : log ? (v >= 1 ? fmtTick(v) : String(+v.toPrecision(1))) : fmtTick(v);
    el.append(svg("text", { x: L - 6, y: y(v) + 3, "text-anchor": "end" }, label));
  }
  for (const v of ticks(0, xMax, 5)) {
    el.append(svg("text", { x: x(v), y: H - 8, "text-anchor": "middle" }, fmtTick(v)));
  }
  el.append(svg("line", { class: "axis", x1: L, x2: W - R, y1: H - B, y2: H - B }));
  el.append(svg("line", { class: "axis", x1: L, x2: L, y1: T, y2: H - B }));
  if (!points.length) {
    el.append(svg("text", { class: "placeholder", x: (L + W - R) / 2, y: (T + H - B) / 2, "text-anchor": "middle" },
      o.empty || "waiting for the job's first report"));
    return;
  }
  // At most ~2 points per horizontal pixel reach the DOM; the data keeps them all.
  const stride = Math.max(1, Math.floor(points.length / 1000));
  const shown = points.filter((_, i) => i % stride === 0 || i === points.length - 1);
  const path = (pts) => pts.map((p, i) => `${i ? "L" : "M"}${x(p[0]).toFixed(1)},${y(p[1]).toFixed(1)}`).join("");
  let lastP = points[points.length - 1];
  if (o.smooth) {
    // Each report is one batch's loss: draw it faint, and over it a moving average.
    el.append(svg("path", { class: "line raw", d: path(shown) }));
    const smoothed = smooth(points);
    lastP = smoothed[smoothed.length - 1];
    el.append(svg("path", { class: `line ${o.cls || ""}`, d: path(smoothed.filter((_, i) => i % stride === 0 || i === smoothed.length - 1)) }));
  } else {
    el.append(svg("path", { class: `line ${o.cls || ""}`, d: path(shown) }));
  }
  if (o.dots) for (const p of shown) el.append(svg("circle", { class: `dot ${o.cls || ""}`, cx: x(p[0]), cy: y(p[1]), r: 2.6 }));
  el.append(svg("circle", { class: `dot ${o.cls || ""}`, cx: x(lastP[0]), cy: y(lastP[1]), r: 3.5 }));
  const lx = Math.min(x(lastP[0]) + 6, W - R - 40);
  el.append(svg("text", { class: "last", x: lx, y: Math.max(T + 10, y(lastP[1]) - 6) },
    o.percent ? fmtPct(lastP[1]) : fmtNum(lastP[1])));
}

function renderPolicies() {
  const rows = [...state.policies.values()].sort((a, b) => b.id - a.id).map((p) => {
    const m = p.metrics || {};
    return h("tr", { "data-key": p.id, "data-policy-id": p.id },
      h("td", { text: p.id }),
      h("td", { text: p.algorithm }),
      h("td", { text: datasetName(p.dataset_id), class: "name" }),
      h("td", { class: "num val", text: fmtPct(m.validation_exact_match) }),
      h("td", { class: "num", text: fmtInt(m.steps) }),
      h("td", { class: "num", text: fmtNum(m.final_kl ?? m.final_loss) }),
      h("td", { text: (m.stop_reason || "–").replace(/_/g, " ") }),
      h("td", { class: "num", text: fmtDuration(m.seconds) }),
      h("td", {}, envOf(p)
        ? h("button", { class: "ghost small", type: "button", text: "Roll out", onclick: () => chooseForRollout(p.id) })
        : h("span", { class: "muted small", text: "no viewer" })));
  });
  syncRows($("policies").tBodies[0], rows);
  $("policies-empty").hidden = rows.length > 0;
}

// ---------------------------------------------------------------- environment modules
//
// The rollout viewer runs a built-in environment in this page; the server only picks actions.
// Everything about one environment lives in its own script, /dashboard/envs/<preset>.js,
// loaded when the listing of datasets names its preset (`preset` of GET /v1/datasets: the
// built-in environment whose schema a dataset has). The script registers itself with
//
//   hiltEnvs.register(preset, {
//     title,                  // its name in prose, shown in the viewer
//     instanceLabel, example, // the label of the instance field, and an instance to start from
//     actions,                // the schema's action names: any other answer is an error
//     randomInstance(),       // a random instance, as the text of the instance field
//     start(text),            // parses that text (throws an Error saying what is wrong) and
//                             // returns { instance, episode }; the episode has task(),
//                             // observation(), act(actionName) and snapshot() (its state,
//                             // a plain object the frames keep)
//     glyph(action),          // optional: a short label of an action for the timeline
//     draw(container, view),  // fills the viewer's environment panel for view =
//                             // { state, observation, action, done }: the state the policy
//                             // saw, the observation sent, its answer (undefined before it)
//     facts(view, instance),  // optional: [[label, text]] shown beside the step's facts
//     teacherSteps(instance), // optional: the teacher's episode length
//     result(instance, frames), // once the policy terminated: { solved, text }
//   });
//
// `hiltEnvs.h` is this page's element builder. A dataset without a preset, or whose preset
// has no module, has no viewer: its policies are listed without a "Roll out" button.

window.hiltEnvs = {
  modules: new Map(),
  requested: new Set(),
  h,
  register(name, module) {
    this.modules.set(name, module);
    scheduleRender();
  },
};

/** Loads the modules of the presets the datasets name (once each; a missing one stays absent). */
function loadEnvModules() {
  for (const d of state.datasets.values()) {
    const name = d.preset;
    if (!name || hiltEnvs.requested.has(name)) continue;
    hiltEnvs.requested.add(name);
    document.head.append(h("script", { src: `/dashboard/envs/${encodeURIComponent(name)}.js` }));
  }
}

/** The environment module that can run `policy`, if its dataset's preset has one. */
function envOf(policy) {
  const d = policy && state.datasets.get(policy.dataset_id);
  return (d && d.preset && hiltEnvs.modules.get(d.preset)) || null;
}

// ---------------------------------------------------------------- rollout viewer

const ep = {
  policyId: null, instance: null, env: null, episode: null, session: null,
  frames: [], // { state, observation, action, stack, done }
  pos: -1, done: false, failed: false, busy: false, playing: 0, runs: 0, serial: 0,
};

function renderPolicyChoice() {
  const sel = $("rollout-policy");
  const choices = [...state.policies.values()].filter(envOf).sort((a, b) => b.id - a.id);
  const key = choices.map((p) => p.id).join(",");
  if (sel.dataset.key === key) return;
  const keep = sel.value;
  sel.dataset.key = key;
  sel.replaceChildren(...(choices.length
    ? choices.map((p) => h("option", { value: p.id }, `#${p.id} · ${p.algorithm} on ${datasetName(p.dataset_id)}`))
    : [h("option", { value: "" }, "no policy of a built-in environment yet")]));
  if (choices.some((p) => String(p.id) === keep)) sel.value = keep;
  choosePolicy();
}

/** The instance field follows the environment of the chosen policy. */
let instanceEnv = null;
function choosePolicy() {
  const env = envOf(state.policies.get(Number($("rollout-policy").value)));
  if (env && env !== instanceEnv) {
    instanceEnv = env;
    $("rollout-instance-label").textContent = env.instanceLabel;
    $("rollout-instance").value = env.example;
  }
  updateTransport();
}

function chooseForRollout(id) {
  $("rollout-policy").value = String(id);
  choosePolicy();
  $("rollout-card").scrollIntoView({ behavior: "smooth", block: "start" });
}

function message(text, error) {
  const m = $("rollout-message");
  m.textContent = text || "";
  m.className = `message${error ? " error" : ""}`;
}

function endSession() {
  const id = ep.session;
  ep.session = null;
  if (id) api("DELETE", `/v1/sessions/${encodeURIComponent(id)}`).catch(() => {});
}

async function newEpisode(event) {
  if (event) event.preventDefault();
  pause();
  endSession();
  const policyId = Number($("rollout-policy").value);
  const policy = state.policies.get(policyId);
  const env = envOf(policy);
  if (!policyId || !env) { message("Train a policy on a built-in environment first.", true); return; }
  let started;
  try { started = env.start($("rollout-instance").value); } catch (e) { message(e.message, true); return; }
  const serial = ++ep.serial;
  Object.assign(ep, {
    policyId, env, instance: started.instance, episode: started.episode,
    hierarchical: !!(policy.config && policy.config.hierarchy), session: null, frames: [], pos: -1,
    done: false, failed: false, busy: false,
  });
  message("");
  renderEpisode();
  try {
    const s = await api("POST", `/v1/policies/${policyId}/sessions`, { task: ep.episode.task() });
    if (serial !== ep.serial) { api("DELETE", `/v1/sessions/${s.id}`).catch(() => {}); return; }
    ep.session = s.id;
    await stepLive();
  } catch (e) {
    fail(e);
  }
}

function fail(e) {
  if (e instanceof AuthError) return;
  ep.failed = true;
  pause();
  endSession();
  message(e.message, true);
  renderEpisode();
}

/** Asks the policy for the action at the environment's current state; records the frame. */
async function stepLive() {
  if (ep.done || ep.failed || ep.busy || !ep.session) return;
  ep.busy = true;
  const serial = ep.serial;
  const episode = ep.episode;
  const frame = { state: episode.snapshot(), observation: episode.observation() };
  try {
    const a = await api("POST", `/v1/sessions/${encodeURIComponent(ep.session)}/step`, { observation: frame.observation });
    if (serial !== ep.serial) return;
    if (a.action !== null && !ep.env.actions.includes(a.action)) throw new Error(`the policy answered an unknown action ${a.action}`);
    Object.assign(frame, { action: a.action, stack: a.stack || [], done: a.done });
    if (a.action !== null) episode.act(a.action);
    ep.frames.push(frame);
    ep.pos = ep.frames.length - 1;
    if (a.done) {
      ep.done = true;
      endSession();
    } else if (ep.frames.length >= MAX_EPISODE_STEPS) {
      const teacher = ep.env.teacherSteps ? ` (the teacher needs ${ep.env.teacherSteps(ep.instance)})` : "";
      throw new Error(`the policy did not terminate within ${MAX_EPISODE_STEPS} steps${teacher}`);
    }
  } catch (e) {
    if (serial === ep.serial) fail(e);
  } finally {
    if (serial === ep.serial) ep.busy = false;
  }
  renderEpisode();
}

async function forward() {
  if (ep.pos < ep.frames.length - 1) { ep.pos += 1; renderEpisode(); } else await stepLive();
}

function seek(pos) {
  ep.pos = Math.max(0, Math.min(ep.frames.length - 1, pos));
  renderEpisode();
}

function pause() {
  ep.playing = 0;
  updateTransport();
}

/** Steps forward at `rate` steps a second (0: as fast as the server answers) until paused. */
async function play(rate) {
  if (!ep.frames.length) return;
  if (ep.done && ep.pos === ep.frames.length - 1) seek(0);
  // A new run of the loop replaces the old one: each checks it is still the current run.
  const run = ++ep.runs;
  ep.playing = run;
  updateTransport();
  while (ep.playing === run && !ep.failed) {
    const r = rate === undefined ? Number($("rw-speed").value) : rate;
    const started = performance.now();
    await forward();
    if (ep.done && ep.pos === ep.frames.length - 1) break;
    await sleep(r > 0 ? Math.max(0, 1000 / r - (performance.now() - started)) : 0);
  }
  if (ep.playing === run) pause();
}

function updateTransport() {
  const has = ep.frames.length > 0;
  const atEnd = ep.pos >= ep.frames.length - 1;
  $("rw-reset").disabled = !has || ep.pos <= 0;
  $("rw-back").disabled = !has || ep.pos <= 0;
  $("rw-step").disabled = !has || (atEnd && (ep.done || ep.failed));
  $("rw-end").disabled = !has || (atEnd && (ep.done || ep.failed));
  $("rw-play").disabled = !has || ep.failed && atEnd;
  $("rw-play").textContent = ep.playing ? "❚❚ Pause" : "▶ Play";
  $("rollout-new").disabled = !$("rollout-policy").value;
  const slider = $("rw-slider");
  slider.max = String(Math.max(0, ep.frames.length - 1));
  slider.value = String(Math.max(0, ep.pos));
  slider.disabled = ep.frames.length < 2;
}

function renderEpisode() {
  const root = $("rollout");
  const frame = ep.frames[ep.pos];
  root.dataset.state = ep.failed ? "error" : ep.done ? "done" : ep.frames.length ? "running" : "idle";
  root.dataset.steps = String(ep.frames.length);
  root.dataset.position = String(ep.pos);
  const outcome = ep.done ? ep.env.result(ep.instance, ep.frames) : null;
  root.dataset.solved = String(!!outcome && outcome.solved);

  // The environment as the policy saw it at this step, before its action.
  const view = frame || (ep.episode && { state: ep.episode.snapshot(), observation: ep.episode.observation() });
  const panel = $("env-view");
  if (view) ep.env.draw(panel, view);
  else panel.replaceChildren(h("h3", { text: "Environment" }), h("p", { class: "muted", text: "choose a policy and start an episode" }));

  // The call stack as the policy acted: root at the bottom, the action on top.
  const items = [];
  if (frame) {
    if (frame.action === null) items.push(h("li", { class: "terminate" }, "terminate", h("span", { class: "depth", text: "root returns" })));
    else items.push(h("li", { class: "action" }, frame.action, h("span", { class: "depth", text: "action" })));
    if (!ep.hierarchical) items.push(h("li", { class: "none", text: "flat policy: no call stack" }));
    [...frame.stack].reverse().forEach((name, k) =>
      items.push(h("li", { "data-procedure": name }, name, h("span", { class: "depth", text: `depth ${frame.stack.length - 1 - k}` }))));
  } else {
    items.push(h("li", { class: "none", text: "start an episode" }));
  }
  $("stack").replaceChildren(...items);
  $("stack").dataset.depth = frame ? String(frame.stack.length) : "0";

  $("fact-env").textContent = ep.env ? ep.env.title : "–";
  $("fact-step").textContent = frame ? `${ep.pos + 1} of ${ep.frames.length}${ep.done ? "" : "+"}` : "–";
  $("fact-action").textContent = frame ? (frame.action === null ? "terminate" : frame.action) : "–";
  $("fact-depth").textContent = frame ? String(frame.stack.length) : "–";
  $("fact-task").textContent = ep.episode ? `[${ep.episode.task().join(", ")}]` : "–";
  const policy = state.policies.get(ep.policyId);
  $("fact-policy").textContent = policy ? `#${policy.id} ${policy.algorithm}` : "–";
  const facts = view && ep.env.facts ? ep.env.facts(view, ep.instance) : [];
  $("env-facts").replaceChildren(...facts.flatMap(([label, text]) => [h("dt", { text: label }), h("dd", { text })]));

  const result = $("rollout-result");
  if (outcome) {
    result.className = `result ${outcome.solved ? "ok" : "bad"}`;
    result.textContent = outcome.text;
  } else {
    result.className = "result";
    result.textContent = ep.frames.length ? `${ep.frames.length} steps so far` : "";
  }

  renderTimeline();
  updateTransport();
}

const procColor = new Map();
function colorOf(name) {
  if (!procColor.has(name)) procColor.set(name, `c${procColor.size % 6}`);
  return procColor.get(name);
}

function renderTimeline() {
  const glyph = (a) => (ep.env.glyph && ep.env.glyph(a)) || a;
  const chips = ep.frames.map((f, i) => {
    const top = f.stack[f.stack.length - 1];
    const cls = f.action === null ? "end" : top ? colorOf(top) : "";
    return h("button", {
      type: "button", class: `chip ${cls}${i === ep.pos ? " current" : ""}`,
      title: `step ${i + 1}: ${f.action === null ? "terminate" : f.action}${top ? ` (in ${top})` : ""}`,
      text: f.action === null ? "■" : glyph(f.action),
      onclick: () => { pause(); seek(i); },
    });
  });
  $("timeline").replaceChildren(...chips);
}

function randomInstance() {
  const env = envOf(state.policies.get(Number($("rollout-policy").value)));
  if (env) $("rollout-instance").value = env.randomInstance();
}

// ---------------------------------------------------------------- wiring

async function serverStatus() {
  try {
    const r = await fetch("/readyz", { cache: "no-store" });
    if (!r.ok) setStatus(false, "the database does not answer");
  } catch (e) {
    setStatus(false, "the server does not answer");
  }
}

document.addEventListener("DOMContentLoaded", () => {
  $("login-form").addEventListener("submit", signIn);
  // Without a token there is nothing to show: the dialog stays until one is accepted.
  $("login").addEventListener("cancel", (e) => { if (!auth.token) e.preventDefault(); });
  $("signout").addEventListener("click", () => askForToken(""));
  $("rollout-form").addEventListener("submit", newEpisode);
  $("rollout-random").addEventListener("click", randomInstance);
  $("rollout-policy").addEventListener("change", choosePolicy);
  $("rw-reset").addEventListener("click", () => { pause(); seek(0); });
  $("rw-back").addEventListener("click", () => { pause(); seek(ep.pos - 1); });
  $("rw-step").addEventListener("click", () => { pause(); forward(); });
  $("rw-play").addEventListener("click", () => (ep.playing ? pause() : play()));
  $("rw-end").addEventListener("click", () => {
    if (ep.done || ep.failed) { pause(); seek(ep.frames.length - 1); } else play(0);
  });
  $("rw-slider").addEventListener("input", (e) => { pause(); seek(Number(e.target.value)); });
  window.addEventListener("pagehide", () => {
    endSession();
    for (const [id, c] of state.curves) saveCurve(id, c, Infinity);
  });
  renderEpisode();
  serverStatus();
  if (auth.token) start();
  else askForToken("");
});
