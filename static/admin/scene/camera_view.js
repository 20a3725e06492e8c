// The 3D view's cameras (issue 5 §4): each registered camera as a frustum with its photo on
// the overlay rectangle, the camera list, "view from this camera" (the registration's pose in
// the glTF frame and its intrinsics, letterboxed to the photo), the model drawn as its outline
// while seen from a camera, and d_av (paper 001 eqs. 19–21) live and from the server. Above a
// camera's dav_threshold_px its photo is hidden and a camera icon marks it (paper 001 §5.3).
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { markLabel, textSprite } from "./labels.js";
import {
  avreg, buildKeypoints, cameraPage, canvas, COLORS, disposeWorld, hud, iconTexture, list, loadModel,
  project, quat, renderer, requestRender, root, siteId, stage, state, statusLine, vec, view,
  viewportSize, world,
} from "./world.js";

const QUALITY_INTERVAL_MS = 200; // the server's d_av while the view moves, at most this often
const PHOTO_MAX_SIDE = 1024;
const BROWSER_IMAGES = new Set(["image/jpeg", "image/png", "image/webp", "image/gif"]);

// Seen from a camera the model is drawn as its edges over a faint fill, so the photo shows
// through (issue 15 §3); in the free view it is solid again. The edges are made once.
export function setModelLook(look) {
  const model = state.model;
  if (!model || state.modelLook === look) return;
  state.modelLook = look;
  const outline = look === "outline";
  model.traverse((o) => {
    if (!o.isMesh) return;
    const materials = Array.isArray(o.material) ? o.material : [o.material];
    for (const m of materials) {
      if (m.userData.solid === undefined) {
        m.userData.solid = { transparent: m.transparent, opacity: m.opacity, depthWrite: m.depthWrite };
      }
      const solid = m.userData.solid;
      m.transparent = outline ? true : solid.transparent;
      m.opacity = outline ? 0.12 : solid.opacity;
      m.depthWrite = outline ? false : solid.depthWrite;
      m.needsUpdate = true;
    }
    if (outline && !o.userData.edges) {
      const edges = new THREE.LineSegments(
        new THREE.EdgesGeometry(o.geometry, 25),
        new THREE.LineBasicMaterial({ color: COLORS.outline }) // writes depth: the photo stays behind it
      );
      edges.name = "model-outline";
      edges.renderOrder = 15;
      o.add(edges);
      o.userData.edges = edges;
    }
    if (o.userData.edges) o.userData.edges.visible = outline;
  });
  root.dataset.modelLook = look;
}

// The orbit controls of the view (replaced with each new pose: see makeControls).
export let controls = null;

function makeControls(up) {
  // OrbitControls reads object.up once, when constructed: a new pose with another "up" (a
  // camera with roll) gets new controls, so orbiting turns about that camera's own up axis.
  if (controls) controls.dispose();
  view.up.copy(up);
  controls = new OrbitControls(view, canvas);
  controls.addEventListener("change", () => {
    requestRender();
    qualitySoon();
  });
  controls.addEventListener("end", () => requestQuality());
  return controls;
}

function modelKeypointsByName(bundle, assetId) {
  const asset = bundle.assets.find((a) => a.id === assetId);
  return new Map((asset ? asset.model_keypoints : []).map((p) => [p.name, vec(p)]));
}

function buildCamera(bundle, cam) {
  const entry = { data: cam, reg: cam.registration, group: new THREE.Group(), overlay: null,
                  icon: null, pairs: [], dav: null, texture: null };
  entry.group.name = `camera-${cam.id}`;
  world.add(entry.group);
  const reg = cam.registration;
  if (!reg) return entry;
  const apex = vec(reg.camera.position);
  const corners = reg.overlay.corners.map(vec); // top-left, top-right, bottom-right, bottom-left
  state.bounds.expandByPoint(apex);
  // The frustum: a short pyramid from the centre towards the overlay's corners.
  const depth = Math.min(reg.overlay.distance, Math.max(0.6, 0.08 * reg.overlay.distance));
  const near = corners.map((c) => apex.clone().lerp(c, depth / reg.overlay.distance));
  const points = [];
  for (let i = 0; i < 4; i++) points.push(apex, near[i], near[i], near[(i + 1) % 4]);
  // A tick on the top edge tells up from down.
  const top = near[0].clone().lerp(near[1], 0.5);
  points.push(top, top.clone().add(near[0].clone().sub(near[3]).multiplyScalar(0.25)));
  const lines = new THREE.LineSegments(
    new THREE.BufferGeometry().setFromPoints(points),
    new THREE.LineBasicMaterial({ color: COLORS.frustum })
  );
  lines.name = "frustum";
  entry.frustum = lines;
  entry.group.add(lines);
  const label = textSprite(cam.name, "#ffd8a8");
  markLabel(label, 1);
  label.position.copy(apex);
  entry.group.add(label);
  entry.apex = apex;
  entry.label = label;

  // The overlay rectangle (paper 001 eqs. 5–14): a unit plane scaled (width, height) at the
  // overlay's pose; its local (−½, +½) is the photo's top-left corner (DESIGN §4).
  const material = new THREE.MeshBasicMaterial({ color: 0x59636e, side: THREE.DoubleSide,
                                                 toneMapped: false, transparent: true });
  const overlay = new THREE.Mesh(new THREE.PlaneGeometry(1, 1), material);
  overlay.position.copy(vec(reg.overlay.position));
  overlay.quaternion.copy(quat(reg.overlay.rotation));
  overlay.scale.set(reg.overlay.width, reg.overlay.height, 1);
  overlay.name = "overlay";
  overlay.visible = false;
  entry.overlay = overlay;
  entry.group.add(overlay);
  const icon = new THREE.Sprite(new THREE.SpriteMaterial({ map: iconTexture, sizeAttenuation: false,
                                                         depthTest: false, transparent: true }));
  icon.scale.set(0.06, 0.06, 1);
  icon.position.copy(overlay.position);
  icon.renderOrder = 25;
  icon.name = "camera-icon";
  icon.visible = false;
  entry.icon = icon;
  entry.group.add(icon);

  // The pairs d_av compares (as the server does): inlier keypoints with a model keypoint of
  // that name; the photo keypoint is mapped onto the rectangle (affine in pixels).
  const model = modelKeypointsByName(bundle, cam.asset_id);
  const rejected = new Set(reg.rejected_keypoints);
  const [tl, tr, , bl] = corners;
  const right = tr.clone().sub(tl);
  const down = bl.clone().sub(tl);
  const { width: W, height: H } = reg.intrinsics;
  for (const r of reg.residuals) {
    if (rejected.has(r.name) || !model.has(r.name)) continue;
    const onOverlay = tl.clone().addScaledVector(right, r.x / W).addScaledVector(down, r.y / H);
    entry.pairs.push({ name: r.name, model: model.get(r.name), overlay: onOverlay });
  }
  return entry;
}

async function loadPhoto(entry, photo) {
  if (!photo || !entry.overlay) return;
  let side = PHOTO_MAX_SIDE;
  // A format a browser cannot decode (16-bit TIFF…) comes as a JPEG thumbnail: ask below
  // its own size so the server makes one.
  if (!BROWSER_IMAGES.has(photo.content_type)) side = Math.min(side, Math.max(photo.width, photo.height) - 1);
  try {
    const texture = await new THREE.TextureLoader().loadAsync(`${photo.url}?max_side=${side}`);
    texture.colorSpace = THREE.SRGBColorSpace;
    texture.anisotropy = renderer.capabilities.getMaxAnisotropy();
    if (entry.texture) entry.texture.dispose();
    entry.texture = texture;
    entry.overlay.material.map = texture;
    entry.overlay.material.color.set(0xffffff);
    entry.overlay.material.needsUpdate = true;
    entry.photoId = photo.id;
  } catch (err) {
    avreg.toast(`The photo of ${entry.data.name} could not be loaded`);
  }
  requestRender();
}

export async function load() {
  const bundle = await avreg.api("GET", `sites/${siteId}/scene?frame=gltf`);
  disposeWorld();
  state.bundle = bundle;
  buildKeypoints(bundle);
  const photos = [];
  for (const cam of bundle.cameras) {
    const entry = buildCamera(bundle, cam);
    state.cameras.set(cam.id, entry);
    photos.push(loadPhoto(entry, cam.latest_photo));
  }
  const model = loadModel().catch((err) => avreg.toast(`The site model could not be loaded: ${err.message}`));
  await Promise.all([...photos, model]);
  if (state.bounds.isEmpty()) state.bounds.set(new THREE.Vector3(-5, 0, -5), new THREE.Vector3(5, 3, 5));
  const size = state.bounds.getSize(new THREE.Vector3()).length();
  view.near = Math.max(0.01, size / 2000);
  view.far = Math.max(100, size * 20);
  const grid = new THREE.GridHelper(Math.ceil(size * 1.5), Math.ceil(size * 1.5), 0x3a4654, 0x27313d);
  grid.position.y = Math.min(0, state.bounds.min.y);
  grid.name = "grid";
  world.add(grid);
  renderList();
  const registered = bundle.cameras.filter((c) => c.registration).length;
  statusLine.textContent = `${bundle.assets.reduce((n, a) => n + a.model_keypoints.length, 0)} model keypoints · ` +
    `${registered} of ${bundle.cameras.length} cameras registered · frame ${bundle.axis_mapping}`;
}

// ---- the camera list ------------------------------------------------------------------------

function renderList() {
  list.replaceChildren();
  if (!state.bundle.cameras.length) {
    const li = document.createElement("li");
    li.className = "muted";
    li.textContent = "No cameras on this site yet.";
    list.append(li);
  }
  const assets = new Map(state.bundle.assets.map((a) => [a.id, a.name]));
  for (const cam of state.bundle.cameras) {
    const li = document.createElement("li");
    li.dataset.cameraId = cam.id;
    li.classList.toggle("on", cam.id === state.selectedId);
    const name = document.createElement(cameraPage ? "a" : "b");
    if (cameraPage) name.href = cameraPage.replace("999999999", cam.id);
    name.textContent = cam.name;
    const meta = document.createElement("span");
    meta.className = "muted";
    const reg = cam.registration;
    meta.textContent = ` ${assets.get(cam.asset_id)} · ${cam.mode}` +
      (reg ? ` · d_pnp ${reg.d_pnp.toFixed(2)} px` : " · not registered");
    const button = document.createElement("button");
    button.type = "button";
    button.className = "view-from";
    button.textContent = "View from this camera";
    button.disabled = !reg;
    button.addEventListener("click", () => viewFrom(cam.id));
    li.append(name, meta, document.createElement("br"), button);
    list.append(li);
  }
}

// ---- views ------------------------------------------------------------------------------------

function layout() {
  const box = stage.getBoundingClientRect();
  let w = Math.max(1, Math.floor(box.width));
  let h = Math.max(1, Math.floor(box.height));
  const entry = state.cameras.get(state.selectedId);
  if (state.mode === "camera" && entry) {
    // Letterbox to the photo's aspect: the canvas is the photo, scaled.
    const aspect = entry.reg.intrinsics.width / entry.reg.intrinsics.height;
    if (w / h > aspect) w = Math.max(1, Math.floor(h * aspect));
    else h = Math.max(1, Math.floor(w / aspect));
  }
  renderer.setSize(w, h);
  applyProjection();
  requestRender();
}

function applyProjection() {
  const entry = state.cameras.get(state.selectedId);
  const size = renderer.getSize(new THREE.Vector2());
  if (state.mode === "camera" && entry) {
    // The registration's intrinsics: vertical FoV from fy, the horizontal one from fx, and the
    // principal point as a view offset (zero for a centred one).
    // Offsets are in units of the normalised image plane (pixels / f), where a centred frustum
    // spans W/fx × H/fy; setViewOffset also sets aspect = fullWidth / fullHeight.
    const { fx, fy, cx, cy, width: W, height: H } = entry.reg.intrinsics;
    view.fov = entry.reg.camera.vertical_fov_deg;
    view.aspect = (W / fx) / (H / fy);
    if (Math.abs(cx - W / 2) > 1e-9 || Math.abs(cy - H / 2) > 1e-9) {
      const w = W / fx;
      const h = H / fy;
      view.setViewOffset(w, h, (W / 2 - cx) / fx, (H / 2 - cy) / fy, w, h);
    } else view.clearViewOffset();
  } else {
    view.aspect = size.x / size.y;
    view.clearViewOffset();
  }
  view.updateProjectionMatrix();
}

export function viewFrom(id) {
  const entry = state.cameras.get(id);
  if (!entry || !entry.reg) {
    avreg.toast("This camera has no registration yet: calibrate it first.");
    return false;
  }
  state.selectedId = id;
  state.mode = "camera";
  state.serverQuality = null;
  const reg = entry.reg;
  const q = quat(reg.camera.rotation);
  // Orbit about the point the camera looks at on the overlay, turning about its own up axis.
  makeControls(new THREE.Vector3(0, 1, 0).applyQuaternion(q));
  // The pose is set after the controls (their constructor aims the camera with lookAt) and
  // as is: lookAt would only reproduce it up to rounding.
  view.position.copy(vec(reg.camera.position));
  view.quaternion.copy(q);
  const forward = new THREE.Vector3(0, 0, -1).applyQuaternion(q);
  controls.target.copy(view.position).addScaledVector(forward, reg.overlay.distance);
  const url = new URL(window.location.href);
  url.searchParams.set("camera", id);
  history.replaceState(null, "", url);
  for (const li of list.children) li.classList.toggle("on", Number(li.dataset.cameraId) === id);
  for (const [other, e] of state.cameras) {
    if (e.frustum) e.frustum.material.color.set(other === id ? COLORS.frustumSelected : COLORS.frustum);
  }
  hud.hidden = false;
  hud.querySelector(".scene-hud-name").textContent = `${entry.data.name} (camera ${id})`;
  hud.querySelector(".scene-hud-threshold").textContent = entry.data.dav_threshold_px.toFixed(0);
  layout();
  requestQuality();
  return true;
}

export function overview() {
  state.mode = "free";
  const centre = state.bounds.getCenter(new THREE.Vector3());
  const size = Math.max(2, state.bounds.getSize(new THREE.Vector3()).length());
  view.fov = 50;
  makeControls(new THREE.Vector3(0, 1, 0));
  view.position.copy(centre).add(new THREE.Vector3(0.4, 0.35, 0.5).multiplyScalar(size));
  controls.target.copy(centre);
  layout();
  controls.update();
  const url = new URL(window.location.href);
  url.searchParams.delete("camera");
  history.replaceState(null, "", url);
  requestQuality();
}

// ---- d_av, live and from the server -----------------------------------------------------------

// eq. 19 over the visible pairs: mean distance between overlay and model keypoints, px.
function liveDav(entry) {
  if (!entry.pairs.length) return null;
  const model = project(entry.pairs.map((p) => p.model));
  const over = project(entry.pairs.map((p) => p.overlay));
  let sum = 0;
  let n = 0;
  for (let i = 0; i < model.length; i++) {
    if (!model[i] || !over[i]) continue;
    sum += Math.hypot(over[i].x - model[i].x, over[i].y - model[i].y);
    n++;
  }
  return n ? sum / n : Infinity;
}

function viewerBody() {
  const size = viewportSize();
  const q = view.quaternion.clone().normalize();
  return {
    frame: "gltf",
    viewer: {
      position: { x: view.position.x, y: view.position.y, z: view.position.z },
      rotation: { x: q.x, y: q.y, z: q.z, w: q.w },
      vertical_fov_deg: view.fov,
      viewport: { width: Math.round(size.x), height: Math.round(size.y) },
    },
  };
}

let qualityInFlight = null;
let qualityAgain = false;
let qualityLast = 0;
let qualityTimer = null;

function requestQuality() {
  clearTimeout(qualityTimer);
  qualityTimer = null;
  if (qualityInFlight) {
    qualityAgain = true;
    return qualityInFlight;
  }
  const id = state.selectedId;
  if (id === null) return Promise.resolve(null);
  qualityLast = performance.now();
  qualityInFlight = avreg
    .api("POST", `cameras/${id}/registration/quality`, viewerBody())
    .then((answer) => {
      if (id === state.selectedId) {
        state.serverQuality = answer;
        state.serverError = null;
      }
    })
    .catch((err) => {
      state.serverQuality = null;
      state.serverError = err.status === 422 ? "no keypoint in view" : err.message;
    })
    .finally(() => {
      qualityInFlight = null;
      updateHud();
      if (qualityAgain) {
        qualityAgain = false;
        requestQuality();
      }
    });
  return qualityInFlight;
}

function qualitySoon() {
  if (qualityTimer) return;
  const wait = Math.max(0, QUALITY_INTERVAL_MS - (performance.now() - qualityLast));
  qualityTimer = setTimeout(requestQuality, wait);
}

// The server's d_av for the view as it is now (waits for a request under way, then asks).
export async function serverQuality() {
  while (qualityInFlight) await qualityInFlight;
  await requestQuality();
  while (qualityInFlight) await qualityInFlight;
  return state.serverQuality;
}

// ---- rendering --------------------------------------------------------------------------------

export function updateVisibility() {
  for (const entry of state.cameras.values()) {
    if (!entry.overlay) continue;
    // Seen from (next to) its own centre a frustum degenerates to stray lines: hide it.
    const apart = view.position.distanceTo(entry.apex) > 0.05 * entry.reg.overlay.distance;
    entry.frustum.visible = apart;
    entry.label.visible = apart;
    entry.dav = liveDav(entry);
    const threshold = entry.data.dav_threshold_px;
    const within = entry.dav !== null && entry.dav <= threshold;
    const show = Boolean(entry.texture) && (within || state.alwaysPhotos);
    entry.overlay.visible = show;
    entry.overlay.material.opacity = state.opacity;
    entry.overlay.material.depthWrite = state.opacity >= 1;
    entry.icon.visible = !show;
  }
}

export function updateHud() {
  const entry = state.cameras.get(state.selectedId);
  if (!entry) return;
  const dav = entry.dav;
  const text = dav === null ? "–" : Number.isFinite(dav) ? dav.toFixed(2) : "∞";
  hud.querySelector(".scene-hud-dav").textContent = text;
  const server = state.serverQuality;
  hud.querySelector(".scene-hud-server").textContent = server
    ? `${server.d_av.toFixed(2)} px` : state.serverError || "…";
  const threshold = entry.data.dav_threshold_px;
  const shown = entry.overlay && entry.overlay.visible;
  hud.querySelector(".scene-hud-state").textContent = !entry.texture
    ? "no photo yet"
    : shown
      ? (dav !== null && dav <= threshold ? "photo shown" : "photo shown (any d_av)")
      : `photo hidden: d_av above ${threshold.toFixed(0)} px`;
  hud.dataset.dav = dav === null ? "" : String(dav);
  hud.dataset.overlay = shown ? "shown" : "hidden";
  hud.classList.toggle("over", dav !== null && dav > threshold);
}

// ---- wiring ---------------------------------------------------------------------------------

function siteEvent(detail) {
  return detail && state.cameras.has(detail.camera_id);
}

// The view's controls and the site's photo and registration events (called once, by scene.js).
export function wireCameraView() {
  document.getElementById("scene-overview").addEventListener("click", overview);
  document.getElementById("scene-always-photos").addEventListener("change", (e) => {
    state.alwaysPhotos = e.target.checked;
    requestRender();
  });
  document.getElementById("scene-opacity").addEventListener("input", (e) => {
    state.opacity = Number(e.target.value);
    requestRender();
  });
  new ResizeObserver(() => layout()).observe(stage);

  document.addEventListener("avreg:photo.created", (e) => {
    if (!siteEvent(e.detail)) return;
    const entry = state.cameras.get(e.detail.camera_id);
    const photo = Object.assign({}, entry.data.latest_photo || {}, {
      id: e.detail.photo_id, url: e.detail.url, width: entry.data.width, height: entry.data.height,
    });
    loadPhoto(entry, photo);
  });
  document.addEventListener("avreg:registration.updated", (e) => {
    if (!siteEvent(e.detail)) return;
    const selected = state.selectedId;
    const mode = state.mode;
    load().then(() => {
      if (mode === "camera" && selected === e.detail.camera_id) viewFrom(selected);
      else requestRender();
    }).catch((err) => avreg.toast(err.message));
  });
}
