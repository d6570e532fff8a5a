// The live view: draws what the ground station publishes (Foxglove messages: SceneUpdate,
// PoseInFrame, Grid, CompressedImage, Log, plus groundstation.MissionState / Signal).
// Live: Server-Sent Events from /events. Replay: the whole log from /api/log, a time slider.
// Plain JavaScript and canvas; no libraries. window.viewState is what the tests read.
"use strict";

const viewState = window.viewState = {
  mode: "live", connected: false, updates: 0, rendered: 0, pose: null, carPx: null,
  stops: 0, posteriorCells: 0, phase: "", paused: false, ended: false, t: 0,
  cars: {},   // a team (issue 19): car id -> { px, pose, phase, hold, holdKind, link, stops }
};
// the cars' colours in a team (car id 1 the first), as the hub's CAR_COLORS
const CAR_COLORS = ["#1a4de6", "#d9590d", "#1a9940", "#9926b3", "#0099a6", "#b38c00", "#cc1a66", "#595959"];
const carColor = (id) => CAR_COLORS[(Number(id) - 1) % CAR_COLORS.length];
const carPoseRe = /^\/car(\d+)\/pose$/;
const $ = (id) => document.getElementById(id);
const store = { latest: {}, logs: [], sig: [], t0: null };
const MAX_SIG = 6000, MAX_LOGS = 300;
let cfg = { mode: "live", controls: false, foxglove: null };
let dirty = true;
let gridCanvas = null, gridKey = null;

// ---------------------------------------------------------------- messages in
function apply(topic, ns, msg) {
  if (topic === "/log") {
    store.logs.push(msg); if (store.logs.length > MAX_LOGS) store.logs.shift();
  } else if (topic === "/signal") {
    for (let i = 0; i < msg.t.length; i++) store.sig.push([msg.t[i], msg.u[i], !!(msg.saturated && msg.saturated[i]), msg.car]);
    if (store.sig.length > MAX_SIG) store.sig.splice(0, store.sig.length - MAX_SIG);
  } else {
    store.latest[topic] = msg;
  }
  if (topic === "/mission/state" && msg.t0 != null) store.t0 = msg.t0;
}

// ---------------------------------------------------------------- floor geometry
const floorCv = $("floor");
const fctx = floorCv.getContext("2d");
let W = 140, H = 140, PAD = 12, SC = 4;
function setSize(w, h) {
  W = w; H = h;
  SC = Math.min((floorCv.width - 2 * PAD) / W, (floorCv.height - 2 * PAD) / H);
}
const X = (xcm) => PAD + xcm * SC;
const Y = (ycm) => PAD + (H - ycm) * SC;
const meta = (e, key) => { for (const kv of e.metadata || []) if (kv.key === key) return kv.value; return ""; };
const role = (e) => meta(e, "role");
// an entity's colour: its car's in a team, else the role's
const tint = (e, dflt) => { const c = meta(e, "car"); return c ? carColor(c) : dflt; };

function pathOf(line) {
  fctx.beginPath();
  line.points.forEach((p, i) => { const x = X(p.x * 100), y = Y(p.y * 100); i ? fctx.lineTo(x, y) : fctx.moveTo(x, y); });
  if (line.type === 1) fctx.closePath();
}
function dot(xcm, ycm, r, fill, stroke) {
  fctx.beginPath(); fctx.arc(X(xcm), Y(ycm), r, 0, 2 * Math.PI);
  if (fill) { fctx.fillStyle = fill; fctx.fill(); }
  if (stroke) { fctx.strokeStyle = stroke; fctx.lineWidth = 1.5; fctx.stroke(); }
}
function yawOf(q) { return 2 * Math.atan2(q.z, q.w); }

function b64bytes(s) {
  const bin = atob(s); const out = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
  return out;
}

// the posterior (or P_M): a colour ramp with alpha, and the level sets' outlines
function ramp(v) {   // v in [0, 1] -> [r, g, b]
  const stops = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
  const x = Math.max(0, Math.min(1, v)) * (stops.length - 1), i = Math.min(stops.length - 2, Math.floor(x)), f = x - i;
  return stops[i].map((c, k) => Math.round(c + f * (stops[i + 1][k] - c)));
}
let gridLev = null;
function drawGrid(g) {
  const nx = g.column_count, stride = g.cell_stride;
  const key = g.data.length + ":" + g.timestamp.sec + ":" + g.timestamp.nsec;
  const hcm = g.cell_size.x * 100, ox = g.pose.position.x * 100, oy = g.pose.position.y * 100;
  if (key !== gridKey) {   // decode once per new grid: colours and the level of every cell
    const bytes = b64bytes(g.data), ny = Math.floor(bytes.length / g.row_stride);
    if (!nx || !ny) return;
    const dv = new DataView(bytes.buffer);
    gridKey = key;
    gridCanvas = document.createElement("canvas"); gridCanvas.width = nx; gridCanvas.height = ny;
    const c = gridCanvas.getContext("2d"), img = c.createImageData(nx, ny);
    const lev = new Uint8Array(nx * ny);
    let cells = 0;
    for (let i = 0; i < ny; i++) for (let j = 0; j < nx; j++) {
      const off = i * g.row_stride + j * stride, v = dv.getFloat32(off, true);
      lev[i * nx + j] = dv.getUint8(off + 4);
      const k = ((ny - 1 - i) * nx + j) * 4, rgb = ramp(Math.sqrt(v));
      img.data[k] = rgb[0]; img.data[k + 1] = rgb[1]; img.data[k + 2] = rgb[2];
      img.data[k + 3] = v > 1e-4 ? Math.round(40 + 190 * Math.sqrt(v)) : 0;
      if (v > 1e-4) cells++;
    }
    c.putImageData(img, 0, 0);
    gridLev = { lev, nx, ny };
    viewState.posteriorCells = cells;
  }
  if (!gridLev) return;
  const { lev, ny } = gridLev;
  fctx.save(); fctx.imageSmoothingEnabled = false;
  fctx.drawImage(gridCanvas, X(ox), Y(oy + ny * hcm), nx * hcm * SC, ny * hcm * SC);
  fctx.restore();
  const colors = ["", "#ff3b7f", "#ffffff", "#ffd400"];
  fctx.lineWidth = 1.5;
  for (let L = 1; L <= 3; L++) {   // the outline of each level set: edges between cells in and out
    fctx.beginPath(); let any = false;
    for (let i = 0; i < ny; i++) for (let j = 0; j < nx; j++) {
      const inside = lev[i * nx + j] >= L;
      const x0 = ox + j * hcm, y0 = oy + i * hcm;
      if (j + 1 < nx && inside !== (lev[i * nx + j + 1] >= L)) { fctx.moveTo(X(x0 + hcm), Y(y0)); fctx.lineTo(X(x0 + hcm), Y(y0 + hcm)); any = true; }
      if (i + 1 < ny && inside !== (lev[(i + 1) * nx + j] >= L)) { fctx.moveTo(X(x0), Y(y0 + hcm)); fctx.lineTo(X(x0 + hcm), Y(y0 + hcm)); any = true; }
    }
    if (any) { fctx.strokeStyle = colors[L]; fctx.stroke(); }
  }
}

function drawFloor() {
  fctx.clearRect(0, 0, floorCv.width, floorCv.height);
  const scene = store.latest["/scene"];
  const ents = scene ? scene.entities : [];
  for (const e of ents) if (role(e) === "floor" && e.lines.length) {
    const xs = e.lines[0].points.map((p) => p.x * 100), ys = e.lines[0].points.map((p) => p.y * 100);
    setSize(Math.max(...xs), Math.max(...ys));
  }
  fctx.fillStyle = "#fbfbf7"; fctx.fillRect(X(0), Y(H), W * SC, H * SC);
  fctx.strokeStyle = "#eee"; fctx.lineWidth = 1;
  for (let g = 10; g < Math.max(W, H); g += 10) {
    if (g < W) { fctx.beginPath(); fctx.moveTo(X(g), Y(0)); fctx.lineTo(X(g), Y(H)); fctx.stroke(); }
    if (g < H) { fctx.beginPath(); fctx.moveTo(X(0), Y(g)); fctx.lineTo(X(W), Y(g)); fctx.stroke(); }
  }
  const grid = store.latest["/posterior"];
  if (grid) drawGrid(grid);
  const by = {};
  for (const e of ents) (by[role(e)] = by[role(e)] || []).push(e);
  for (const e of by.obstacle || []) for (const l of e.lines) {
    pathOf(l); fctx.fillStyle = "rgba(90,90,105,0.85)"; fctx.fill();
    fctx.strokeStyle = "#333"; fctx.lineWidth = 1; fctx.stroke();
  }
  for (const e of by.floor || []) for (const l of e.lines) { pathOf(l); fctx.strokeStyle = "#222"; fctx.lineWidth = 2; fctx.stroke(); }
  for (const e of by.planned || []) for (const l of e.lines) {
    pathOf(l); fctx.setLineDash([6, 4]); fctx.strokeStyle = tint(e, "#f29a1a"); fctx.lineWidth = 2; fctx.stroke(); fctx.setLineDash([]);
  }
  for (const e of by.driven || []) for (const l of e.lines) { pathOf(l); fctx.strokeStyle = tint(e, "#1a4ee6"); fctx.lineWidth = 2; fctx.stroke(); }
  for (const e of by.target || []) for (const s of e.spheres) dot(s.pose.position.x * 100, s.pose.position.y * 100, 5, null, tint(e, "#f29a1a"));
  // a team's stops: red inside, the car's colour around
  for (const e of by.stop || []) for (const s of e.spheres) dot(s.pose.position.x * 100, s.pose.position.y * 100, 4, "#d91a1a", tint(e, "#600"));
  for (const e of by.source || []) for (const s of e.spheres) {
    const x = X(s.pose.position.x * 100), y = Y(s.pose.position.y * 100);
    fctx.strokeStyle = "#c0c"; fctx.lineWidth = 2; fctx.beginPath();
    fctx.moveTo(x - 6, y - 6); fctx.lineTo(x + 6, y + 6); fctx.moveTo(x + 6, y - 6); fctx.lineTo(x - 6, y + 6); fctx.stroke();
  }
  for (const e of by.estimate || []) for (const s of e.spheres) {
    const x = X(s.pose.position.x * 100), y = Y(s.pose.position.y * 100);
    fctx.fillStyle = "#1bb33a"; fctx.fillRect(x - 5, y - 5, 10, 10); fctx.strokeStyle = "#063"; fctx.strokeRect(x - 5, y - 5, 10, 10);
  }
  // the car: footprint from the scene's size, at the newest pose (a team: every car's
  // /car<id>/pose, in its colour, with its id)
  let size = { x: 0.07, y: 0.038 };
  for (const e of by.car || []) if (e.cubes.length) size = e.cubes[0].size;
  const drawCar = (pose, fill, label) => {
    const px = pose.pose.position.x * 100, py = pose.pose.position.y * 100, th = yawOf(pose.pose.orientation);
    fctx.save(); fctx.translate(X(px), Y(py)); fctx.rotate(-th);
    const L = size.x * 100 * SC, Wd = size.y * 100 * SC;
    fctx.globalAlpha = 0.85; fctx.fillStyle = fill; fctx.fillRect(-L / 2, -Wd / 2, L, Wd); fctx.globalAlpha = 1;
    fctx.strokeStyle = "#012"; fctx.lineWidth = 1.5; fctx.strokeRect(-L / 2, -Wd / 2, L, Wd);
    fctx.beginPath(); fctx.moveTo(0, 0); fctx.lineTo(L / 2 + 10, 0); fctx.strokeStyle = "#f22"; fctx.lineWidth = 2; fctx.stroke();
    fctx.restore();
    if (label) {
      fctx.font = "bold 12px sans-serif"; fctx.lineWidth = 3; fctx.strokeStyle = "#fff";
      fctx.strokeText(label, X(px) + 9, Y(py) - 9); fctx.fillStyle = fill; fctx.fillText(label, X(px) + 9, Y(py) - 9);
    }
    return { x: px, y: py, theta: th, px: [X(px), Y(py)] };
  };
  const pose = store.latest["/pose"];
  if (pose) {
    const p = drawCar(pose, "rgb(26,78,230)", "");
    viewState.pose = { x: p.x, y: p.y, theta: p.theta };
    viewState.carPx = p.px;
  }
  for (const [topic, msg] of Object.entries(store.latest)) {
    const m = carPoseRe.exec(topic);
    if (!m) continue;
    const id = m[1], p = drawCar(msg, carColor(id), "car " + id);
    const c = viewState.cars[id] = viewState.cars[id] || {};
    c.pose = { x: p.x, y: p.y, theta: p.theta }; c.px = p.px;
    if (viewState.carPx === null || id === "1") { viewState.carPx = p.px; viewState.pose = c.pose; }
  }
  // scale bar
  fctx.fillStyle = "#222"; fctx.fillRect(X(W) - 10 * SC - 4, Y(0) - 8, 10 * SC, 3);
  fctx.font = "11px sans-serif"; fctx.fillText("10 cm", X(W) - 10 * SC - 4, Y(0) - 12);
}

// ---------------------------------------------------------------- the side panels
const sigCv = $("signal"), sctx = sigCv.getContext("2d");
function drawSignal() {
  const w = sigCv.width, h = sigCv.height;
  sctx.clearRect(0, 0, w, h);
  const pts = store.sig;
  sctx.strokeStyle = "#999"; sctx.strokeRect(30, 4, w - 34, h - 22);
  if (!pts.length) return;
  const t0 = store.t0 != null ? store.t0 : pts[0][0];
  const tmax = Math.max(pts[pts.length - 1][0] - t0, 1);
  let lo = Infinity, hi = -Infinity;
  for (const p of pts) if (p[1] > 0) { const l = Math.log10(p[1]); lo = Math.min(lo, l); hi = Math.max(hi, l); }
  if (!isFinite(lo)) return;
  if (hi - lo < 0.5) { hi += 0.25; lo -= 0.25; }
  const px = (t) => 30 + (t - t0) / tmax * (w - 34), py = (u) => 4 + (hi - Math.log10(u)) / (hi - lo) * (h - 22);
  for (const p of pts) if (p[1] > 0) { sctx.fillStyle = p[2] ? "#d91a1a" : (p[3] != null ? carColor(p[3]) : "#1a4ee6"); sctx.fillRect(px(p[0]) - 1, py(p[1]) - 1, 2, 2); }
  sctx.fillStyle = "#333"; sctx.font = "10px sans-serif";
  sctx.fillText("1e" + hi.toFixed(1), 0, 12); sctx.fillText("1e" + lo.toFixed(1), 0, h - 20);
  sctx.fillText("0 s", 30, h - 6); sctx.fillText(tmax.toFixed(0) + " s", w - 30, h - 6);
}

const fmt = (v, d, unit) => (v == null || Number.isNaN(v) ? "-" : v.toFixed(d) + (unit || ""));
let camData = null;
function drawPanels() {
  const st = store.latest["/mission/state"];
  if (st) {
    viewState.phase = st.phase; viewState.paused = st.paused; viewState.stops = st.stops;
    $("phase").textContent = st.phase + (st.t0 != null ? "  " + (st.t - st.t0).toFixed(1) + " s" : "");
    $("paused").hidden = !st.paused;
    $("hold").hidden = !st.hold; $("hold").textContent = "hold: " + (st.hold || "");
    const l = st.link;
    if (l) {
      $("l-state").textContent = l.state;
      $("l-rtt").textContent = fmt(l.rtt_ms_last, 1, " ms") + " (median " + fmt(l.rtt_ms_median, 1, ")");
      $("l-loss").textContent = fmt(l.loss == null ? null : 100 * l.loss, 2, " %");
      $("l-age").textContent = fmt(l.since_rx_s == null ? null : 1000 * l.since_rx_s, 0, " ms ago");
      $("l-frames").textContent = l.frames; $("l-lost").textContent = l.lost;
    }
    const e = st.estimate;
    $("estimate").textContent = e ? `(${e.x.toFixed(1)}, ${e.y.toFixed(1)}) cm, strength ${e.strength.toFixed(3)}, ` +
      (e.region_area != null ? `region ${e.region_area.toFixed(0)} cm², ` : "") + `${st.stops} stops, ${st.algorithm} (${e.field_kind})` + (st.error ? " — " + st.error : "")
      : (st.error || "-");
    $("stop").disabled = !cfg.controls || st.paused || st.phase === "done" || st.phase === "failed";
    drawCars(st.cars);
    $("resume").disabled = !cfg.controls || !st.paused;
  }
  const cam = store.latest["/camera"];
  if (cam && cam.data !== camData) { camData = cam.data; $("camera").src = "data:image/" + (cam.format || "jpeg") + ";base64," + cam.data; }
  const ul = $("messages"), logs = store.logs.slice(-60);
  ul.textContent = "";
  for (const m of logs) { const li = document.createElement("li"); li.className = "l" + m.level; li.textContent = m.message; ul.appendChild(li); }
  ul.scrollTop = ul.scrollHeight;
}

// a team's cars: one row each (its colour and id, phase, what holds it, stops, link)
function drawCars(cars) {
  const panel = $("cars-panel"), team = !!(cars && cars.length);
  panel.hidden = !team;
  $("link-panel").hidden = team;     // a team: each car's link is in its row
  if (!team) return;
  const tb = $("cars"); tb.textContent = "";
  const head = document.createElement("tr");
  for (const h of ["car", "phase", "hold", "stops", "link", "RTT"]) { const th = document.createElement("th"); th.textContent = h; head.appendChild(th); }
  tb.appendChild(head);
  for (const c of cars) {
    const v = viewState.cars[c.car] = viewState.cars[c.car] || {};
    const l = c.link || {};
    Object.assign(v, { phase: c.phase, hold: c.hold, holdKind: c.hold_kind || "", stops: c.stops, link: l.state || null });
    const tr = document.createElement("tr"); tr.id = "car-" + c.car;
    tr.className = c.hold_kind ? "held " + c.hold_kind : "";
    const cells = ["car " + c.car, c.phase, c.hold_kind ? c.hold_kind + ": " + (c.hold || "link " + (l.state || "-")) : "-", String(c.stops),
      l.state || "-", fmt(l.rtt_ms_last, 1, " ms")];
    cells.forEach((text, k) => {
      const td = document.createElement("td"); td.textContent = text;
      if (k === 0) { td.style.color = carColor(c.car); td.style.fontWeight = "bold"; }
      tr.appendChild(td);
    });
    tb.appendChild(tr);
  }
}

function render() {
  dirty = false;
  drawFloor(); drawSignal(); drawPanels();
  viewState.rendered++;
}
function loop() { if (dirty) render(); requestAnimationFrame(loop); }

// ---------------------------------------------------------------- live
function live() {
  const es = new EventSource("events");
  es.onopen = () => { viewState.connected = true; };
  es.onmessage = (ev) => {
    for (const [topic, ns, msg] of JSON.parse(ev.data)) { apply(topic, ns, msg); viewState.t = ns; }
    viewState.updates++; dirty = true;
  };
  es.addEventListener("end", () => { viewState.ended = true; viewState.connected = false; es.close(); });
  es.onerror = () => { viewState.connected = false; };
}

// ---------------------------------------------------------------- replay
let all = [], tMin = 0, tMax = 0, playing = false;
function seek(ns) {
  store.latest = {}; store.logs = []; store.sig = []; store.t0 = null;
  for (const [topic, t, msg] of all) { if (t > ns) break; apply(topic, t, msg); }
  viewState.t = ns; viewState.updates++;
  const t0 = store.t0 != null ? 0 : 0;
  $("tlabel").textContent = ((ns - tMin) / 1e9 + t0).toFixed(1) + " s / " + ((tMax - tMin) / 1e9).toFixed(1) + " s";
  dirty = true;
}
async function replay() {
  $("replay").hidden = false; $("mode").textContent = "replay";
  const r = await fetch("api/log");
  all = await r.json();
  all.sort((a, b) => a[1] - b[1]);
  if (!all.length) return;
  tMin = all[0][1]; tMax = all[all.length - 1][1];
  const sl = $("slider");
  sl.oninput = () => seek(tMin + (tMax - tMin) * sl.value / 1000);
  $("play").onclick = () => { playing = !playing; $("play").textContent = playing ? "Pause" : "Play"; };
  setInterval(() => {
    if (!playing) return;
    const v = Math.min(1000, Number(sl.value) + 1000 * 0.1e9 / Math.max(tMax - tMin, 1));
    sl.value = v; seek(tMin + (tMax - tMin) * v / 1000);
    if (v >= 1000) { playing = false; $("play").textContent = "Play"; }
  }, 100);
  viewState.connected = true;
  seek(tMax);
  sl.value = 1000;
}

async function post(action) {
  const r = await fetch("api/" + action, { method: "POST" });
  if (!r.ok) { store.logs.push({ level: 4, message: action + ": " + (await r.text()) }); dirty = true; }
}

async function main() {
  try { cfg = await (await fetch("api/config")).json(); } catch (e) { /* offline page: stay live */ }
  viewState.mode = cfg.mode;
  $("mode").textContent = cfg.mode;
  if (cfg.foxglove) $("foxglove").textContent = "Foxglove: Open connection -> " + cfg.foxglove;
  $("stop").onclick = () => post("stop");
  $("resume").onclick = () => post("resume");
  if (cfg.mode === "replay") await replay(); else live();
  requestAnimationFrame(loop);
}
main();
