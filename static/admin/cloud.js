// One point cloud (issue 15 §2): the fit, the unrolled deviation map (zoom, pan, colour bar in
// mm, a tolerance slider filtering the defects), the defect table linked both ways to the
// map, a 3D view of the decimated cloud coloured by deviation and the control-point report.
// A click on the map becomes an annotation at that chainage and angle: the API turns them into
// the world point on the fitted surface (GET /point-clouds/{id}/surface-point), and the pin is
// placed there (POST /sites/{id}/annotations, frame wcs).
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { api, el, link, num, poll, showProblem } from "./inspect_util.js";

const root = document.getElementById("cloud-root");
const cloudId = root.dataset.cloudId;
const siteId = root.dataset.siteId;
const canEdit = root.dataset.canEdit === "true";
const statusLine = document.getElementById("cloud-status");
const progress = document.getElementById("cloud-progress");
const PREVIEW_POINTS = 50000;

const state = {
  cloud: null, preview: null, tolerance: 15, base: 15, selected: null,
  view: { sx: 1, sy: 1, ox: 0, oy: 0 }, marks: [], grid: null,
};
window.avregCloud = state; // for tests and the curious

// ---- colours: the server's diverging map (services/inspection/unroll.py _diverging) --------
function diverging(dev, scale) {
  const t = Math.max(-1, Math.min(1, dev / scale));
  if (t >= 0) return [255, Math.round((1 - t * 0.85) * 255), Math.round((1 - t) * 255)];
  return [Math.round((1 + t) * 255), Math.round((1 + t * 0.85) * 255), 255];
}

// ---- loading -----------------------------------------------------------------------------
async function load() {
  const cloud = await api("GET", `point-clouds/${cloudId}`);
  state.cloud = cloud;
  if (cloud.status !== "done") {
    let job = null;
    if (cloud.job_id) { try { job = await api("GET", `jobs/${cloud.job_id}`); } catch (_) { job = null; } }
    progress.hidden = cloud.status === "failed";
    progress.value = job ? job.progress : 0;
    statusLine.textContent = cloud.status === "failed"
      ? `Processing failed: ${cloud.error || "see the jobs page"}`
      : `${cloud.status}${job ? ` · ${Math.round(job.progress * 100)} %${job.stage ? " · " + job.stage : ""}` : ""}`;
    statusLine.dataset.status = cloud.status;
    root.dataset.ready = "true";
    return cloud.status !== "failed";
  }
  progress.hidden = true;
  statusLine.dataset.status = "done";
  statusLine.textContent = `${cloud.n_points.toLocaleString("en")} points, ${cloud.n_used.toLocaleString("en")} used · processed ${cloud.processed_at ? cloud.processed_at.slice(0, 19).replace("T", " ") : ""}`;
  document.getElementById("cloud-body").hidden = false;
  try {
    await showResults(cloud);
  } catch (err) {
    statusLine.textContent = `The cloud's results could not be shown: ${err.message}`;
  }
  root.dataset.ready = "true";
  return false;
}

async function showResults(cloud) {
  showFit(cloud);
  state.base = cloud.unrolled ? cloud.unrolled.tolerance_mm : cloud.params.tolerance_mm;
  setupSlider(cloud);
  state.preview = await api("GET", `point-clouds/${cloudId}/preview?max_points=${PREVIEW_POINTS}`);
  buildGrid();
  resetView();
  drawMap();
  showDefects();
  await loadPins();
  build3d();
}

// ---- the site's annotations on this lining, as pins on the map ------------------------------
function crownAndRight(d) { // tunnel.crown_and_right: the crown is the direction closest to +z
  const up = Math.abs(d[2]) < 0.999 ? [0, 0, 1] : [0, 1, 0];
  const k = up[0] * d[0] + up[1] * d[1] + up[2] * d[2];
  let c = [up[0] - k * d[0], up[1] - k * d[1], up[2] - k * d[2]];
  const n = Math.hypot(...c); c = c.map((v) => v / n);
  return [c, [d[1] * c[2] - d[2] * c[1], d[2] * c[0] - d[0] * c[2], d[0] * c[1] - d[1] * c[0]]];
}

// (chainage, angle) of a world point within 0.5 m of the fitted surface, else null.
function unrolledOf(world) {
  const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
  for (const s of state.cloud.fit.segments) {
    const d = s.axis_direction; const a = s.axis_point;
    const q = [world[0] - a[0], world[1] - a[1], world[2] - a[2]];
    const along = dot(q, d);
    const ch = s.chainage_start_m + along;
    if (ch < s.chainage_start_m - 0.01 || ch > s.chainage_end_m + 0.01) continue;
    const w = [q[0] - along * d[0], q[1] - along * d[1], q[2] - along * d[2]];
    if (Math.abs(Math.hypot(...w) - s.radius) > 0.5) return null;
    const [crown, right] = crownAndRight(d);
    const ang = (Math.atan2(dot(w, right), dot(w, crown)) * 180) / Math.PI;
    return [ch, (ang + 360) % 360];
  }
  return null;
}

async function loadPins() {
  let cursor = null;
  const pins = [];
  for (let i = 0; i < 10; i++) {
    const page = await api("GET", `sites/${siteId}/annotations?frame=wcs&limit=500${cursor ? `&cursor=${cursor}` : ""}`);
    for (const a of page.items) {
      const at = unrolledOf([a.world.x, a.world.y, a.world.z]);
      if (at) pins.push({ chainage_m: at[0], angle_deg: at[1], id: a.id, label: a.label });
    }
    cursor = page.next_cursor;
    if (!cursor) break;
  }
  state.marks = pins;
  drawMap();
}

function fact(dl, name, value) { dl.append(el("dt", { text: name }), el("dd", { text: value })); }

function showFit(cloud) {
  const f = cloud.fit;
  const dl = document.getElementById("fit-facts");
  dl.replaceChildren();
  fact(dl, "Mode", f.mode);
  fact(dl, "Radius", `${num(f.radius, 4)} m`);
  fact(dl, "RMS", f.rms_mm === null ? "–" : `${num(f.rms_mm, 2)} mm`);
  fact(dl, "Inlier share", `${num(f.inlier_ratio * 100, 1)} %`);
  fact(dl, "Noise σ", `${num(f.noise_mm, 2)} mm`);
  fact(dl, "Length", `${num(f.length_m, 2)} m`);
  fact(dl, "Straightness", `${num(f.straightness_mm, 1)} mm`);
  fact(dl, "Axis point", f.axis_point.map((v) => num(v, 3)).join(", "));
  fact(dl, "Axis direction", f.axis_direction.map((v) => num(v, 4)).join(", "));
  fact(dl, "Fit time", `${num(f.elapsed_ms, 0)} ms`);
  const tb = document.querySelector("#segments-table tbody");
  tb.replaceChildren(...f.segments.map((s) => el("tr", {},
    el("td", { text: s.index }), el("td", { text: `${num(s.chainage_start_m, 1)} – ${num(s.chainage_end_m, 1)}` }),
    el("td", { text: num(s.radius, 4) }), el("td", { text: num(s.rms_mm, 2) }),
    el("td", { text: `${num(s.inlier_ratio * 100, 1)} %` }), el("td", { text: num(s.gap_mm, 1) }))));
  document.getElementById("export-link").href = cloud.export_url;
}

// ---- tolerance slider and defects ----------------------------------------------------------
const slider = document.getElementById("tolerance");
const sliderOut = document.getElementById("tolerance-value");

function setupSlider(cloud) {
  const peaks = (cloud.defects || []).map((d) => Math.abs(d.peak_mm));
  const max = Math.ceil(Math.max(state.base * 2, ...peaks) + 1);
  slider.min = String(state.base);
  slider.max = String(max);
  slider.value = String(state.base);
  state.tolerance = state.base;
  sliderOut.textContent = num(state.base, 1);
}

slider.addEventListener("input", () => {
  state.tolerance = Number(slider.value);
  sliderOut.textContent = num(state.tolerance, 1);
  paintGrid();
  drawMap();
  showDefects();
  recolour3d();
});

function visibleDefects() {
  return (state.cloud.defects || [])
    .map((d, i) => ({ ...d, index: i }))
    .filter((d) => Math.abs(d.peak_mm) >= state.tolerance - 1e-9);
}

function select(index, scroll) {
  state.selected = index;
  for (const tr of document.querySelectorAll("#defects-table tbody tr")) {
    tr.classList.toggle("on", Number(tr.dataset.index) === index);
    if (scroll && Number(tr.dataset.index) === index) tr.scrollIntoView({ block: "nearest" });
  }
  drawMap();
}

function showDefects() {
  const rows = visibleDefects();
  document.getElementById("defect-count").textContent =
    `${rows.length} of ${(state.cloud.defects || []).length} defects at |peak| ≥ ${num(state.tolerance, 1)} mm`;
  const tb = document.querySelector("#defects-table tbody");
  tb.replaceChildren(...rows.map((d) => {
    const tr = el("tr", { dataset: { index: d.index }, class: d.index === state.selected ? "on" : "" },
      el("td", { text: d.index + 1 }), el("td", {}, el("span", { class: `badge ${d.kind === "spall" ? "bad" : "warn"}`, text: d.kind })),
      el("td", { text: num(d.chainage_m, 2) }), el("td", { text: num(d.angle_deg, 1) }),
      el("td", { text: num(d.length_m, 2) }), el("td", { text: num(d.width_deg, 1) }),
      el("td", { text: num(d.area_m2, 2) }), el("td", { class: "peak", text: num(d.peak_mm, 1) }));
    tr.addEventListener("click", () => { select(d.index, false); centreOn(d); });
    return tr;
  }));
  if (!rows.length) tb.append(el("tr", {}, el("td", { colspan: "8", class: "muted", text: "No defect at this tolerance." })));
}

// ---- the unrolled map ------------------------------------------------------------------------
const canvas = document.getElementById("map-canvas");
const ctx = canvas.getContext("2d");
const LEFT = 44; const BOTTOM = 22;

function buildGrid() {
  const p = state.preview;
  const f = state.cloud.fit;
  const L = Math.max(f.length_m, 1e-6);
  // cells of ~6 sample points (as the server's grid, unroll.auto_cell), each its median
  const area = L * 2 * Math.PI * f.radius;
  const cell = Math.max(Math.sqrt(area / Math.max(p.n_returned / 6, 1)), state.cloud.unrolled ? state.cloud.unrolled.cell_m : 0.01);
  const nx = Math.max(1, Math.round(L / cell));
  const ny = Math.max(1, Math.round((2 * Math.PI * f.radius) / cell));
  const cells = new Array(nx * ny);
  for (let i = 0; i < p.n_returned; i++) {
    const x = Math.min(nx - 1, Math.max(0, Math.floor((p.chainage_m[i] / L) * nx)));
    const y = Math.min(ny - 1, Math.max(0, Math.floor((p.angle_deg[i] / 360) * ny)));
    (cells[y * nx + x] ||= []).push(p.deviation_mm[i]);
  }
  const median = new Float64Array(nx * ny).fill(NaN);
  for (let k = 0; k < nx * ny; k++) {
    const v = cells[k];
    if (!v) continue;
    v.sort((a, b) => a - b);
    const m = v.length >> 1;
    median[k] = v.length % 2 ? v[m] : (v[m - 1] + v[m]) / 2;
  }
  state.median = median;
  state.grid = { nx, ny, L };
  paintGrid();
}

// Colour the cells on the current scale (±tolerance), the colour bar with them.
function paintGrid() {
  if (!state.grid) return;
  const { nx, ny, L } = state.grid;
  const median = state.median;
  const off = document.createElement("canvas");
  off.width = nx; off.height = ny;
  const octx = off.getContext("2d");
  const img = octx.createImageData(nx, ny);
  for (let k = 0; k < nx * ny; k++) {
    let value = median[k];
    if (Number.isNaN(value)) { // an empty cell of the sample takes a neighbour's value
      const y = Math.floor(k / nx); const x = k % nx;
      for (const [dx, dy] of [[1, 0], [-1, 0], [0, 1], [0, -1]]) {
        const xx = x + dx; const yy = (y + dy + ny) % ny;
        if (xx >= 0 && xx < nx && !Number.isNaN(median[yy * nx + xx])) { value = median[yy * nx + xx]; break; }
      }
    }
    const c = Number.isNaN(value) ? [60, 60, 60] : diverging(value, state.tolerance);
    img.data.set([c[0], c[1], c[2], 255], k * 4);
  }
  octx.putImageData(img, 0, 0);
  state.grid = { canvas: off, nx, ny, L };
  drawColourBar();
}

function resize() {
  const w = canvas.parentElement.clientWidth - 70;
  canvas.width = Math.max(300, w);
  canvas.height = 380;
}

function resetView() {
  resize();
  const L = state.grid.L;
  const v = state.view;
  v.sx = (canvas.width - LEFT - 4) / L;
  v.sy = (canvas.height - BOTTOM - 4) / 360;
  v.ox = LEFT; v.oy = 4;
}

const toPx = (ch, ang) => [state.view.ox + ch * state.view.sx, state.view.oy + ang * state.view.sy];
const toData = (px, py) => [(px - state.view.ox) / state.view.sx, (py - state.view.oy) / state.view.sy];

function niceStep(span, target) {
  const raw = span / target; const p = 10 ** Math.floor(Math.log10(raw));
  for (const m of [1, 2, 5, 10]) if (m * p >= raw) return m * p;
  return 10 * p;
}

function drawMap() {
  if (!state.grid) return;
  const { sx, sy, ox, oy } = state.view;
  const g = state.grid;
  ctx.setTransform(1, 0, 0, 1, 0, 0);
  ctx.fillStyle = getComputedStyle(canvas).getPropertyValue("--map-bg").trim() || "#11161d";
  ctx.fillRect(0, 0, canvas.width, canvas.height);
  ctx.save();
  ctx.beginPath(); ctx.rect(LEFT, 0, canvas.width - LEFT, canvas.height - BOTTOM); ctx.clip();
  ctx.imageSmoothingEnabled = false;
  ctx.drawImage(g.canvas, ox, oy, g.L * sx, 360 * sy);
  // defects: boxes at their centre, length × width
  for (const d of visibleDefects()) {
    const [x, y] = toPx(d.chainage_m - d.length_m / 2, d.angle_deg - d.width_deg / 2);
    const w = Math.max(4, d.length_m * sx); const h = Math.max(4, d.width_deg * sy);
    ctx.lineWidth = d.index === state.selected ? 3 : 1.5;
    ctx.strokeStyle = d.index === state.selected ? "#ffd33d" : "#111";
    ctx.strokeRect(x, y, w, h);
  }
  for (const m of state.marks) {
    const [x, y] = toPx(m.chainage_m, m.angle_deg);
    ctx.fillStyle = "#ffd33d"; ctx.strokeStyle = "#000"; ctx.lineWidth = 1;
    ctx.beginPath(); ctx.arc(x, y, 5, 0, 2 * Math.PI); ctx.fill(); ctx.stroke();
  }
  ctx.restore();
  // axes
  const fg = getComputedStyle(canvas).getPropertyValue("--map-fg").trim() || "#c9d1d9";
  ctx.fillStyle = fg; ctx.strokeStyle = fg; ctx.font = "11px system-ui, sans-serif";
  for (const deg of [0, 90, 180, 270, 360]) {
    const [, y] = toPx(0, deg);
    if (y < 0 || y > canvas.height - BOTTOM) continue;
    ctx.fillText(`${deg}°`, 4, y + 4);
  }
  const [c0] = toData(LEFT, 0); const [c1] = toData(canvas.width, 0);
  const step = niceStep(Math.max(c1 - c0, 1e-3), 10);
  for (let c = Math.ceil(Math.max(c0, 0) / step) * step; c <= Math.min(c1, g.L) + 1e-9; c += step) {
    const [x] = toPx(c, 0);
    ctx.fillText(`${+c.toFixed(3)}`, x - 8, canvas.height - 6);
  }
  ctx.fillText("m", canvas.width - 14, canvas.height - 6);
}

function drawColourBar() {
  const bar = document.getElementById("colour-bar");
  const bctx = bar.getContext("2d");
  for (let y = 0; y < bar.height; y++) {
    const v = state.tolerance * (1 - (2 * y) / (bar.height - 1));
    const c = diverging(v, state.tolerance);
    bctx.fillStyle = `rgb(${c[0]},${c[1]},${c[2]})`;
    bctx.fillRect(0, y, bar.width, 1);
  }
  const labels = document.getElementById("colour-bar-labels");
  const t = state.tolerance;
  labels.replaceChildren(...[t, t / 2, 0, -t / 2, -t].map((v) => el("span", { text: `${v > 0 ? "+" : ""}${+v.toFixed(1)} mm` })));
}

function centreOn(d) {
  const v = state.view;
  const zoom = Math.max(1, Math.min(40, (canvas.width / 4) / Math.max(d.length_m * v.sx, 1)));
  v.sx *= zoom; v.sy *= Math.min(zoom, 4);
  const [x, y] = toPx(d.chainage_m, d.angle_deg);
  v.ox += (LEFT + (canvas.width - LEFT) / 2) - x;
  v.oy += (canvas.height - BOTTOM) / 2 - y;
  drawMap();
}

function defectAt(ch, ang) {
  const hits = visibleDefects().filter((d) =>
    Math.abs(ch - d.chainage_m) <= Math.max(d.length_m / 2, 4 / state.view.sx) &&
    Math.abs(((ang - d.angle_deg + 540) % 360) - 180) <= Math.max(d.width_deg / 2, 4 / state.view.sy));
  return hits.length ? hits[0] : null;
}

// A pointer's position in canvas pixels (the canvas may be drawn scaled).
function canvasXY(e) {
  const r = canvas.getBoundingClientRect();
  return [((e.clientX - r.left) * canvas.width) / r.width, ((e.clientY - r.top) * canvas.height) / r.height];
}

canvas.addEventListener("wheel", (e) => {
  e.preventDefault();
  const k = e.deltaY < 0 ? 1.25 : 1 / 1.25;
  const [px, py] = canvasXY(e);
  const v = state.view;
  v.ox = px - (px - v.ox) * k; v.sx *= k;
  if (!e.shiftKey) { v.oy = py - (py - v.oy) * k; v.sy *= k; }
  drawMap();
}, { passive: false });

let drag = null;
canvas.addEventListener("pointerdown", (e) => {
  drag = { x: e.clientX, y: e.clientY, ox: state.view.ox, oy: state.view.oy, moved: false };
  canvas.setPointerCapture(e.pointerId);
});
canvas.addEventListener("pointermove", (e) => {
  const [ch, ang] = toData(...canvasXY(e));
  if (state.grid && ch >= 0 && ch <= state.grid.L && ang >= 0 && ang <= 360) {
    document.getElementById("map-hover").textContent = `chainage ${num(ch, 2)} m · angle ${num(ang, 1)}°`;
  }
  if (!drag) return;
  const dx = e.clientX - drag.x; const dy = e.clientY - drag.y;
  if (Math.abs(dx) + Math.abs(dy) > 4) drag.moved = true;
  if (drag.moved) { state.view.ox = drag.ox + dx; state.view.oy = drag.oy + dy; drawMap(); }
});
canvas.addEventListener("pointerup", (e) => {
  const d = drag; drag = null;
  if (!d || d.moved) return;
  const [cx, cy] = canvasXY(e);
  const [ch, ang] = toData(cx, cy);
  if (!state.grid || ch < 0 || ch > state.grid.L || ang < 0 || ang > 360) return;
  const pin = state.marks.find((m) => {
    const [x, y] = toPx(m.chainage_m, m.angle_deg);
    return Math.hypot(x - cx, y - cy) <= 6;
  });
  if (pin) { window.location.assign(link(root.dataset.annotationPage, pin.id)); return; }
  const hit = defectAt(ch, ang);
  if (hit) { select(hit.index, true); return; }
  if (canEdit) mark(ch, ang);
});
document.getElementById("map-reset").addEventListener("click", () => { resetView(); drawMap(); });
window.addEventListener("resize", () => { if (state.grid) { resetView(); drawMap(); } });

async function mark(ch, ang) {
  const out = document.getElementById("mark-result");
  out.replaceChildren("Placing the pin…");
  try {
    const sp = await api("GET", `point-clouds/${cloudId}/surface-point?chainage_m=${ch.toFixed(4)}&angle_deg=${ang.toFixed(3)}`);
    const label = (document.getElementById("mark-label").value || "").trim() || "anomaly";
    const a = await api("POST", `sites/${siteId}/annotations?frame=wcs`, {
      label,
      severity: document.getElementById("mark-severity").value,
      frame: "wcs",
      position: { x: sp.world[0], y: sp.world[1], z: sp.world[2] },
      note: `unrolled map of point cloud ${cloudId}: chainage ${sp.chainage_m.toFixed(3)} m, angle ${sp.angle_deg.toFixed(2)}° (segment ${sp.segment})`,
    });
    state.marks.push({ chainage_m: sp.chainage_m, angle_deg: sp.angle_deg, id: a.id, label: a.label });
    drawMap();
    out.replaceChildren("Marked ", el("a", { href: link(root.dataset.annotationPage, a.id), class: "mark-link", text: `annotation ${a.id} “${a.label}”` }),
      ` at chainage ${num(sp.chainage_m, 2)} m, angle ${num(sp.angle_deg, 1)}° (world ${sp.world.map((v) => num(v, 3)).join(", ")})`);
  } catch (err) {
    out.replaceChildren(el("span", { class: "error", text: err.message }));
  }
}

// ---- 3D view -----------------------------------------------------------------------------------
let three = null;
function build3d() {
  const p = state.preview;
  const c3 = document.getElementById("view3d-canvas");
  const renderer = new THREE.WebGLRenderer({ canvas: c3, antialias: true });
  const w = c3.parentElement.clientWidth; const h = 360;
  renderer.setSize(w, h, false);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0x0b0f14);
  const n = p.n_returned;
  const pos = new Float32Array(n * 3);
  for (let i = 0; i < n; i++) { // WCS (z up) → glTF/three.js (y up): (x, z, −y), DESIGN §4
    pos[3 * i] = p.positions[3 * i]; pos[3 * i + 1] = p.positions[3 * i + 2]; pos[3 * i + 2] = -p.positions[3 * i + 1];
  }
  const geom = new THREE.BufferGeometry();
  geom.setAttribute("position", new THREE.BufferAttribute(pos, 3));
  geom.setAttribute("color", new THREE.BufferAttribute(new Float32Array(n * 3), 3));
  geom.computeBoundingSphere();
  const points = new THREE.Points(geom, new THREE.PointsMaterial({ size: 2, sizeAttenuation: false, vertexColors: true }));
  scene.add(points);
  const camera = new THREE.PerspectiveCamera(50, w / h, 0.1, 100000);
  const s = geom.boundingSphere;
  camera.position.set(s.center.x + s.radius * 0.6, s.center.y + s.radius * 0.5, s.center.z + s.radius * 0.9);
  const controls = new OrbitControls(camera, c3);
  controls.target.copy(s.center);
  controls.update();
  three = { renderer, scene, camera, geom };
  controls.addEventListener("change", () => renderer.render(scene, camera));
  recolour3d();
  document.getElementById("view3d-status").textContent = `${n.toLocaleString("en")} of ${p.n_lining.toLocaleString("en")} lining points`;
}

function recolour3d() {
  if (!three) return;
  const p = state.preview;
  const col = three.geom.getAttribute("color");
  for (let i = 0; i < p.n_returned; i++) {
    const c = diverging(p.deviation_mm[i], state.tolerance);
    col.setXYZ(i, c[0] / 255, c[1] / 255, c[2] / 255);
  }
  col.needsUpdate = true;
  three.renderer.render(three.scene, three.camera);
}

// ---- control-point report ---------------------------------------------------------------------
document.getElementById("gcp-form").addEventListener("submit", async (e) => {
  e.preventDefault();
  const errors = document.getElementById("gcp-errors");
  errors.replaceChildren();
  const points = [];
  const lines = document.getElementById("gcp-input").value.split("\n").map((l) => l.trim()).filter(Boolean);
  for (const [i, line] of lines.entries()) {
    const parts = line.split(/[,;\t]/).map((s) => s.trim());
    const v = parts.slice(1).map(Number);
    if (parts.length !== 7 || v.some((x) => !Number.isFinite(x))) {
      errors.append(el("p", { class: "error", text: `line ${i + 1}: give a label and six numbers` }));
      return;
    }
    points.push({ label: parts[0], model: { x: v[0], y: v[1], z: v[2] }, reference: { x: v[3], y: v[4], z: v[5] } });
  }
  if (!points.length) { errors.append(el("p", { class: "error", text: "give at least one control point" })); return; }
  try {
    const r = await api("POST", `sites/${siteId}/control-points/report`, { points });
    const t = document.getElementById("gcp-table");
    t.hidden = false;
    t.tBodies[0].replaceChildren(...r.points.map((p) => el("tr", {},
      el("td", { text: p.label }), el("td", { text: num(p.x_error_m, 4) }), el("td", { text: num(p.y_error_m, 4) }),
      el("td", { text: num(p.z_error_m, 4) }), el("td", { text: num(p.total_m, 4) }))));
    t.tFoot.replaceChildren(el("tr", { class: "total" }, el("th", { text: "RMS" }),
      el("th", { text: num(r.rms.x_error_m, 4) }), el("th", { text: num(r.rms.y_error_m, 4) }),
      el("th", { text: num(r.rms.z_error_m, 4) }), el("th", { class: "rms-total", text: num(r.rms.total_m, 4) })));
  } catch (err) {
    showProblem(errors, err);
  }
});

poll(load, 1000);
