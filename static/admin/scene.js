// The 3D view of a site (issue 5 §4): model keypoints (and the site's glTF model), every
// registered camera as a frustum with its photo on the overlay rectangle, and "view from this
// camera", which puts the three.js camera at the registration's pose (frame=gltf) with the
// registration's intrinsics, so the photo's keypoints sit on the model's. Moving away shows
// d_av (paper 001 eqs. 19–21) live; above a camera's dav_threshold_px its photo is hidden and a
// camera icon marks it (paper 001 §5.3).
//
// Everything posed comes from the server in the glTF frame (GET /api/v1/sites/{id}/scene?
// frame=gltf); nothing here converts frames. d_av is computed here every frame from what is
// on screen and checked against POST /cameras/{id}/registration/quality (throttled).
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";

const avreg = window.avreg;
const root = document.getElementById("scene-root");
const stage = document.getElementById("scene-stage");
const canvas = document.getElementById("scene-canvas");
const hud = document.getElementById("scene-hud");
const statusLine = document.getElementById("scene-status");
const list = document.getElementById("scene-cameras");
const siteId = Number(root.dataset.siteId);
const initialCamera = root.dataset.camera ? Number(root.dataset.camera) : null;
const cameraPage = root.dataset.cameraPage || "";
const canEdit = root.dataset.canEdit === "true";
const annotationPage = root.dataset.annotationPage || "";

const COLORS = {
  keypoint: 0xff00ff, // model keypoints: magenta rings, drawn over everything
  frustum: 0xffa028,
  frustumSelected: 0x33c3ff,
  background: 0x141a22,
  outline: 0x00ffc8, // the site model's edges when seen from a camera
};
const QUALITY_INTERVAL_MS = 200; // the server's d_av while the view moves, at most this often
const PHOTO_MAX_SIDE = 1024;
const BROWSER_IMAGES = new Set(["image/jpeg", "image/png", "image/webp", "image/gif"]);
// Annotation pins by severity (distinct from the keypoints' magenta and the frustums' orange).
const SEVERITY_COLORS = { low: "#3b9bff", medium: "#ffd33d", high: "#ff2a2a", critical: "#b44dff" };
const CLICK_SLOP_PX = 4; // a press that moves less than this is a click, not an orbit

let resolveReady, rejectReady;
const ready = new Promise((resolve, reject) => {
  resolveReady = resolve;
  rejectReady = reject;
});
ready.catch(() => {}); // a failed load is reported on the page (status line, toast)

// ---- renderer, scene, viewer --------------------------------------------------------------

// preserveDrawingBuffer: the canvas keeps its last frame, so tests (and "save image") read it.
const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio || 1);
const scene = new THREE.Scene();
scene.background = new THREE.Color(COLORS.background);
scene.add(new THREE.HemisphereLight(0xffffff, 0x404850, 2.2));
const sun = new THREE.DirectionalLight(0xffffff, 1.5);
sun.position.set(30, 60, 20);
scene.add(sun);

const view = new THREE.PerspectiveCamera(50, 1, 0.05, 2000);
let controls = null;
const world = new THREE.Group(); // everything of the site (cleared on reload)
scene.add(world);
const pinsGroup = new THREE.Group(); // the site's annotations (reloaded on their events)
pinsGroup.name = "annotations";
scene.add(pinsGroup);

// Pins hidden by the site model. The model's meshes are also on OCCLUDER_LAYER; each frame
// they alone are rendered (both faces, as the server casts rays) into a depth texture the
// canvas's size, and every pin sprite and its label looks it up in its vertex shader around
// the pin's own pixel (3×3 texels; the farthest counts, so the surface a pin lies on never
// hides it). Model depth nearer than the pin by more than max(1 cm, 0.1 % of its depth) — the
// server's rule for `occluded` — drops the whole sprite; "Show pins through the model" draws
// such pins faded instead. Nothing but the model hides a pin (not the photos, frustums, grid).
const OCCLUDER_LAYER = 1;
const OCCLUSION = { none: 0, hide: 1, fade: 2 };
const occluder = {
  target: null,
  hasModel: false,
  through: false,
  material: new THREE.MeshBasicMaterial({ side: THREE.DoubleSide, colorWrite: false }),
  uniforms: {
    pinOccluderDepth: { value: null },
    pinOccluderTexel: { value: new THREE.Vector2(1, 1) },
    pinOccluderNear: { value: 0.1 },
    pinOccluderFar: { value: 1000 },
    pinOcclusion: { value: OCCLUSION.none },
  },
};
const PIN_VERTEX_HEAD = `
uniform highp sampler2D pinOccluderDepth;
uniform vec2 pinOccluderTexel;
uniform float pinOccluderNear;
uniform float pinOccluderFar;
uniform int pinOcclusion;
varying float vPinHidden;
float pinHidden() {
  if ( pinOcclusion == 0 ) return 0.0;
  vec4 anchor = modelViewMatrix * vec4( 0.0, 0.0, 0.0, 1.0 );
  vec4 clip = projectionMatrix * anchor;
  if ( clip.w <= 0.0 ) return 0.0;
  vec2 uv = clip.xy / clip.w * 0.5 + 0.5;
  if ( any( lessThan( uv, vec2( 0.0 ) ) ) || any( greaterThan( uv, vec2( 1.0 ) ) ) ) return 0.0;
  float farthest = 0.0;
  for ( int i = -1; i <= 1; i ++ ) {
    for ( int j = -1; j <= 1; j ++ ) {
      vec2 at = uv + vec2( float( i ), float( j ) ) * pinOccluderTexel;
      farthest = max( farthest, texture( pinOccluderDepth, at ).x );
    }
  }
  if ( farthest >= 1.0 ) return 0.0; // no model around the pin's pixel
  float n = pinOccluderNear;
  float f = pinOccluderFar;
  float surface = - ( n * f ) / ( ( f - n ) * farthest - f ); // perspective depth → view distance
  float depth = - anchor.z;
  return surface < depth - max( 0.01, 1e-3 * depth ) ? 1.0 : 0.0;
}
`;

function patchPinShader(shader) {
  Object.assign(shader.uniforms, occluder.uniforms);
  const draw = "gl_Position = projectionMatrix * mvPosition;";
  const colour = "vec4 diffuseColor = vec4( diffuse, opacity );";
  if (!shader.vertexShader.includes(draw) || !shader.fragmentShader.includes(colour)) {
    console.warn("three.js sprite shader changed: pins are not tested against the model");
    return;
  }
  shader.vertexShader = PIN_VERTEX_HEAD + shader.vertexShader.replace(draw, `${draw}
	vPinHidden = pinHidden();
	if ( vPinHidden > 0.5 && pinOcclusion == 1 ) gl_Position = vec4( 0.0, 0.0, 2.0, 1.0 ); // clipped`);
  shader.fragmentShader = "varying float vPinHidden;\n" + shader.fragmentShader.replace(
    colour, "vec4 diffuseColor = vec4( diffuse, opacity * ( vPinHidden > 0.5 ? 0.35 : 1.0 ) );");
}

function occludable(material) {
  material.onBeforeCompile = patchPinShader; // one function: one program per sprite kind
  return material;
}

function occlusionMode() {
  if (!occluder.hasModel || !pinsGroup.visible || !pins.size) return OCCLUSION.none;
  return occluder.through ? OCCLUSION.fade : OCCLUSION.hide;
}

// The model's depth, seen from the view, for the pins' shaders (see above).
function renderOccluders() {
  const u = occluder.uniforms;
  u.pinOcclusion.value = occlusionMode();
  if (u.pinOcclusion.value === OCCLUSION.none) return;
  const size = renderer.getDrawingBufferSize(new THREE.Vector2());
  if (!occluder.target || occluder.target.width !== size.x || occluder.target.height !== size.y) {
    if (occluder.target) {
      occluder.target.depthTexture.dispose();
      occluder.target.dispose();
    }
    occluder.target = new THREE.WebGLRenderTarget(size.x, size.y, {
      depthBuffer: true, depthTexture: new THREE.DepthTexture(size.x, size.y),
    });
  }
  u.pinOccluderDepth.value = occluder.target.depthTexture;
  u.pinOccluderTexel.value.set(1 / size.x, 1 / size.y);
  u.pinOccluderNear.value = view.near;
  u.pinOccluderFar.value = view.far;
  const mask = view.layers.mask;
  view.layers.set(OCCLUDER_LAYER);
  scene.overrideMaterial = occluder.material;
  renderer.setRenderTarget(occluder.target);
  renderer.render(scene, view);
  renderer.setRenderTarget(null);
  scene.overrideMaterial = null;
  view.layers.mask = mask;
}

const state = {
  bundle: null,
  cameras: new Map(), // id → entry (see buildCamera)
  selectedId: null,
  mode: "free", // "free" | "camera" (letterboxed to the camera's photo, its intrinsics)
  alwaysPhotos: false,
  opacity: 1,
  bounds: new THREE.Box3(),
  serverQuality: null, // the last answer of /registration/quality for the selected camera
  serverError: null,
  model: null, // the site model's glTF scene, when there is one
  modelLook: "solid", // "solid" | "outline": outline while viewing from a camera
};

// Seen from a camera the model is drawn as its edges over a faint fill, so the photo shows
// through (issue 15 §3); in the free view it is solid again. The edges are made once.
function setModelLook(look) {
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

// ---- sprites (labels, the camera icon, the keypoint ring) ----------------------------------

function canvasTexture(draw, width, height) {
  const c = document.createElement("canvas");
  c.width = width;
  c.height = height;
  draw(c.getContext("2d"), width, height);
  const texture = new THREE.CanvasTexture(c);
  texture.colorSpace = THREE.SRGBColorSpace;
  return texture;
}

function textSprite(text, color) {
  const font = "600 26px system-ui, sans-serif";
  const probe = document.createElement("canvas").getContext("2d");
  probe.font = font;
  const width = Math.ceil(probe.measureText(text).width) + 20;
  const texture = canvasTexture((ctx, w, h) => {
    ctx.fillStyle = "rgba(16, 22, 30, 0.78)";
    ctx.beginPath();
    ctx.roundRect(0, 0, w, h, 8);
    ctx.fill();
    ctx.font = font;
    ctx.fillStyle = color;
    ctx.textBaseline = "middle";
    ctx.fillText(text, 10, h / 2 + 1);
  }, width, 38);
  const sprite = new THREE.Sprite(
    new THREE.SpriteMaterial({ map: texture, sizeAttenuation: false, depthTest: false, transparent: true })
  );
  const height = 0.032;
  sprite.scale.set((height * width) / 38, height, 1);
  sprite.center.set(0, -0.3);
  sprite.renderOrder = 30;
  return sprite;
}

function markLabel(sprite, rank) {
  sprite.userData.label = true;
  sprite.userData.rank = rank;
  sprite.userData.center = sprite.center.clone();
  return sprite;
}

const iconTexture = canvasTexture((ctx, w) => {
  ctx.fillStyle = "rgba(16, 22, 30, 0.85)";
  ctx.beginPath();
  ctx.arc(w / 2, w / 2, w / 2 - 2, 0, 2 * Math.PI);
  ctx.fill();
  ctx.fillStyle = "#ffd33d";
  ctx.beginPath();
  ctx.roundRect(w * 0.2, w * 0.36, w * 0.6, w * 0.38, 6);
  ctx.fill();
  ctx.fillRect(w * 0.38, w * 0.27, w * 0.22, w * 0.1);
  ctx.fillStyle = "rgba(16, 22, 30, 1)";
  ctx.beginPath();
  ctx.arc(w / 2, w * 0.55, w * 0.12, 0, 2 * Math.PI);
  ctx.fill();
}, 64, 64);

const ringTexture = canvasTexture((ctx, w) => {
  ctx.strokeStyle = "#fff";
  ctx.lineWidth = w * 0.14; // smaller rings mark points without hiding the scene (issue 15 §3)
  ctx.beginPath();
  ctx.arc(w / 2, w / 2, w * 0.4, 0, 2 * Math.PI);
  ctx.stroke();
}, 64, 64);

// ---- building the site ----------------------------------------------------------------------

const vec = (p) => new THREE.Vector3(p.x, p.y, p.z);
const quat = (q) => new THREE.Quaternion(q.x, q.y, q.z, q.w).normalize();

function buildKeypoints(bundle) {
  const positions = [];
  for (const asset of bundle.assets) {
    const points = asset.model_keypoints.map(vec);
    points.forEach((p) => {
      positions.push(p.x, p.y, p.z);
      state.bounds.expandByPoint(p);
    });
    if (points.length) {
      const centre = new THREE.Box3().setFromPoints(points).getCenter(new THREE.Vector3());
      const label = textSprite(asset.name, "#e6edf3");
      markLabel(label, 0);
      label.position.copy(centre);
      label.name = `asset-label-${asset.id}`;
      world.add(label);
    }
  }
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute("position", new THREE.Float32BufferAttribute(positions, 3));
  const markers = new THREE.Points(
    geometry,
    new THREE.PointsMaterial({
      color: COLORS.keypoint,
      map: ringTexture,
      size: 16,
      sizeAttenuation: false,
      transparent: true,
      opacity: 0.9,
      alphaTest: 0.3,
      depthTest: false,
      depthWrite: false,
    })
  );
  markers.name = "model-keypoints";
  markers.renderOrder = 20;
  world.add(markers);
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

async function loadModel() {
  const response = await fetch(`/api/v1/sites/${siteId}/model`, { credentials: "same-origin" });
  if (response.status === 404) return null; // no model uploaded: keypoints only
  if (!response.ok) throw new Error(`the site model answered ${response.status}`);
  const data = await response.arrayBuffer();
  const gltf = await new GLTFLoader().parseAsync(data, "");
  gltf.scene.name = "site-model";
  gltf.scene.traverse((o) => {
    if (o.isMesh) o.layers.enable(OCCLUDER_LAYER);
  });
  world.add(gltf.scene); // already in the glTF frame (y up), metres
  occluder.hasModel = true;
  state.model = gltf.scene;
  state.bounds.union(new THREE.Box3().setFromObject(gltf.scene));
  return gltf.scene;
}

function disposeWorld() {
  world.traverse((o) => {
    if (o.geometry) o.geometry.dispose();
    if (o.material) {
      if (o.material.map && o.material.map !== iconTexture && o.material.map !== ringTexture) o.material.map.dispose();
      o.material.dispose();
    }
  });
  world.clear();
  occluder.hasModel = false;
  state.cameras.clear();
  state.bounds.makeEmpty();
}

async function load() {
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

function viewFrom(id) {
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

function overview() {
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

function viewportSize() {
  return renderer.getSize(new THREE.Vector2());
}

// Canvas pixels (origin top-left, y down) of world points seen by the viewer; null behind it.
function project(points) {
  view.updateMatrixWorld();
  const size = viewportSize();
  return points.map((p) => {
    const local = p.clone().applyMatrix4(view.matrixWorldInverse);
    if (local.z >= 0) return null; // a three.js camera looks along −z
    const ndc = local.applyMatrix4(view.projectionMatrix);
    return { x: ((ndc.x + 1) / 2) * size.x, y: ((1 - ndc.y) / 2) * size.y };
  });
}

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
async function serverQuality() {
  while (qualityInFlight) await qualityInFlight;
  await requestQuality();
  while (qualityInFlight) await qualityInFlight;
  return state.serverQuality;
}

// ---- rendering --------------------------------------------------------------------------------

function updateVisibility() {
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

function updateHud() {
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

// Labels (asset names, camera names, pins) are screen-sized sprites: near an edge one flips
// to the side that keeps it on screen, and one that would cover a label already placed is
// hidden for this frame (asset labels first, then cameras, then pins) — issue 15 §3.
function declutterLabels() {
  const size = viewportSize();
  const vw = size.x, vh = size.y;
  if (!vw || !vh) return;
  const perUnit = vh / (2 * Math.tan(THREE.MathUtils.degToRad(view.fov) / 2)); // px per sprite unit
  const placed = [];
  const labels = [];
  scene.traverse((o) => {
    if (o.isSprite && o.userData.label) labels.push(o);
  });
  labels.sort((a, b) => a.userData.rank - b.userData.rank);
  const p = new THREE.Vector3();
  let hidden = 0;
  for (const sprite of labels) {
    sprite.material.visible = true;
    if (!sprite.parent || !isShown(sprite)) continue;
    sprite.getWorldPosition(p).project(view);
    if (p.z > 1 || p.z < -1) continue;
    const x = (p.x + 1) / 2 * vw, y = (1 - p.y) / 2 * vh;
    const w = sprite.scale.x * perUnit, h = sprite.scale.y * perUnit;
    const base = sprite.userData.center;
    sprite.center.set(x + w * (1 - base.x) > vw - 2 ? 1 : base.x, y - h * (1 - base.y) < 2 ? 1.3 : base.y);
    const left = x - w * sprite.center.x, top = y - h * (1 - sprite.center.y);
    const box = [left, top, left + w, top + h];
    if (placed.some((b) => box[0] < b[2] && box[2] > b[0] && box[1] < b[3] && box[3] > b[1])) {
      sprite.material.visible = false;
      hidden += 1;
      continue;
    }
    placed.push(box);
  }
  root.dataset.labelsHidden = String(hidden);
}

function isShown(o) {
  for (let n = o; n; n = n.parent) if (!n.visible) return false;
  return true;
}

function renderNow() {
  updateVisibility();
  setModelLook(state.mode === "camera" ? "outline" : "solid");
  declutterLabels();
  renderOccluders();
  renderer.render(scene, view);
  updateHud();
}

let frameRequest = null;
const frameWaiters = [];
function requestRender() {
  if (frameRequest !== null) return;
  frameRequest = requestAnimationFrame(() => {
    frameRequest = null;
    renderNow();
    frameWaiters.splice(0).forEach((resolve) => resolve());
  });
}
const nextFrame = () => new Promise((resolve) => {
  frameWaiters.push(resolve);
  requestRender();
});

// ---- wiring ---------------------------------------------------------------------------------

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

function siteEvent(detail) {
  return detail && state.cameras.has(detail.camera_id);
}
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

// ---- annotations: pins, and marking by a ray from the view camera ----------------------------

const pins = new Map(); // id → {data, sprite, label}
const pinTextures = new Map();
const marking = { on: false, pending: null, press: null, last: null };

function pinTexture(severity) {
  if (!pinTextures.has(severity)) {
    pinTextures.set(severity, canvasTexture((ctx, w) => {
      ctx.fillStyle = "rgba(10, 12, 16, 0.95)";
      ctx.beginPath();
      ctx.arc(w / 2, w / 2, w / 2 - 1, 0, 2 * Math.PI);
      ctx.fill();
      ctx.fillStyle = SEVERITY_COLORS[severity] || SEVERITY_COLORS.medium;
      ctx.beginPath();
      ctx.arc(w / 2, w / 2, w * 0.36, 0, 2 * Math.PI);
      ctx.fill();
    }, 64, 64));
  }
  return pinTextures.get(severity);
}

function clearPins() {
  for (const p of pins.values()) {
    p.sprite.material.dispose();
    p.label.material.map.dispose();
    p.label.material.dispose();
  }
  pinsGroup.clear();
  pins.clear();
}

async function loadPins() {
  const items = [];
  let cursor = null;
  do {
    const page = await avreg.api("GET", `sites/${siteId}/annotations?frame=gltf&limit=500${cursor ? "&cursor=" + cursor : ""}`);
    items.push(...page.items);
    cursor = page.next_cursor;
  } while (cursor);
  clearPins();
  for (const a of items) {
    const sprite = new THREE.Sprite(occludable(new THREE.SpriteMaterial({
      map: pinTexture(a.severity), sizeAttenuation: false, depthTest: false, transparent: true,
    })));
    sprite.scale.set(0.036, 0.036, 1);
    sprite.position.copy(vec(a.position)); // the server's glTF frame: as is
    sprite.renderOrder = 40;
    sprite.name = `annotation-${a.id}`;
    const label = textSprite(`${a.label} · ${a.severity} · ${a.status.replace("_", " ")}`, "#e6edf3");
    occludable(label.material); // hidden (or faded) with its pin
    label.position.copy(sprite.position);
    label.center.set(-0.08, -0.45);
    markLabel(label, 2);
    label.renderOrder = 41;
    pinsGroup.add(sprite, label);
    pins.set(a.id, { data: a, sprite, label });
  }
  const status = document.getElementById("scene-pins-status");
  status.textContent = items.length
    ? `${items.length} annotation${items.length === 1 ? "" : "s"} pinned` : "No annotations yet.";
  status.dataset.count = String(items.length);
  requestRender();
  return items;
}

document.getElementById("scene-show-pins").addEventListener("change", (e) => {
  pinsGroup.visible = e.target.checked;
  requestRender();
});
document.getElementById("scene-pins-through").addEventListener("change", (e) => {
  occluder.through = e.target.checked;
  requestRender();
});
for (const type of ["annotation.created", "annotation.updated", "annotation.deleted"]) {
  document.addEventListener("avreg:" + type, (e) => {
    if (e.detail && e.detail.site_id === siteId) loadPins().catch((err) => avreg.toast(err.message));
  });
}

// A pointer position on the canvas → the world ray (glTF frame) of that pixel from the view
// camera: THREE.Raycaster unprojects through the projection matrix (view offset included).
function rayAt(clientX, clientY) {
  const rect = canvas.getBoundingClientRect();
  const px = { x: clientX - rect.left, y: clientY - rect.top };
  const ndc = new THREE.Vector2((px.x / rect.width) * 2 - 1, 1 - (px.y / rect.height) * 2);
  view.updateMatrixWorld();
  const caster = new THREE.Raycaster();
  caster.setFromCamera(ndc, view);
  return { px, origin: caster.ray.origin.clone(), direction: caster.ray.direction.clone().normalize() };
}

function setMarkMode(on) {
  marking.on = on;
  const toggle = document.getElementById("scene-mark-toggle");
  if (toggle) {
    toggle.setAttribute("aria-pressed", on ? "true" : "false");
    toggle.textContent = on ? "Marking: click the model (Esc to stop)" : "Mark anomaly";
  }
  stage.classList.toggle("marking", on);
  if (!on) closeMarkForm();
}

function openMarkForm(ray) {
  const form = document.getElementById("scene-mark-form");
  const q = view.quaternion.clone().normalize();
  // The view as it is at the click: the annotation's viewpoint (glTF frame, three.js camera).
  marking.pending = {
    ray,
    viewpoint: {
      position: { x: view.position.x, y: view.position.y, z: view.position.z },
      rotation: { x: q.x, y: q.y, z: q.z, w: q.w },
      vertical_fov_deg: view.fov,
      aspect_ratio: view.aspect,
    },
    cameraId: state.mode === "camera" ? state.selectedId : null,
  };
  document.getElementById("scene-mark-errors").replaceChildren();
  document.getElementById("scene-mark-at").textContent = `at canvas x ${ray.px.x.toFixed(1)}, y ${ray.px.y.toFixed(1)} px`;
  form.hidden = false;
  const box = stage.getBoundingClientRect();
  const c = canvas.getBoundingClientRect();
  const left = c.left - box.left + ray.px.x + 14;
  const top = c.top - box.top + ray.px.y + 14;
  form.style.left = `${Math.max(0, Math.min(left, box.width - form.offsetWidth))}px`;
  form.style.top = `${Math.max(0, Math.min(top, box.height - form.offsetHeight))}px`;
  document.getElementById("scene-mark-label").focus();
}

function closeMarkForm() {
  marking.pending = null;
  const form = document.getElementById("scene-mark-form");
  if (form) form.hidden = true;
}

async function submitMark() {
  const pending = marking.pending;
  if (!pending) return null;
  const form = document.getElementById("scene-mark-form");
  const errors = document.getElementById("scene-mark-errors");
  errors.replaceChildren();
  const label = document.getElementById("scene-mark-label").value.trim();
  const say = (field, text) => {
    const p = document.createElement("p");
    p.className = "error";
    p.dataset.field = field;
    p.textContent = text;
    errors.append(p);
  };
  if (!label) {
    say("label", "give the anomaly a label");
    return null;
  }
  const { origin, direction } = pending.ray;
  const body = {
    frame: "gltf",
    label,
    severity: document.getElementById("scene-mark-severity").value,
    ray: {
      origin: { x: origin.x, y: origin.y, z: origin.z },
      direction: { x: direction.x, y: direction.y, z: direction.z },
    },
    viewpoint: pending.viewpoint,
  };
  const note = document.getElementById("scene-mark-note").value.trim();
  if (note) body.note = note;
  if (pending.cameraId !== null) body.camera_id = pending.cameraId;
  form.dataset.state = "running";
  document.getElementById("scene-mark-save").disabled = true;
  try {
    const a = await avreg.api("POST", `sites/${siteId}/annotations?frame=gltf`, body);
    form.dataset.state = "done";
    marking.last = { id: a.id, px: pending.ray.px };
    root.dataset.lastAnnotation = String(a.id);
    document.getElementById("scene-mark-label").value = "";
    document.getElementById("scene-mark-note").value = "";
    closeMarkForm();
    avreg.toast(`Marked #${a.id} “${a.label}” on the ${a.surface} at ${a.distance.toFixed(2)} m`, "info");
    await loadPins();
    return a;
  } catch (err) {
    form.dataset.state = "failed";
    const problems = (err.problem && err.problem.errors) || [];
    if (err.status === 422 && problems.some((p) => p.field === "surface")) {
      say("surface", `Nothing was hit there: ${err.message}`);
    } else say(problems[0] ? problems[0].field : "form", err.status ? `${err.status}: ${err.message}` : err.message);
    return null;
  } finally {
    document.getElementById("scene-mark-save").disabled = false;
  }
}

if (canEdit && document.getElementById("scene-mark-toggle")) {
  document.getElementById("scene-mark-toggle").addEventListener("click", () => setMarkMode(!marking.on));
  document.getElementById("scene-mark-form").addEventListener("submit", (e) => {
    e.preventDefault();
    submitMark();
  });
  document.getElementById("scene-mark-cancel").addEventListener("click", closeMarkForm);
  document.addEventListener("keydown", (e) => {
    if (e.key !== "Escape" || !marking.on) return;
    if (marking.pending) closeMarkForm();
    else setMarkMode(false);
  });
  canvas.addEventListener("pointerdown", (e) => {
    if (!marking.on || e.button !== 0) return;
    marking.press = { x: e.clientX, y: e.clientY, id: e.pointerId };
  });
  canvas.addEventListener("pointerup", (e) => {
    const press = marking.press;
    marking.press = null;
    if (!marking.on || !press || press.id !== e.pointerId) return;
    if (Math.hypot(e.clientX - press.x, e.clientY - press.y) >= CLICK_SLOP_PX) return; // an orbit
    openMarkForm(rayAt(e.clientX, e.clientY));
  });
}

window.avregScene = {
  ready,
  THREE,
  renderer,
  scene,
  get camera() { return view; },
  get controls() { return controls; },
  cameras: state.cameras,
  viewFrom,
  overview,
  render: () => nextFrame(),
  project: (id, which) => {
    const entry = state.cameras.get(id);
    return project(entry.pairs.map((p) => p[which]));
  },
  pairs: (id) => state.cameras.get(id).pairs.map((p) => p.name),
  // Annotations: canvas pixels of glTF-frame points, the pins as drawn, marking.
  projectPoints: (points) => project(points.map(vec)),
  pins: () => [...pins.values()].map((p) => ({ id: p.data.id, label: p.data.label, severity: p.data.severity,
                                               position: { x: p.sprite.position.x, y: p.sprite.position.y, z: p.sprite.position.z },
                                               visible: pinsGroup.visible && p.sprite.visible })),
  projectPin: (id) => (pins.has(id) ? project([pins.get(id).sprite.position])[0] : null),
  // How pins meet the model this frame: "none" (no model, or no pins shown), "hide", "fade".
  pinOcclusion: () => Object.keys(OCCLUSION).find((k) => OCCLUSION[k] === occlusionMode()),
  loadPins,
  setMarkMode,
  rayAt: (x, y) => {
    const r = rayAt(x, y);
    return { px: r.px, origin: { x: r.origin.x, y: r.origin.y, z: r.origin.z }, direction: { x: r.direction.x, y: r.direction.y, z: r.direction.z } };
  },
  get lastMark() { return marking.last; },
  serverQuality,
  // Render, bring the server's d_av up to date, and report what is on screen.
  async settle() {
    await nextFrame();
    if (state.selectedId !== null) await serverQuality();
    await nextFrame();
    return this.state();
  },
  state() {
    const entry = state.cameras.get(state.selectedId);
    const size = viewportSize();
    return {
      selected: state.selectedId,
      mode: state.mode,
      dav: entry ? entry.dav : null,
      serverDav: state.serverQuality ? state.serverQuality.d_av : null,
      serverVisible: state.serverQuality ? state.serverQuality.overlay_visible : null,
      threshold: entry ? entry.data.dav_threshold_px : null,
      overlayVisible: entry && entry.overlay ? entry.overlay.visible : null,
      iconVisible: entry && entry.icon ? entry.icon.visible : null,
      canvas: { width: size.x, height: size.y },
    };
  },
};

Promise.all([load(), loadPins().catch((err) => avreg.toast(`The annotations could not be loaded: ${err.message}`))])
  .then(() => {
    root.dataset.ready = "loading";
    if (initialCamera !== null && state.cameras.has(initialCamera) && viewFrom(initialCamera)) {
      return window.avregScene.settle();
    }
    overview();
    return window.avregScene.settle();
  })
  .then(() => {
    root.dataset.ready = "true";
    resolveReady(window.avregScene);
  })
  .catch((err) => {
    statusLine.textContent = `The scene could not be loaded: ${err.message}`;
    root.dataset.ready = "error";
    rejectReady(err);
    avreg.toast(err.message);
  });
