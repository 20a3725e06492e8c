// The 360° tour viewer (issue 16 §2): a station's equirectangular panorama on a three.js
// sphere, drag to look, hotspots and a chainage strip to hop between stations, and "Mark
// anomaly": a click becomes the panorama pixel (u, v) it shows, which the API turns into the
// ray from the station's rig centre pinned on the fitted tunnel
// (POST /tours/{id}/stations/{i}/annotations). The site's pins near the station are shown.
//
// Frames: the scene is glTF's (x, z, −y) of WCS (DESIGN §4) with the station at the origin.
// The panorama is world-aligned: pixel (u, v) of W×H looks along longitude π(1 − 2u/W) from
// world +x towards +y and polar angle πv/H from world +z (services/geometry/panorama.py). A
// three.js SphereGeometry scaled by (1, 1, −1) puts exactly that pixel at its own (u, v):
// its vertex at (u, v) is (−cos 2πu · sin πv, cos πv, −sin 2πu · sin πv) in glTF, i.e. world
// (−cos 2πu · sin πv, sin 2πu · sin πv, cos πv), whose longitude is π − 2πu.
import * as THREE from "three";
import { api, el, link, num, poll, showProblem } from "../inspect_util.js";

const root = document.getElementById("tour-root");
const tourId = root.dataset.tourId;
const siteId = root.dataset.siteId;
const canEdit = root.dataset.canEdit === "true";
const statusLine = document.getElementById("tour-status");
const progress = document.getElementById("tour-progress");
const canvas = document.getElementById("tour-canvas");
const view = document.getElementById("tour-view");

const RADIUS = 50; // the sphere, scene units
const PIN_RANGE_M = 25; // pins further from the station are not drawn
const MAX_TEXTURE_WIDTH = 4096;
const DEG = Math.PI / 180;

const state = {
  tour: null, index: 0, lon: 0, lat: 0, fov: 75, marking: false, level: null,
  loadedIndex: null, loads: [], pins: [], annotations: [], marks: [],
};
window.avregTour = state; // for tests and the curious

// ---- frames --------------------------------------------------------------------------------
const gltfFromWorld = ([x, y, z]) => new THREE.Vector3(x, z, -y);
const worldFromGltf = (v) => [v.x, -v.z, v.y];
const xyz = (p) => [p.x, p.y, p.z];
const metres = (v, digits) => num(Math.abs(v) < 0.5 * 10 ** -digits ? 0 : v, digits); // no "-0.00"

// services/geometry/panorama.py pixels_from_directions, for a world direction
export function pixelOfWorldDirection([x, y, z], width, height) {
  const n = Math.hypot(x, y, z);
  let u = 0.5 - Math.atan2(y, x) / (2 * Math.PI);
  u -= Math.floor(u);
  const v = Math.acos(Math.max(-1, Math.min(1, z / n))) / Math.PI;
  return { u: u * width, v: v * height };
}

// ---- three.js -------------------------------------------------------------------------------
const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
renderer.outputColorSpace = THREE.SRGBColorSpace;
const scene = new THREE.Scene();
const camera = new THREE.PerspectiveCamera(state.fov, 2, 0.1, 1000);
camera.up.set(0, 1, 0);
const geometry = new THREE.SphereGeometry(RADIUS, 96, 48);
geometry.scale(1, 1, -1);
const material = new THREE.MeshBasicMaterial({ color: 0x333333, side: THREE.DoubleSide });
const sphere = new THREE.Mesh(geometry, material);
scene.add(sphere);
const hotspots = new THREE.Group();
const pinGroup = new THREE.Group();
scene.add(hotspots, pinGroup);
const loader = new THREE.TextureLoader();
const raycaster = new THREE.Raycaster();

function resize() {
  const w = canvas.clientWidth || 800;
  const h = canvas.clientHeight || 480;
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setSize(w, h, false);
  camera.aspect = w / h;
  camera.updateProjectionMatrix();
}

function lookDirectionWorld() {
  const c = Math.cos(state.lat * DEG);
  return [c * Math.cos(state.lon * DEG), c * Math.sin(state.lon * DEG), Math.sin(state.lat * DEG)];
}

function render() {
  camera.fov = state.fov;
  camera.updateProjectionMatrix();
  camera.position.set(0, 0, 0);
  camera.lookAt(gltfFromWorld(lookDirectionWorld()));
  renderer.render(scene, camera);
}

// ---- stations ---------------------------------------------------------------------------------
const station = () => state.tour.stations[state.index];

function chooseLevel(st) {
  const levels = st.levels.filter((l) => l.width <= MAX_TEXTURE_WIDTH);
  return levels.length ? levels[0] : st.levels[st.levels.length - 1];
}

function arrow(colour) {
  const group = new THREE.Group();
  const ring = new THREE.Mesh(
    new THREE.RingGeometry(1.6, 2.6, 32),
    new THREE.MeshBasicMaterial({ color: colour, side: THREE.DoubleSide, transparent: true, opacity: 0.85, depthTest: false }),
  );
  const dot = new THREE.Mesh(
    new THREE.CircleGeometry(1.0, 24),
    new THREE.MeshBasicMaterial({ color: colour, side: THREE.DoubleSide, depthTest: false }),
  );
  group.add(ring, dot);
  group.renderOrder = 2;
  return group;
}

function placeOnSphere(obj, worldDir, fraction) {
  const d = gltfFromWorld(worldDir).normalize();
  obj.position.copy(d.multiplyScalar(RADIUS * fraction));
  obj.lookAt(0, 0, 0);
}

function buildHotspots() {
  hotspots.clear();
  const st = station();
  const here = xyz(st.world.position);
  for (const [which, idx] of [["previous", st.neighbours.previous], ["next", st.neighbours.next]]) {
    if (idx === null || idx === undefined) continue;
    const other = xyz(state.tour.stations[idx].world.position);
    const dir = [other[0] - here[0], other[1] - here[1], other[2] - here[2]];
    if (Math.hypot(...dir) < 1e-6) continue;
    const h = arrow(which === "next" ? 0x3fb950 : 0xd29922);
    h.userData = { hop: idx, which };
    h.traverse((o) => { o.userData = h.userData; });
    placeOnSphere(h, dir, 0.6);
    hotspots.add(h);
  }
}

function buildPins() {
  pinGroup.clear();
  const here = xyz(station().world.position);
  state.pins = [];
  for (const a of state.annotations) {
    const p = xyz(a.world);
    const dir = [p[0] - here[0], p[1] - here[1], p[2] - here[2]];
    const dist = Math.hypot(...dir);
    if (!(dist > 1e-6) || dist > PIN_RANGE_M) continue;
    const pin = new THREE.Mesh(
      new THREE.SphereGeometry(0.6, 16, 12),
      new THREE.MeshBasicMaterial({ color: 0xff3b30, depthTest: false }),
    );
    pin.renderOrder = 3;
    pin.userData = { annotationId: a.id };
    placeOnSphere(pin, dir, 0.9);
    pinGroup.add(pin);
    state.pins.push({ id: a.id, label: a.label, direction: dir.map((v) => v / dist) });
  }
  root.dataset.pins = String(state.pins.length);
}

function showFacts(st) {
  const facts = document.getElementById("station-facts");
  const w = st.world.position;
  const rows = [
    ["Chainage", `${metres(st.chainage_m, 2)} m`],
    ["Station (WCS)", `${num(w.x, 3)}, ${num(w.y, 3)}, ${num(w.z, 3)} m`],
    ["Projected on", st.surface === "cylinder" ? `the fitted tunnel (fit ${st.surface_detail.cylinder_fit_id})` : `a sphere of ${num(st.surface_detail.sphere_radius_m, 1)} m`],
    ["Coverage", `${num(st.coverage * 100, 1)} %`],
    ["Seams", `${num(st.seams.seam, 1)} mean |ΔBGR| (inside a camera ${num(st.seams.interior, 1)})`],
  ];
  facts.replaceChildren(...rows.flatMap(([k, v]) => [el("dt", { text: k }), el("dd", { text: v })]));
}

function showStrip() {
  const strip = document.getElementById("chainage-strip");
  const ch = state.tour.stations.map((s) => s.chainage_m);
  const lo = Math.min(...ch);
  const hi = Math.max(...ch);
  const pos = (c) => (hi > lo ? ((c - lo) / (hi - lo)) * 100 : 50);
  // positions through the CSSOM: the CSP refuses style attributes
  const at = (node, pct) => { node.style.left = `${pct}%`; return node; };
  const buttons = state.tour.stations.map((s) => at(el("button", {
    type: "button", class: s.index === state.index ? "on" : "",
    title: `station ${s.index + 1}: chainage ${metres(s.chainage_m, 2)} m`,
    "aria-label": `station ${s.index + 1} at chainage ${metres(s.chainage_m, 2)} m`,
    "aria-current": s.index === state.index ? "true" : null,
    dataset: { index: s.index }, onclick: () => hop(s.index),
  }), pos(s.chainage_m)));
  const ticks = [at(el("span", { class: "tick", text: `${metres(lo, 1)} m` }), 0)];
  if (hi > lo) ticks.push(at(el("span", { class: "tick", text: `${metres(hi, 1)} m` }), 100));
  strip.replaceChildren(...buttons, ...ticks);
}

function hop(index) {
  if (!state.tour || index < 0 || index >= state.tour.stations.length) return;
  const from = state.tour.stations[state.index];
  state.index = index;
  const st = station();
  // keep looking the way we moved (along the tunnel); at the start, towards the next station
  const towards = from && from !== st ? [from, st]
    : st.neighbours.next !== null ? [st, state.tour.stations[st.neighbours.next]] : null;
  if (towards) {
    const a = xyz(towards[0].world.position);
    const b = xyz(towards[1].world.position);
    const d = [b[0] - a[0], b[1] - a[1]];
    if (Math.hypot(...d) > 1e-6) state.lon = Math.atan2(d[1], d[0]) / DEG;
  }
  const level = chooseLevel(st);
  root.dataset.loadedIndex = "";
  root.dataset.loadedLevel = "";
  document.getElementById("station-label").textContent =
    `Station ${st.index + 1} of ${state.tour.stations.length} · chainage ${metres(st.chainage_m, 2)} m`;
  document.getElementById("prev-station").disabled = st.neighbours.previous === null;
  document.getElementById("next-station").disabled = st.neighbours.next === null;
  buildHotspots();
  buildPins();
  showFacts(st);
  showStrip();
  // the smallest level first, for a quick display, then the chosen one over it
  const quick = st.levels[st.levels.length - 1];
  const steps = quick.level === level.level ? [level] : [quick, level];
  state.level = null;
  state.loads = [];
  const show = (k) => loader.load(steps[k].url, (texture) => {
    if (station() !== st) { texture.dispose(); return; }
    texture.colorSpace = THREE.SRGBColorSpace;
    if (material.map) material.map.dispose();
    material.map = texture;
    material.color.set(0xffffff);
    material.needsUpdate = true;
    state.level = steps[k]; // marks are pixels of the level on screen
    state.loads.push(steps[k].level);
    state.loadedIndex = st.index;
    root.dataset.loadedIndex = String(st.index);
    root.dataset.loadedLevel = String(steps[k].level);
    render();
    if (k + 1 < steps.length) show(k + 1);
  }, undefined, () => {
    if (station() !== st) return;
    statusLine.textContent = `The panorama of station ${st.index + 1} could not be loaded.`;
  });
  show(0);
  render();
}

// ---- looking ----------------------------------------------------------------------------------
let drag = null;
canvas.addEventListener("pointerdown", (e) => {
  drag = { x: e.clientX, y: e.clientY, lon: state.lon, lat: state.lat, moved: 0 };
  canvas.setPointerCapture(e.pointerId);
});
canvas.addEventListener("pointermove", (e) => {
  if (!drag) return;
  const dx = e.clientX - drag.x;
  const dy = e.clientY - drag.y;
  drag.moved = Math.max(drag.moved, Math.hypot(dx, dy));
  const perPx = state.fov / (canvas.clientHeight || 480);
  state.lon = drag.lon + dx * perPx; // grab the panorama: drag right, the view turns left
  state.lat = Math.max(-85, Math.min(85, drag.lat + dy * perPx));
  render();
});
canvas.addEventListener("pointerup", (e) => {
  const d = drag;
  drag = null;
  if (d && d.moved < 4) click(e);
});
canvas.addEventListener("wheel", (e) => {
  e.preventDefault();
  state.fov = Math.max(25, Math.min(100, state.fov * (e.deltaY > 0 ? 1.08 : 1 / 1.08)));
  render();
}, { passive: false });
canvas.addEventListener("keydown", (e) => {
  const step = { ArrowLeft: [5, 0], ArrowRight: [-5, 0], ArrowUp: [0, 5], ArrowDown: [0, -5] }[e.key];
  if (!step) return;
  e.preventDefault();
  state.lon += step[0];
  state.lat = Math.max(-85, Math.min(85, state.lat + step[1]));
  render();
});

function rayAt(e) {
  const r = canvas.getBoundingClientRect();
  const ndc = new THREE.Vector2(((e.clientX - r.left) / r.width) * 2 - 1, -((e.clientY - r.top) / r.height) * 2 + 1);
  raycaster.setFromCamera(ndc, camera);
  return raycaster;
}

function click(e) {
  const rc = rayAt(e);
  const hit = rc.intersectObjects(hotspots.children, true)[0];
  if (hit && hit.object.userData.hop !== undefined) { hop(hit.object.userData.hop); return; }
  if (state.marking) mark(worldFromGltf(rc.ray.direction));
}

// ---- marking ----------------------------------------------------------------------------------
async function mark(worldDir) {
  const st = station();
  const level = state.level || st.levels[0]; // pixels of any level name the same direction
  const { u, v } = pixelOfWorldDirection(worldDir, level.width, level.height);
  const result = document.getElementById("mark-result");
  const errors = document.getElementById("mark-errors");
  errors.replaceChildren();
  const body = {
    label: document.getElementById("mark-label").value.trim() || "anomaly",
    severity: document.getElementById("mark-severity").value,
    u, v, level: level.level,
  };
  try {
    const a = await api("POST", `tours/${tourId}/stations/${st.index}/annotations?frame=wcs`, body);
    state.annotations.push(a);
    state.marks.push({ id: a.id, u, v, station: st.index, world: a.world });
    buildPins();
    render();
    result.replaceChildren(
      "Pinned ",
      el("a", { href: link(root.dataset.annotationPage, a.id), id: "last-mark", text: `annotation ${a.id}` }),
      ` on the ${a.surface} at chainage ${num(a.surface_detail.chainage_m, 2)} m, ${num(a.distance, 2)} m from the station.`,
    );
    window.avreg.toast(`annotation ${a.id} pinned`, "ok");
  } catch (err) {
    showProblem(errors, err);
  }
}

const toggle = document.getElementById("mark-toggle");
if (toggle && canEdit) {
  toggle.addEventListener("click", () => {
    state.marking = !state.marking;
    toggle.setAttribute("aria-pressed", String(state.marking));
    view.classList.toggle("marking", state.marking);
  });
}
document.getElementById("prev-station").addEventListener("click", () => {
  const p = station().neighbours.previous;
  if (p !== null) hop(p);
});
document.getElementById("next-station").addEventListener("click", () => {
  const n = station().neighbours.next;
  if (n !== null) hop(n);
});

// ---- loading ----------------------------------------------------------------------------------
async function loadAnnotations() {
  const out = [];
  let cursor = null;
  for (let page = 0; page < 10; page += 1) {
    const q = `sites/${siteId}/annotations?frame=wcs&limit=500${cursor ? `&cursor=${cursor}` : ""}`;
    const answer = await api("GET", q);
    out.push(...answer.items);
    cursor = answer.next_cursor;
    if (!cursor) break;
  }
  return out;
}

async function load() {
  const tour = await api("GET", `tours/${tourId}?frame=gltf`);
  state.tour = tour;
  if (tour.status !== "done") {
    progress.hidden = tour.status === "failed";
    progress.value = tour.job ? tour.job.progress : 0;
    statusLine.textContent = tour.status === "failed"
      ? `Building the tour failed: ${tour.error || "see the jobs page"}`
      : `${tour.status}${tour.job ? ` · ${Math.round(tour.job.progress * 100)} %${tour.job.stage ? " · " + tour.job.stage : ""}` : ""}`;
    statusLine.dataset.status = tour.status;
    root.dataset.ready = "true";
    return tour.status !== "failed";
  }
  progress.hidden = true;
  statusLine.dataset.status = "done";
  statusLine.textContent = `${tour.stations.length} station(s) · panoramas ${tour.params.width}×${tour.params.width / 2}`;
  document.getElementById("viewer-card").hidden = false;
  state.annotations = await loadAnnotations();
  resize();
  if (tour.stations.length) hop(0);
  root.dataset.ready = "true";
  return false;
}

// For tests and the curious: look somewhere, and where a hotspot is on the screen.
state.look = (lon, lat) => { state.lon = lon; state.lat = lat; render(); };
state.hotspotOnScreen = (which) => {
  const h = hotspots.children.find((c) => c.userData.which === which);
  if (!h) return null;
  const p = h.getWorldPosition(new THREE.Vector3()).project(camera);
  if (p.z > 1) return null;
  const r = canvas.getBoundingClientRect();
  return { x: r.left + ((p.x + 1) / 2) * r.width, y: r.top + ((1 - p.y) / 2) * r.height };
};

window.addEventListener("resize", () => { resize(); render(); });
poll(load, 1000);
