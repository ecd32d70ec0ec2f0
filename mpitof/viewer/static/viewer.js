// The mpitof viewer: live frames from the daemon's event stream, the layer maps of
// each decomposition, a pixel inspector and the queue's controls.  Plain JS, canvas.
"use strict";

const NO_VALUE = 65535;
const NO_PATH = [255, 0, 255];  // outside both colour maps
// Stops of the two colour maps (viridis for depth, inferno-like for amplitude).
const VIRIDIS = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
const INFERNO = [[0, 0, 4], [87, 16, 110], [188, 55, 84], [249, 142, 9], [252, 255, 164]];
const GREY = [[0, 0, 0], [255, 255, 255]];
const PHASE = [[230, 60, 60], [230, 230, 60], [60, 200, 60], [60, 200, 230], [80, 80, 230], [230, 60, 230], [230, 60, 60]];

// Figures the tests and the benchmark read: each live frame's delay and size.
const stats = { frames: [], decompositions: 0, events: 0, bytes: 0 };
window.mpitofViewer = stats;

const state = { mode: null, pixelUrl: null, layersUrl: null, width: 0, height: 0 };

function $(id) { return document.getElementById(id); }

function colour(stops, t) {
  t = Math.min(1, Math.max(0, t)) * (stops.length - 1);
  const i = Math.min(stops.length - 2, Math.floor(t));
  const f = t - i, a = stops[i], b = stops[i + 1];
  return [a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), a[2] + f * (b[2] - a[2])];
}

function bytesOf(b64) {
  const text = atob(b64);
  const out = new Uint8Array(text.length);
  for (let i = 0; i < text.length; i++) out[i] = text.charCodeAt(i);
  return out;
}

function u16Of(b64) {
  const bytes = bytesOf(b64);
  const view = new DataView(bytes.buffer);
  const out = new Uint16Array(bytes.length / 2);
  for (let i = 0; i < out.length; i++) out[i] = view.getUint16(2 * i, true);
  return out;
}

function paint(canvas, width, height, value) {
  // value(i) -> [r, g, b] for pixel i (row-major).
  canvas.width = width; canvas.height = height;
  const ctx = canvas.getContext("2d");
  const img = ctx.createImageData(width, height);
  for (let i = 0; i < width * height; i++) {
    const c = value(i);
    img.data[4 * i] = c[0]; img.data[4 * i + 1] = c[1]; img.data[4 * i + 2] = c[2]; img.data[4 * i + 3] = 255;
  }
  ctx.putImageData(img, 0, 0);
}

function paintMap(canvas, map, width, height, stops) {
  const q = u16Of(map.data);
  paint(canvas, width, height, (i) => (q[i] === NO_VALUE ? NO_PATH : colour(stops, q[i] / (NO_VALUE - 1))));
}

function fmt(v, unit) {
  if (unit === "m") return v.toFixed(3) + " m";
  if (unit === "paths") return String(Math.round(v));
  return (Math.abs(v) >= 100 ? v.toFixed(0) : v.toPrecision(3)) + " " + unit;
}

function colourBar(container, map, stops) {
  container.innerHTML = "";
  const hi = document.createElement("span"); hi.textContent = fmt(map.hi, map.unit);
  const bar = document.createElement("canvas"); bar.width = 1; bar.height = 100;
  const ctx = bar.getContext("2d");
  for (let y = 0; y < 100; y++) {
    const c = colour(stops, 1 - y / 99);
    ctx.fillStyle = `rgb(${c[0]},${c[1]},${c[2]})`; ctx.fillRect(0, y, 1, 1);
  }
  const lo = document.createElement("span"); lo.textContent = fmt(map.lo, map.unit);
  container.append(hi, bar, lo);
}

function api(path, options = {}) {
  // Same-origin requests carry the token's cookie; a POST also names itself.
  const headers = Object.assign({ "X-Mpitof-Viewer": "1" }, options.headers || {});
  return fetch(path, Object.assign({}, options, { headers, credentials: "same-origin" })).then(async (r) => {
    const body = (r.headers.get("content-type") || "").startsWith("application/json") ? await r.json() : await r.text();
    if (!r.ok) throw new Error((body && body.error && body.error.message) || r.status);
    return body;
  });
}

// ------------------------------------------------------------------ live frames

function showFrame(data, size) {
  const arrived = Date.now();
  const amp = bytesOf(data.amplitude), phase = bytesOf(data.phase);
  paint($("frame-amplitude"), data.width, data.height, (i) => colour(GREY, amp[i] / 255));
  paint($("frame-phase"), data.width, data.height, (i) => colour(PHASE, phase[i] / 256));
  const shown = Date.now();
  let signature = 0;
  for (let i = 0; i < phase.length; i++) signature = (signature * 31 + phase[i]) >>> 0;
  $("frame-info").textContent =
    `sweep ${data.sweep} run ${data.run}: frame ${data.sequence}, n = ${data.frequency_index} ` +
    `(${(data.frequency_hz / 1e6).toFixed(4)} MHz)`;
  $("frame-amp-range").textContent = `0 to ${data.amplitude_max.toFixed(0)} counts`;
  stats.frames.push({
    sweep: data.sweep, sequence: data.sequence, frequency_index: data.frequency_index,
    delay_ms: shown - data.daemon_ms, decode_ms: shown - arrived, bytes: size, signature,
  });
}

function connect() {
  const source = new EventSource("/v1/events");
  source.addEventListener("open", () => { $("connection").textContent = "live"; $("connection").className = "badge ok"; });
  source.addEventListener("error", () => {
    $("connection").textContent = "reconnecting"; $("connection").className = "badge bad";
    // The browser retries by itself after a dropped stream, but not after an error answer
    // (the daemon was away): start again in a few seconds.
    if (source.readyState === EventSource.CLOSED) setTimeout(connect, 3000);
  });
  source.addEventListener("frame", (e) => {
    stats.events++; stats.bytes += e.data.length;
    showFrame(JSON.parse(e.data), e.data.length);
  });
  source.addEventListener("sweep", (e) => { stats.events++; stats.bytes += e.data.length; refreshQueue(); });
  source.addEventListener("queue", (e) => { stats.events++; stats.bytes += e.data.length; refreshQueue(); });
  source.addEventListener("decomposition", (e) => {
    stats.events++; stats.bytes += e.data.length;
    const d = JSON.parse(e.data);
    if (d.state === "done") loadDecomposition(d.layers_url, d.pixel_url, `sweep ${d.sweep} run ${d.run}`);
  });
}

// ------------------------------------------------------------------ decomposition

function mapFigure(title, map, width, height, stops) {
  const fig = document.createElement("figure");
  const wrap = document.createElement("div"); wrap.className = "mapbar";
  const canvas = document.createElement("canvas"); canvas.className = "map";
  paintMap(canvas, map, width, height, stops);
  canvas.addEventListener("click", inspect);
  const bar = document.createElement("div"); bar.className = "bar";
  colourBar(bar, map, stops);
  wrap.append(canvas, bar);
  const cap = document.createElement("figcaption");
  cap.innerHTML = `${title} [${map.unit}] <span class="nopath"></span> no path`;
  fig.append(wrap, cap);
  return fig;
}

async function loadDecomposition(layersUrl, pixelUrl, title) {
  state.layersUrl = layersUrl;  // asked for: an older answer arriving later is not drawn
  const d = await api(layersUrl);
  if (state.layersUrl !== layersUrl) return;
  state.pixelUrl = pixelUrl; state.width = d.width; state.height = d.height;
  $("dec-title").textContent = `${title}: ${d.file}`;
  $("dec-info").textContent =
    `${d.layers.length} layers, ${d.width}x${d.height} pixels, source ${d.source || "?"}, ` +
    `${d.calibrated ? "calibrated" : "uncalibrated"}, ${d.start_time}; model: ${d.model}`;
  const box = $("layers"); box.innerHTML = "";
  d.layers.forEach((layer, k) => {
    const div = document.createElement("div"); div.className = "layer";
    const h = document.createElement("h3");
    h.textContent = `layer ${k + 1}: ${layer.centre_m.toFixed(3)} m (${layer.bounds_m[0].toFixed(3)} to ` +
      `${layer.bounds_m[1].toFixed(3)} m), ${layer.pixels} pixels`;
    const row = document.createElement("div"); row.className = "row";
    row.append(mapFigure("depth", layer.depth, d.width, d.height, VIRIDIS),
               mapFigure("amplitude", layer.amplitude, d.width, d.height, INFERNO));
    div.append(h, row); box.append(div);
  });
  paintMap($("count-map"), d.count, d.width, d.height, VIRIDIS);
  $("count-map").onclick = inspect;
  colourBar($("count-bar"), d.count, VIRIDIS);
  $("count-figure").hidden = false;
  drawHistogram(d.histogram);
  stats.decompositions++;
}

const LINE_COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf"];

function drawHistogram(h) {
  $("histogram-figure").hidden = false;
  $("histogram-caption").textContent =
    `depth histogram (Fig. 4): wrapped depths at n = ${h.mixed_frequency_index} (grey) and each layer's depths`;
  const c = $("histogram"), ctx = c.getContext("2d");
  const W = c.width, H = c.height, L = 40, B = 30;
  ctx.fillStyle = "#fff"; ctx.fillRect(0, 0, W, H);
  const edges = h.edges_m, n = edges.length - 1;
  const top = Math.max(1, ...h.mixed, ...h.layers.flat());
  const x = (i) => L + (W - L - 10) * i / n, y = (v) => H - B - (H - B - 10) * v / top;
  ctx.fillStyle = "rgba(100,100,100,0.35)";
  h.mixed.forEach((v, i) => ctx.fillRect(x(i), y(v), x(i + 1) - x(i), H - B - y(v)));
  h.layers.forEach((counts, k) => {
    ctx.strokeStyle = LINE_COLOURS[k % LINE_COLOURS.length]; ctx.lineWidth = 1.5; ctx.beginPath();
    counts.forEach((v, i) => { ctx.lineTo(x(i), y(v)); ctx.lineTo(x(i + 1), y(v)); });
    ctx.stroke();
  });
  axes(ctx, W, H, L, B, `${edges[0].toFixed(2)} m`, `${edges[n].toFixed(2)} m`, "depth [m]", `${top} px`);
}

function axes(ctx, W, H, L, B, xlo, xhi, xlabel, ytop) {
  ctx.strokeStyle = "#000"; ctx.lineWidth = 1; ctx.beginPath();
  ctx.moveTo(L, 10); ctx.lineTo(L, H - B); ctx.lineTo(W - 10, H - B); ctx.stroke();
  ctx.fillStyle = "#000"; ctx.font = "11px sans-serif";
  ctx.fillText(xlo, L, H - B + 14); ctx.fillText(xhi, W - 10 - ctx.measureText(xhi).width, H - B + 14);
  ctx.fillText(xlabel, (W - ctx.measureText(xlabel).width) / 2, H - 4);
  ctx.fillText(ytop, 2, 14);
}

// ------------------------------------------------------------------ pixel inspector

async function inspect(e) {
  if (!state.pixelUrl) return;
  const canvas = e.currentTarget;
  const px = Math.floor(e.offsetX * canvas.width / canvas.clientWidth);
  const py = Math.floor(e.offsetY * canvas.height / canvas.clientHeight);
  const p = await api(`${state.pixelUrl}?x=${px}&y=${py}`);
  const fit = p.residual === null ? "" : `, residual ${p.model_residual.toPrecision(3)} (solver ${p.residual.toPrecision(3)})`;
  $("pixel-info").textContent =
    `pixel (${p.x}, ${p.y}): ${p.paths.length} paths, ${p.frequency_hz.length} frequencies; ${p.model}${fit}`;
  plot($("plot-magnitude"), p.frequency_hz, p.magnitude, p.model_magnitude, "|z(f)| [counts]", null);
  plot($("plot-phase"), p.frequency_hz, p.phase_rad, p.model_phase_rad, "arg z(f) [rad]", [-Math.PI, Math.PI]);
  const list = $("pixel-paths"); list.innerHTML = "";
  p.paths.forEach((path) => {
    const li = document.createElement("li");
    const std = path.depth_std_m === null ? "?" : (1000 * path.depth_std_m).toFixed(1);
    const layer = path.layer === null ? "no layer" : `layer ${path.layer + 1}`;
    li.textContent = `path ${path.component + 1}: ${path.depth_m.toFixed(4)} m ± ${std} mm, amplitude ` +
      `${path.amplitude.toFixed(0)} counts (${layer})`;
    list.append(li);
  });
}

function plot(c, f, measured, model, label, range) {
  const ctx = c.getContext("2d"), W = c.width, H = c.height, L = 40, B = 30;
  ctx.fillStyle = "#fff"; ctx.fillRect(0, 0, W, H);
  const fmin = f[0], fmax = f[f.length - 1] > f[0] ? f[f.length - 1] : f[0] + 1;
  let lo = range ? range[0] : 0, hi = range ? range[1] : Math.max(1e-9, ...measured, ...model);
  const x = (v) => L + (W - L - 10) * (v - fmin) / (fmax - fmin), y = (v) => H - B - (H - B - 10) * (v - lo) / (hi - lo);
  ctx.strokeStyle = "#d62728"; ctx.lineWidth = 1.5; ctx.beginPath();
  model.forEach((v, i) => ctx.lineTo(x(f[i]), y(v))); ctx.stroke();
  ctx.fillStyle = "#1f77b4";
  measured.forEach((v, i) => ctx.fillRect(x(f[i]) - 2, y(v) - 2, 4, 4));
  axes(ctx, W, H, L, B, `${(fmin / 1e6).toFixed(1)} MHz`, `${(fmax / 1e6).toFixed(1)} MHz`,
       `${label}: measured (dots), fitted paths (line)`, range ? "π" : hi.toFixed(0));
}

// ------------------------------------------------------------------ queue and controls

// The newest decomposed run of a sweep listing (oldest first), or null.
function latestSolved(sweeps) {
  for (let i = sweeps.length - 1; i >= 0; i--) {
    const runs = sweeps[i].runs;
    for (let j = runs.length - 1; j >= 0; j--) {
      if (runs[j].solve.state === "done") return { sweep: sweeps[i].id, run: runs[j].number };
    }
  }
  return null;
}

async function refreshQueue() {
  if (state.mode !== "live") return;
  const [list, status] = await Promise.all([api("/v1/sweeps?limit=20"), api("/v1/status")]);
  // On opening, the newest decomposition there is, unless one was shown meanwhile.
  if (!state.layersUrl) {
    const last = latestSolved(list.sweeps);
    if (last) {
      const base = `/v1/sweeps/${last.sweep}/runs/${last.run}`;
      loadDecomposition(`${base}/layers`, `${base}/pixel`, `sweep ${last.sweep} run ${last.run}`).catch(() => {});
    }
  }
  const q = status.queue;
  $("queue-state").textContent = q.paused ? `paused (${q.pause_reason})` : `running, ${q.depth} waiting`;
  const body = $("queue").querySelector("tbody"); body.innerHTML = "";
  list.sweeps.slice().reverse().forEach((s) => {
    const run = s.runs.length ? s.runs[s.runs.length - 1] : null;
    const tr = document.createElement("tr");
    tr.dataset.id = s.id;
    const cells = [s.id, s.state, run ? `${run.frames_done}/${run.frames_total}` : "",
                   run ? run.solve.state : "", run ? run.path.split("/").pop() : ""];
    cells.forEach((v) => { const td = document.createElement("td"); td.textContent = v; tr.append(td); });
    const td = document.createElement("td");
    if (!["done", "cancelled", "failed", "interrupted"].includes(s.state)) {
      const b = document.createElement("button"); b.textContent = "Cancel"; b.className = "cancel";
      b.addEventListener("click", () => api(`/v1/sweeps/${s.id}/cancel`, { method: "POST" }).then(refreshQueue));
      td.append(b);
    }
    if (run && run.solve.state === "done") {
      const b = document.createElement("button"); b.textContent = "Show";
      const base = `/v1/sweeps/${s.id}/runs/${run.number}`;
      b.addEventListener("click", () => loadDecomposition(`${base}/layers`, `${base}/pixel`, `sweep ${s.id} run ${run.number}`));
      td.append(b);
    }
    tr.append(td); body.append(tr);
  });
}

function controls() {
  $("pause").addEventListener("click", () => api("/v1/queue/pause", { method: "POST" }).then(refreshQueue));
  $("resume").addEventListener("click", () => api("/v1/queue/resume", { method: "POST" }).then(refreshQueue));
  $("submit").addEventListener("submit", async (e) => {
    e.preventDefault();
    const form = e.currentTarget;
    const plan = {
      frequencies: form.frequencies.value,
      integration_time_us: Number(form.integration_time_us.value),
      max_components: Number(form.max_components.value),
      solve: form.solve.checked,
    };
    try {
      const s = await api("/v1/sweeps", {
        method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(plan),
      });
      $("submit-result").textContent = `sweep ${s.id} queued`;
    } catch (err) {
      $("submit-result").textContent = `refused: ${err.message}`;
    }
    refreshQueue();
  });
}

async function start() {
  const mode = await api("/viewer/mode");
  state.mode = mode.mode;
  if (mode.mode === "live") {
    $("mode").textContent = `daemon ${mode.daemon}`;
    $("live").hidden = false; $("controls").hidden = false;
    controls(); connect(); refreshQueue();
  } else {
    $("mode").textContent = `file ${mode.file}`;
    $("connection").textContent = "recorded file"; $("connection").className = "badge ok";
    await loadDecomposition(mode.layers_url, mode.pixel_url, "recorded");
  }
}

start().catch((err) => { $("connection").textContent = `error: ${err.message}`; $("connection").className = "badge bad"; });
