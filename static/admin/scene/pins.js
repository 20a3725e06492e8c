// The 3D view's annotations (issue 12): the site's annotations as pins coloured by severity,
// hidden (or faded) where the site model is in front of them, and marking an anomaly by a ray
// from the view camera through the clicked pixel (the server casts it: POST …/annotations).
import * as THREE from "three";
import { canvasTexture, markLabel, textSprite } from "./labels.js";
import {
  avreg, canEdit, canvas, OCCLUDER_LAYER, pinsGroup, renderer, requestRender, root, scene, siteId,
  stage, state, vec, view,
} from "./world.js";

// Annotation pins by severity (distinct from the keypoints' magenta and the frustums' orange).
const SEVERITY_COLORS = { low: "#3b9bff", medium: "#ffd33d", high: "#ff2a2a", critical: "#b44dff" };
const CLICK_SLOP_PX = 4; // a press that moves less than this is a click, not an orbit

// Pins hidden by the site model. The model's meshes are also on OCCLUDER_LAYER; each frame
// they alone are rendered (both faces, as the server casts rays) into a depth texture the
// canvas's size, and every pin sprite and its label looks it up in its vertex shader around
// the pin's own pixel (3×3 texels; the farthest counts, so the surface a pin lies on never
// hides it). Model depth nearer than the pin by more than max(1 cm, 0.1 % of its depth) — the
// server's rule for `occluded` — drops the whole sprite; "Show pins through the model" draws
// such pins faded instead. Nothing but the model hides a pin (not the photos, frustums, grid).
export const OCCLUSION = { none: 0, hide: 1, fade: 2 };
const occluder = {
  target: null,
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

export function occlusionMode() {
  if (!state.hasModel || !pinsGroup.visible || !pins.size) return OCCLUSION.none;
  return occluder.through ? OCCLUSION.fade : OCCLUSION.hide;
}

// The model's depth, seen from the view, for the pins' shaders (see above).
export function renderOccluders() {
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

// ---- annotations: pins, and marking by a ray from the view camera ----------------------------

export const pins = new Map(); // id → {data, sprite, label}
const pinTextures = new Map();
export const marking = { on: false, pending: null, press: null, last: null };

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

export async function loadPins() {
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

// A pointer position on the canvas → the world ray (glTF frame) of that pixel from the view
// camera: THREE.Raycaster unprojects through the projection matrix (view offset included).
export function rayAt(clientX, clientY) {
  const rect = canvas.getBoundingClientRect();
  const px = { x: clientX - rect.left, y: clientY - rect.top };
  const ndc = new THREE.Vector2((px.x / rect.width) * 2 - 1, 1 - (px.y / rect.height) * 2);
  view.updateMatrixWorld();
  const caster = new THREE.Raycaster();
  caster.setFromCamera(ndc, view);
  return { px, origin: caster.ray.origin.clone(), direction: caster.ray.direction.clone().normalize() };
}

export function setMarkMode(on) {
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

// The pins' toggles, the annotation events, and marking (called once, by scene.js).
export function wirePins() {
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
}
