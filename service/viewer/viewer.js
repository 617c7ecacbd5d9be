// crowdpath viewer: fields, plans, speed profiles and trees, all read through the public API.
// No library, nothing fetched from elsewhere; served with a CSP that allows only this origin.
"use strict";

const KEY_STORAGE = "crowdpath.apiKey";
const MAX_DISPLAY_NODES = 40000;   // grid nodes drawn (and queried for derived layers)
const POLL_MS = 250;               // roadmap build status polling
const COLORS = { social: "#e8590c", naive: "#1c7ed6", start: "#2b8a3e", goal: "#c92a2a" };
const LAYER_LABELS = {
  density: "density (people/m²)", speed: "mean speed (m/s)",
  variance: "velocity variance (m²/s²)", optimal_speed: "optimal speed (m/s)",
  invasiveness_rate: "invasiveness rate of a still robot (1/s)",
};
// Perceptually ordered colour stops (viridis), interpolated linearly.
const VIRIDIS = [[68, 1, 84], [71, 44, 122], [59, 81, 139], [44, 113, 142], [33, 144, 141],
  [39, 173, 129], [92, 200, 99], [170, 220, 50], [253, 231, 37]];
const MAGMA = [[0, 0, 4], [40, 11, 84], [101, 21, 110], [159, 42, 99], [212, 72, 66],
  [245, 125, 21], [250, 193, 39], [252, 255, 164]];

const $ = (id) => document.getElementById(id);

const state = {
  fieldId: null, field: null, grid: null, layers: {}, layer: "density",
  start: null, goal: null, social: null, naive: null, tree: null,
  nextCursor: null, view: null, busy: 0, planToken: 0,
};

// ---------------------------------------------------------------- API access

class ApiProblem extends Error {
  constructor(status, body, text) {
    const title = body && typeof body.title === "string" ? body.title : `HTTP ${status}`;
    const detail = body && typeof body.detail === "string" ? body.detail : (text || "").slice(0, 300);
    super(detail ? `${title}: ${detail}` : title);
    this.status = status;
    this.body = body;
  }
}

let keyPrompt = null;  // one pending key request shared by every call that got a 401

function askForKey(reason) {
  if (keyPrompt) return keyPrompt;
  const form = $("key-form");
  $("key-reason").textContent = reason || "This service needs an API key.";
  form.hidden = false;
  $("key-input").value = "";
  $("key-input").focus();
  keyPrompt = new Promise((resolve) => {
    form.onsubmit = (event) => {
      event.preventDefault();
      const key = $("key-input").value.trim();
      if (!key) return;
      sessionStorage.setItem(KEY_STORAGE, key);
      form.hidden = true;
      keyPrompt = null;
      showKeyState();
      resolve();
    };
  });
  return keyPrompt;
}

function showKeyState() {
  const has = sessionStorage.getItem(KEY_STORAGE) !== null;
  $("key-state").textContent = has ? "Using the API key of this tab." : "";
  $("forget-key").hidden = !has;
}

async function api(method, path, body) {
  for (;;) {
    const headers = { Accept: "application/json" };
    if (body !== undefined) headers["Content-Type"] = "application/json";
    const key = sessionStorage.getItem(KEY_STORAGE);
    if (key) headers.Authorization = `Bearer ${key}`;
    let response;
    try {
      response = await fetch(path, {
        method, headers, credentials: "omit", cache: "no-store",
        body: body === undefined ? undefined : JSON.stringify(body),
      });
    } catch (err) {
      throw new Error(`The service did not answer (${err.message}); is it running?`);
    }
    const text = await response.text();
    let data = null;
    try { data = text ? JSON.parse(text) : null; } catch (_) { data = null; }
    if (response.status === 401) {
      if (key) sessionStorage.removeItem(KEY_STORAGE);
      const problem = new ApiProblem(401, data, text);
      await askForKey(key ? `The key was refused (${problem.message}). Enter another API key.`
        : "This service needs an API key to read fields and plan.");
      continue;
    }
    if (!response.ok) throw new ApiProblem(response.status, data, text);
    return { status: response.status, data };
  }
}

// ---------------------------------------------------------------- messages and progress

function showMessage(text, info = false) {
  const box = $("message");
  box.textContent = text;
  box.classList.toggle("info", info);
  box.hidden = !text;
}

function showError(err) {
  showMessage(err instanceof Error ? err.message : String(err));
}

function showProgress(label, value) {
  $("progress-box").hidden = label === null;
  if (label !== null) {
    $("progress-label").textContent = label;
    $("progress").value = value;
  }
}

// ---------------------------------------------------------------- fields

async function loadFieldPage(after) {
  const query = new URLSearchParams({ limit: "50" });
  if (after) query.set("after", after);
  const { data } = await api("GET", `/v1/fields?${query}`);
  const select = $("field-select");
  if (!after) select.textContent = "";
  for (const item of data.items) addFieldOption(item);
  if (!select.options.length) {
    const option = new Option("(no fields: upload one with POST /v1/fields)", "");
    select.add(option);
  }
  state.nextCursor = data.next;
  $("more-fields").hidden = !data.next;
}

function addFieldOption(item) {
  const select = $("field-select");
  for (const option of select.options) if (option.value === item.id) return;
  if (select.options.length === 1 && select.options[0].value === "") select.remove(0);
  const [ny, nx] = item.shape;
  const label = `${item.name || item.id.slice(0, 12)} (${nx}×${ny}, ${item.obstacle_count} obstacles)`;
  select.add(new Option(label, item.id));
}

async function openField(fieldId) {
  state.fieldId = fieldId;
  state.field = state.grid = state.tree = state.social = state.naive = null;
  state.layers = {};
  resetPlans();
  if (!fieldId) { draw(); return; }
  const { data } = await api("GET", `/v1/fields/${encodeURIComponent(fieldId)}?include=grids`);
  if (state.fieldId !== fieldId) return;
  state.field = data;
  addFieldOption(data);
  $("field-select").value = fieldId;
  state.grid = displayGrid(data);
  setUpTimeSlider(data);
  setLayersAt(departAt());
  draw();
  if (!state.layers[state.layer]) await changeLayer();
}

// The grid as drawn: every k-th node, at most MAX_DISPLAY_NODES nodes. A time-dependent
// field's grids are K slices (K, ny, nx) at its `times`: each is picked, and the layers shown
// are the field at the slider's time (linear between slices, as the service interpolates).
function displayGrid(field) {
  const [ny, nx] = field.shape;
  const step = Math.max(1, Math.ceil(Math.sqrt((nx * ny) / MAX_DISPLAY_NODES)));
  const cols = Math.floor((nx - 1) / step) + 1, rows = Math.floor((ny - 1) / step) + 1;
  const [xmin, ymin] = field.bounds;
  const [dx, dy] = field.spacing;
  const pick = (grid) => {
    const out = new Float64Array(rows * cols);
    for (let r = 0; r < rows; r++) for (let c = 0; c < cols; c++) out[r * cols + c] = grid[r * step][c * step];
    return out;
  };
  const stacked = Array.isArray(field.times) && Array.isArray(field.density[0][0]);
  const slices = {};
  for (const name of ["density", "velocity_x", "velocity_y", "variance"]) {
    slices[name] = stacked ? field[name].map(pick) : [pick(field[name])];
  }
  return { rows, cols, x0: xmin, y0: ymin, dx: dx * step, dy: dy * step, slices,
    times: stacked ? field.times : null, period: field.period || null };
}

// The slice pair and weight of time t: (i, j, w) with the field = (1 - w) slice i + w slice j.
function bracket(times, period, t) {
  const k = times.length, t0 = times[0];
  if (period) t = t0 + ((((t - t0) % period) + period) % period);
  if (t <= t0) return [0, 0, 0];
  for (let i = 0; i + 1 < k; i++) {
    if (t <= times[i + 1]) return [i, i + 1, (t - times[i]) / (times[i + 1] - times[i])];
  }
  if (!period) return [k - 1, k - 1, 0];
  return [k - 1, 0, (t - times[k - 1]) / (t0 + period - times[k - 1])];
}

// The layers the map shows, at time t on a time-dependent field (its first time if null).
function setLayersAt(t) {
  const g = state.grid;
  let at = (name) => g.slices[name][0];
  if (g.times) {
    const [i, j, w] = bracket(g.times, g.period, t === null ? g.times[0] : t);
    at = (name) => g.slices[name][i].map((v, n) => (1 - w) * v + w * g.slices[name][j][n]);
  }
  g.vx = at("velocity_x");
  g.vy = at("velocity_y");
  state.layers = { density: at("density"), variance: at("variance"),
    speed: g.vx.map((v, i) => Math.hypot(v, g.vy[i])) };
}

// Derived layers come from the point query at the drawn nodes (a still robot).
async function derivedLayer(name) {
  if (state.layers[name]) return state.layers[name];
  const g = state.grid, fieldId = state.fieldId;
  const [, , xmax, ymax] = state.field.bounds;
  const points = [];
  for (let r = 0; r < g.rows; r++) {
    for (let c = 0; c < g.cols; c++) {
      points.push([Math.min(g.x0 + c * g.dx, xmax), Math.min(g.y0 + r * g.dy, ymax)]);
    }
  }
  if (g.times) {
    throw new Error(`The ${LAYER_LABELS[name]} layer is drawn for static fields only: the point `
      + "query it comes from (POST /v1/fields/{id}/invasiveness) takes no time.");
  }
  const path = `/v1/fields/${encodeURIComponent(fieldId)}/invasiveness`;
  const speed = [], rate = [];
  let chunk = points.length;
  for (let i = 0; i < points.length;) {
    let answer;
    try {
      answer = await api("POST", path, { points: points.slice(i, i + chunk) });
    } catch (err) {
      // The service takes at most max_points points at once: ask again in pieces that size.
      const most = err.body && err.body.code === "limit_exceeded" ? err.body.maximum : null;
      if (!(Number.isInteger(most) && most >= 1 && most < chunk)) throw err;
      chunk = most;
      continue;
    }
    speed.push(...answer.data.optimal_speed);
    rate.push(...answer.data.invasiveness_rate);
    i += chunk;
  }
  if (state.fieldId !== fieldId) return null;
  state.layers.optimal_speed = Float64Array.from(speed);
  state.layers.invasiveness_rate = Float64Array.from(rate);
  return state.layers[name];
}

// ---------------------------------------------------------------- time-dependent fields

// Shown only for fields whose metadata carries a time range (`time_range: [t0, t1]`, or
// `times: [...]`); its value is sent as the plans' `depart_at`.
function timeRangeOf(field) {
  const range = field.time_range;
  if (Array.isArray(range) && range.length === 2 && range.every(Number.isFinite)) return range;
  if (range && typeof range === "object" && Number.isFinite(range.start) && Number.isFinite(range.end)) {
    return [range.start, range.end];
  }
  const times = field.times;
  if (Array.isArray(times) && times.length > 1 && times.every(Number.isFinite)) {
    return [Math.min(...times), Math.max(...times)];
  }
  return null;
}

function setUpTimeSlider(field) {
  const range = timeRangeOf(field);
  const slider = $("depart-at");
  $("time-control").hidden = range === null;
  if (range === null) return;
  slider.min = String(range[0]);
  slider.max = String(range[1]);
  slider.value = String(range[0]);
  $("depart-at-value").textContent = `${fmt(range[0])} s`;
}

function departAt() {
  if ($("time-control").hidden) return null;
  return Number($("depart-at").value);
}

// ---------------------------------------------------------------- roadmaps and plans

function roadmapSpec() {
  const spec = { seed: Number($("seed").value || 0) };
  const samples = $("samples").value.trim();
  if (samples !== "") spec.samples = Number(samples);
  return spec;
}

async function readyRoadmap(fieldId) {
  let { status, data: job } = await api("POST", `/v1/fields/${encodeURIComponent(fieldId)}/roadmaps`, roadmapSpec());
  try {
    while (status === 202 || job.status === "queued" || job.status === "building") {
      showProgress(`building roadmap (${job.stage || job.status})`, job.progress || 0);
      await new Promise((resolve) => setTimeout(resolve, POLL_MS));
      ({ status, data: job } = await api("GET", job.href));
      if (job.status === "failed") break;
    }
  } finally {
    showProgress(null);
  }
  if (job.status === "failed") {
    const err = job.error || {};
    throw new Error(`Roadmap build failed: ${err.title || ""}${err.detail ? ": " + err.detail : ""}`);
  }
  return job;
}

async function planBoth() {
  const token = ++state.planToken;
  const fieldId = state.fieldId, start = state.start, goal = state.goal;
  showMessage("");
  clearSummary();  // never show the totals of other points or another roadmap meanwhile
  setBusy(+1);
  try {
    const job = await readyRoadmap(fieldId);
    const base = { start, goal, roadmap_id: job.id, profile: true };
    const when = departAt();
    if (when !== null) base.depart_at = when;
    const path = `/v1/fields/${encodeURIComponent(fieldId)}/plan`;
    const [social, naive] = await Promise.all([
      api("POST", path, { ...base, planner: "social" }),
      api("POST", path, { ...base, planner: "naive" }),
    ]);
    if (token !== state.planToken) return;
    state.social = social.data;
    state.naive = naive.data;
    showSummary();
    drawCharts();
    draw();
    if (state.treeShown) await showTree();
  } catch (err) {
    if (token === state.planToken) showError(err);
  } finally {
    setBusy(-1);
  }
}

async function showTree() {
  if (!state.start) return;
  const fieldId = state.fieldId;
  setBusy(+1);
  try {
    const job = await readyRoadmap(fieldId);
    const body = { root: state.start, roadmap_id: job.id, include: ["parent", "cost_per_metre"] };
    const when = departAt();
    if (when !== null) body.depart_at = when;
    const { data } = await api("POST", `/v1/fields/${encodeURIComponent(fieldId)}/tree`, body);
    if (state.fieldId !== fieldId) return;
    state.tree = data;
    state.treeShown = true;
    $("tree-button").textContent = "Hide tree";
    draw();
  } catch (err) {
    showError(err);
  } finally {
    setBusy(-1);
  }
}

function setBusy(delta) {
  state.busy += delta;
  document.body.classList.toggle("busy", state.busy > 0);
}

function resetPlans() {
  state.planToken++;
  state.social = state.naive = state.tree = null;
  state.treeShown = false;
  $("tree-button").textContent = "Show tree";
  $("tree-button").disabled = !state.start;
  clearSummary();
  drawCharts();
}

function clearSummary() {
  const summary = $("summary");
  summary.hidden = true;
  for (const key of Object.keys(summary.dataset)) delete summary.dataset[key];
}

// Apply without a start and goal: build (or find) the roadmap now, with its progress.
async function prepareRoadmap() {
  if (!state.fieldId) return;
  setBusy(+1);
  try {
    const job = await readyRoadmap(state.fieldId);
    showMessage(`Roadmap ${job.id} ready: ${job.vertices} vertices, ${job.edges} edges.`, true);
  } catch (err) {
    showError(err);
  } finally {
    setBusy(-1);
  }
}

function showSummary() {
  const s = state.social, n = state.naive, summary = $("summary");
  $("social-invasiveness").textContent = fmt(s.invasiveness);
  $("naive-invasiveness").textContent = fmt(s.naive.invasiveness);
  $("social-length").textContent = fmt(s.length);
  $("naive-length").textContent = fmt(s.naive.length);
  $("social-duration").textContent = fmt(s.duration);
  $("naive-duration").textContent = fmt(s.naive.duration);
  $("improvement").textContent = s.improvement === null ? "n/a (the naive plan disturbs nobody)"
    : `${(100 * s.improvement).toFixed(1)} % less invasive than naive`;
  const r = s.roadmap;
  let info = `roadmap ${r.id}: ${r.vertices} vertices, ${r.edges} edges, seed ${r.seed}`;
  if (Number.isFinite(s.depart_at)) info += ` · departs ${fmt(s.depart_at)} s, arrives ${fmt(s.arrive_at)} s`;
  $("roadmap-info").textContent = info;
  // The totals exactly as the API answered them: String() of a double is the shortest text
  // that reads back as the same double, so nothing is lost.
  summary.dataset.socialInvasiveness = String(s.invasiveness);
  summary.dataset.naiveInvasiveness = String(s.naive.invasiveness);
  summary.dataset.naivePlanInvasiveness = String(n.invasiveness);
  summary.dataset.start = state.start.join(",");
  summary.dataset.goal = state.goal.join(",");
  summary.dataset.roadmap = r.id;
  summary.hidden = false;
}

function fmt(v) {
  if (v === null || v === undefined || !Number.isFinite(v)) return "–";
  const a = Math.abs(v);
  if (a !== 0 && (a < 1e-3 || a >= 1e6)) return v.toExponential(3);
  return v.toFixed(a >= 100 ? 1 : 3);
}

// ---------------------------------------------------------------- drawing: the map

function colour(stops, t) {
  const u = Math.min(1, Math.max(0, Number.isFinite(t) ? t : 0)) * (stops.length - 1);
  const i = Math.min(stops.length - 2, Math.floor(u)), f = u - i;
  return stops[i].map((a, k) => Math.round(a + f * (stops[i + 1][k] - a)));
}

function niceTicks(lo, hi, count) {
  const span = hi - lo;
  if (!(span > 0)) return [lo];
  const raw = span / count, mag = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 5, 10].map((m) => m * mag).find((s) => s >= raw) || raw;
  const ticks = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) ticks.push(Number(v.toFixed(10)));
  return ticks;
}

function sizeCanvas(canvas, width, height) {
  const ratio = window.devicePixelRatio || 1;
  canvas.width = Math.round(width * ratio);
  canvas.height = Math.round(height * ratio);
  canvas.style.width = `${width}px`;    // CSSOM, allowed by style-src 'self'
  canvas.style.height = `${height}px`;
  const ctx = canvas.getContext("2d");
  ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
  return ctx;
}

function mapView(field) {
  const [xmin, ymin, xmax, ymax] = field.bounds;
  const margin = { left: 56, right: 14, top: 12, bottom: 42 };
  const maxW = Math.max(360, Math.min(900, window.innerWidth - 520));
  const maxH = 560;
  const scale = Math.min((maxW - margin.left - margin.right) / (xmax - xmin),
    (maxH - margin.top - margin.bottom) / (ymax - ymin));
  const w = (xmax - xmin) * scale, h = (ymax - ymin) * scale;
  return {
    xmin, ymin, xmax, ymax, scale, margin, w, h,
    width: Math.ceil(w + margin.left + margin.right), height: Math.ceil(h + margin.top + margin.bottom),
    px: (x) => margin.left + (x - xmin) * scale,
    py: (y) => margin.top + (ymax - y) * scale,
    wx: (px) => xmin + (px - margin.left) / scale,
    wy: (py) => ymax - (py - margin.top) / scale,
  };
}

function draw() {
  const canvas = $("map");
  if (!state.field) {
    const ctx = sizeCanvas(canvas, 600, 320);
    ctx.fillStyle = "#5b6275";
    ctx.font = "14px system-ui, sans-serif";
    ctx.fillText(state.fieldId ? "loading field…" : "choose a field", 20, 30);
    return;
  }
  const v = state.view = mapView(state.field);
  const ctx = sizeCanvas(canvas, v.width, v.height);
  // Where the plot sits on the canvas (CSS px), for tests and tools that click at metres.
  canvas.dataset.plot = JSON.stringify({ left: v.margin.left, top: v.margin.top, scale: v.scale,
    xmin: v.xmin, ymax: v.ymax });
  canvas.dataset.field = state.fieldId;
  canvas.dataset.tree = state.tree ? String(state.tree.points.length) : "";
  canvas.dataset.layer = layerValues() ? state.layer : "";
  ctx.fillStyle = "#fff";
  ctx.fillRect(0, 0, v.width, v.height);
  ctx.save();
  ctx.beginPath();
  ctx.rect(v.margin.left, v.margin.top, v.w, v.h);
  ctx.clip();
  drawHeat(ctx, v);
  if (state.tree) {  // a veil over the heat map, so that the tree's dark (cheap) arcs show
    ctx.fillStyle = "rgba(255, 255, 255, 0.6)";
    ctx.fillRect(v.margin.left, v.margin.top, v.w, v.h);
  }
  drawObstacles(ctx, v);
  if (state.tree) drawTree(ctx, v);
  else if ($("arrows").checked) drawArrows(ctx, v);
  if (state.naive) drawPath(ctx, v, state.naive.path, COLORS.naive, [6, 4]);
  if (state.social) drawPath(ctx, v, state.social.path, COLORS.social, []);
  drawMarker(ctx, v, state.start, COLORS.start);
  drawMarker(ctx, v, state.goal, COLORS.goal);
  ctx.restore();
  drawAxes(ctx, v);
}

function layerValues() {
  return state.layers[state.layer] || null;
}

function range(values) {
  let lo = Infinity, hi = -Infinity;
  for (const x of values) if (Number.isFinite(x)) { if (x < lo) lo = x; if (x > hi) hi = x; }
  if (!Number.isFinite(lo)) return [0, 1];
  return hi > lo ? [lo, hi] : [lo, lo + 1];
}

function drawHeat(ctx, v) {
  const values = layerValues(), g = state.grid;
  drawLegend(values);
  if (!values) return;
  const [lo, hi] = range(values);
  const image = new ImageData(g.cols, g.rows);
  for (let r = 0; r < g.rows; r++) {
    for (let c = 0; c < g.cols; c++) {
      const [red, green, blue] = colour(VIRIDIS, (values[r * g.cols + c] - lo) / (hi - lo));
      const o = ((g.rows - 1 - r) * g.cols + c) * 4;  // row 0 is ymin: drawn at the bottom
      image.data[o] = red; image.data[o + 1] = green; image.data[o + 2] = blue; image.data[o + 3] = 255;
    }
  }
  const off = document.createElement("canvas");
  off.width = g.cols; off.height = g.rows;
  off.getContext("2d").putImageData(image, 0, 0);
  // Each node is a pixel centre: the image reaches half a cell past the first and last node.
  const left = v.px(g.x0 - g.dx / 2), top = v.py(g.y0 + (g.rows - 0.5) * g.dy);
  ctx.imageSmoothingEnabled = true;
  ctx.drawImage(off, left, top, g.cols * g.dx * v.scale, g.rows * g.dy * v.scale);
}

function drawLegend(values) {
  const canvas = $("legend");
  const ctx = sizeCanvas(canvas, 320, 44);
  ctx.clearRect(0, 0, 320, 44);
  ctx.font = "12px system-ui, sans-serif";
  ctx.fillStyle = "#1d2230";
  ctx.fillText(LAYER_LABELS[state.layer], 4, 12);
  if (!values) { ctx.fillText("loading…", 4, 32); return; }
  const [lo, hi] = range(values);
  for (let i = 0; i < 200; i++) {
    const [r, g, b] = colour(VIRIDIS, i / 199);
    ctx.fillStyle = `rgb(${r},${g},${b})`;
    ctx.fillRect(60 + i, 18, 1, 12);
  }
  ctx.fillStyle = "#1d2230";
  ctx.textAlign = "right"; ctx.fillText(fmt(lo), 56, 28);
  ctx.textAlign = "left"; ctx.fillText(fmt(hi), 264, 28);
}

function ringPath(ctx, v, ring) {
  ring.forEach(([x, y], i) => (i ? ctx.lineTo(v.px(x), v.py(y)) : ctx.moveTo(v.px(x), v.py(y))));
  ctx.closePath();
}

function drawObstacles(ctx, v) {
  const obstacles = state.field.obstacles || [];
  ctx.fillStyle = "rgba(60, 60, 66, 0.92)";
  ctx.strokeStyle = "#111";
  ctx.lineWidth = 1;
  for (const geometry of obstacles) {
    const polygons = geometry.type === "MultiPolygon" ? geometry.coordinates : [geometry.coordinates];
    for (const rings of polygons) {
      ctx.beginPath();
      for (const ring of rings) ringPath(ctx, v, ring);
      ctx.fill("evenodd");
      ctx.stroke();
    }
  }
}

function drawArrows(ctx, v) {
  const g = state.grid;
  const columns = Math.max(2, Math.min(24, Math.floor(v.w / 32)));
  const stride = Math.max(1, Math.round((g.cols - 1) / columns));
  let top = 0;
  for (let i = 0; i < g.vx.length; i++) top = Math.max(top, Math.hypot(g.vx[i], g.vy[i]));
  if (!(top > 1e-6)) return;
  const longest = 0.9 * stride * g.dx * v.scale;
  ctx.lineWidth = 1.4;
  for (let r = Math.floor(stride / 2); r < g.rows; r += stride) {
    for (let c = Math.floor(stride / 2); c < g.cols; c += stride) {
      const i = r * g.cols + c, u = g.vx[i], w = g.vy[i], m = Math.hypot(u, w);
      if (m < 0.02 * top) continue;
      const len = (longest * m) / top, ax = u / m, ay = -w / m;
      const x0 = v.px(g.x0 + c * g.dx) - (ax * len) / 2, y0 = v.py(g.y0 + r * g.dy) - (ay * len) / 2;
      const x1 = x0 + ax * len, y1 = y0 + ay * len, head = Math.min(6, len / 2.5);
      for (const [style, width] of [["rgba(0,0,0,0.55)", 3], ["#fff", 1.3]]) {
        ctx.strokeStyle = style; ctx.lineWidth = width;
        ctx.beginPath();
        ctx.moveTo(x0, y0); ctx.lineTo(x1, y1);
        ctx.lineTo(x1 - head * (ax - 0.5 * ay), y1 - head * (ay + 0.5 * ax));
        ctx.moveTo(x1, y1);
        ctx.lineTo(x1 - head * (ax + 0.5 * ay), y1 - head * (ay - 0.5 * ax));
        ctx.stroke();
      }
    }
  }
}

function drawTree(ctx, v) {
  const t = state.tree, per = t.cost_per_metre || [];
  const finite = per.filter((x) => x !== null && Number.isFinite(x));
  finite.sort((a, b) => a - b);
  const hi = finite.length ? finite[Math.floor(0.98 * (finite.length - 1))] : 1;
  ctx.lineWidth = 1;
  for (let i = 0; i < t.points.length; i++) {
    const p = t.parent[i];
    if (p < 0) continue;
    const [r, g, b] = colour(MAGMA, hi > 0 ? (per[i] ?? 0) / hi : 0);
    ctx.strokeStyle = `rgba(${r},${g},${b},0.85)`;
    ctx.beginPath();
    ctx.moveTo(v.px(t.points[i][0]), v.py(t.points[i][1]));
    ctx.lineTo(v.px(t.points[p][0]), v.py(t.points[p][1]));
    ctx.stroke();
  }
}

function drawPath(ctx, v, path, color, dash) {
  for (const [style, width] of [["#fff", 5], [color, 2.5]]) {
    ctx.strokeStyle = style; ctx.lineWidth = width;
    ctx.setLineDash(dash);
    ctx.beginPath();
    path.forEach(([x, y], i) => (i ? ctx.lineTo(v.px(x), v.py(y)) : ctx.moveTo(v.px(x), v.py(y))));
    ctx.stroke();
  }
  ctx.setLineDash([]);
}

function drawMarker(ctx, v, point, color) {
  if (!point) return;
  ctx.fillStyle = color;
  ctx.strokeStyle = "#fff";
  ctx.lineWidth = 2;
  ctx.beginPath();
  ctx.arc(v.px(point[0]), v.py(point[1]), 6, 0, 2 * Math.PI);
  ctx.fill();
  ctx.stroke();
}

function drawAxes(ctx, v) {
  ctx.strokeStyle = "#1d2230";
  ctx.fillStyle = "#1d2230";
  ctx.lineWidth = 1;
  ctx.strokeRect(v.margin.left, v.margin.top, v.w, v.h);
  ctx.font = "12px system-ui, sans-serif";
  ctx.textAlign = "center"; ctx.textBaseline = "top";
  for (const x of niceTicks(v.xmin, v.xmax, Math.max(2, Math.floor(v.w / 70)))) {
    ctx.beginPath(); ctx.moveTo(v.px(x), v.margin.top + v.h); ctx.lineTo(v.px(x), v.margin.top + v.h + 5); ctx.stroke();
    ctx.fillText(String(x), v.px(x), v.margin.top + v.h + 7);
  }
  ctx.fillText("x (m)", v.margin.left + v.w / 2, v.margin.top + v.h + 24);
  ctx.textAlign = "right"; ctx.textBaseline = "middle";
  for (const y of niceTicks(v.ymin, v.ymax, Math.max(2, Math.floor(v.h / 50)))) {
    ctx.beginPath(); ctx.moveTo(v.margin.left - 5, v.py(y)); ctx.lineTo(v.margin.left, v.py(y)); ctx.stroke();
    ctx.fillText(String(y), v.margin.left - 7, v.py(y));
  }
  ctx.save();
  ctx.translate(14, v.margin.top + v.h / 2);
  ctx.rotate(-Math.PI / 2);
  ctx.textAlign = "center";
  ctx.fillText("y (m)", 0, 0);
  ctx.restore();
}

// ---------------------------------------------------------------- drawing: charts

function drawCharts() {
  const series = (key) => [state.naive, state.social].filter((p) => p && p.profile).map((p) => ({
    s: p.profile.s, y: p.profile[key], color: p === state.social ? COLORS.social : COLORS.naive,
    dash: p === state.social ? [] : [6, 4], label: p === state.social ? "social" : "naive",
  }));
  drawChart($("speed-chart"), series("speed"), "m/s");
  drawChart($("invasiveness-chart"), series("invasiveness"), "");
}

function drawChart(canvas, lines, unit) {
  const W = 420, H = 200, m = { left: 50, right: 10, top: 20, bottom: 30 };
  const ctx = sizeCanvas(canvas, W, H);
  ctx.fillStyle = "#fff"; ctx.fillRect(0, 0, W, H);
  ctx.font = "11px system-ui, sans-serif";
  ctx.fillStyle = "#5b6275";
  if (!lines.length) { ctx.fillText("plan a path to see its profile", m.left, H / 2); return; }
  let sMax = 0, yMax = 0;
  for (const l of lines) { sMax = Math.max(sMax, ...l.s); yMax = Math.max(yMax, ...l.y); }
  sMax = sMax || 1; yMax = (yMax || 1) * 1.05;
  const X = (s) => m.left + (s / sMax) * (W - m.left - m.right);
  const Y = (y) => H - m.bottom - (y / yMax) * (H - m.top - m.bottom);
  ctx.strokeStyle = "#1d2230"; ctx.fillStyle = "#1d2230"; ctx.lineWidth = 1;
  ctx.strokeRect(m.left, m.top, W - m.left - m.right, H - m.top - m.bottom);
  ctx.textAlign = "center"; ctx.textBaseline = "top";
  for (const s of niceTicks(0, sMax, 5)) ctx.fillText(String(s), X(s), H - m.bottom + 4);
  ctx.fillText("s (m)", (m.left + W - m.right) / 2, H - 13);
  ctx.textAlign = "right"; ctx.textBaseline = "middle";
  for (const y of niceTicks(0, yMax, 4)) ctx.fillText(String(y), m.left - 4, Y(y));
  for (const l of lines) {
    ctx.strokeStyle = l.color; ctx.lineWidth = 2; ctx.setLineDash(l.dash);
    ctx.beginPath();
    l.s.forEach((s, i) => (i ? ctx.lineTo(X(s), Y(l.y[i])) : ctx.moveTo(X(s), Y(l.y[i]))));
    ctx.stroke();
  }
  ctx.setLineDash([]);
  ctx.textAlign = "left"; ctx.textBaseline = "top";
  lines.forEach((l, i) => { ctx.fillStyle = l.color; ctx.fillText(`${l.label} ${l.dash.length ? "- -" : "—"}`, W - m.right - 130 + 65 * i, 4); });
  if (unit) { ctx.fillStyle = "#5b6275"; ctx.fillText(unit, 4, 2); }
}

// ---------------------------------------------------------------- interaction

function pointFromEvent(event) {
  const rect = $("map").getBoundingClientRect(), v = state.view;
  const px = event.clientX - rect.left, py = event.clientY - rect.top;
  return [v.wx(px), v.wy(py)];
}

function round(x) {
  return Math.round(x * 1000) / 1000;
}

function updateUrl() {
  const q = new URLSearchParams();
  if (state.fieldId) q.set("field", state.fieldId);
  if (state.start) q.set("start", state.start.join(","));
  if (state.goal) q.set("goal", state.goal.join(","));
  history.replaceState(null, "", `${location.pathname}?${q}`);
}

function onMapClick(event) {
  if (!state.field) return;
  const p = pointFromEvent(event).map(round);
  if (!state.start || state.goal) {
    state.start = p;
    state.goal = null;
    resetPlans();
    showMessage("");
  } else {
    state.goal = p;
    planBoth();
  }
  $("tree-button").disabled = !state.start;
  updateUrl();
  draw();
}

function onMapMove(event) {
  if (!state.field || !state.view) return;
  const [x, y] = pointFromEvent(event), g = state.grid, values = layerValues();
  const c = Math.round((x - g.x0) / g.dx), r = Math.round((y - g.y0) / g.dy);
  let text = `x ${x.toFixed(2)} m, y ${y.toFixed(2)} m`;
  if (values && r >= 0 && r < g.rows && c >= 0 && c < g.cols) text += ` · ${LAYER_LABELS[state.layer]}: ${fmt(values[r * g.cols + c])}`;
  $("readout").textContent = text;
}

function parsePoint(text) {
  if (!text) return null;
  const parts = text.split(",").map(Number);
  return parts.length === 2 && parts.every(Number.isFinite) ? parts : null;
}

async function changeLayer() {
  state.layer = $("layer-select").value;
  draw();
  if (!state.layers[state.layer] && state.field) {
    try {
      await derivedLayer(state.layer);
      draw();
    } catch (err) {
      showError(err);
    }
  }
}

async function main() {
  showKeyState();
  $("map").addEventListener("click", onMapClick);
  $("map").addEventListener("mousemove", onMapMove);
  $("layer-select").addEventListener("change", changeLayer);
  $("arrows").addEventListener("change", draw);
  $("field-select").addEventListener("change", async (event) => {
    state.start = state.goal = null;
    try { await openField(event.target.value); updateUrl(); } catch (err) { showError(err); }
  });
  $("more-fields").addEventListener("click", () => loadFieldPage(state.nextCursor).catch(showError));
  $("roadmap-form").addEventListener("submit", (event) => {
    event.preventDefault();
    if (state.start && state.goal) planBoth();
    else if (state.treeShown) showTree();
    else prepareRoadmap();
  });
  $("tree-button").addEventListener("click", () => {
    if (state.treeShown) {
      state.tree = null; state.treeShown = false;
      $("tree-button").textContent = "Show tree";
      draw();
    } else {
      showTree();
    }
  });
  $("clear-button").addEventListener("click", () => {
    state.start = state.goal = null;
    resetPlans(); showMessage(""); updateUrl(); draw();
  });
  $("depart-at").addEventListener("input", () => {
    $("depart-at-value").textContent = `${fmt(Number($("depart-at").value))} s`;
    setLayersAt(departAt());
    draw();
  });
  $("depart-at").addEventListener("change", () => { if (state.start && state.goal) planBoth(); });
  $("forget-key").addEventListener("click", () => { sessionStorage.removeItem(KEY_STORAGE); showKeyState(); });
  window.addEventListener("resize", () => { draw(); });
  draw();
  drawCharts();

  const query = new URLSearchParams(location.search);
  try {
    await loadFieldPage(null);
    const wanted = query.get("field") || $("field-select").value;
    if (wanted) await openField(wanted);
    const start = parsePoint(query.get("start")), goal = parsePoint(query.get("goal"));
    if (state.field && start && goal) {
      state.start = start; state.goal = goal;
      $("tree-button").disabled = false;
      draw();
      await planBoth();
    }
  } catch (err) {
    showError(err);
  }
}

document.addEventListener("DOMContentLoaded", main);
