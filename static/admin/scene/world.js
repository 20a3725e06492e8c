// The 3D view's world (issue 5 §4): the page's elements, the renderer, the three.js scene and
// viewer, the shared state, the site's model keypoints and glTF model, projection to canvas
// pixels, and the render loop. Everything posed is in the glTF frame, as the server sends it.
// The other modules (static/admin/scene/*.js) build on this one; static/admin/scene.js wires them.
import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
import { canvasTexture, markLabel, textSprite } from "./labels.js";

export const avreg = window.avreg;
export const root = document.getElementById("scene-root");
export const stage = document.getElementById("scene-stage");
export const canvas = document.getElementById("scene-canvas");
export const hud = document.getElementById("scene-hud");
export const statusLine = document.getElementById("scene-status");
export const list = document.getElementById("scene-cameras");
export const siteId = Number(root.dataset.siteId);
export const initialCamera = root.dataset.camera ? Number(root.dataset.camera) : null;
export const cameraPage = root.dataset.cameraPage || "";
export const canEdit = root.dataset.canEdit === "true";

export const COLORS = {
  keypoint: 0xff00ff, // model keypoints: magenta rings, drawn over everything
  frustum: 0xffa028,
  frustumSelected: 0x33c3ff,
  background: 0x141a22,
  outline: 0x00ffc8, // the site model's edges when seen from a camera
};

// ---- renderer, scene, viewer --------------------------------------------------------------

// preserveDrawingBuffer: the canvas keeps its last frame, so tests (and "save image") read it.
export const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio || 1);
export const scene = new THREE.Scene();
scene.background = new THREE.Color(COLORS.background);
scene.add(new THREE.HemisphereLight(0xffffff, 0x404850, 2.2));
const sun = new THREE.DirectionalLight(0xffffff, 1.5);
sun.position.set(30, 60, 20);
scene.add(sun);

export const view = new THREE.PerspectiveCamera(50, 1, 0.05, 2000);

export const world = new THREE.Group(); // everything of the site (cleared on reload)
scene.add(world);
export const pinsGroup = new THREE.Group(); // the site's annotations (reloaded on their events)
pinsGroup.name = "annotations";
scene.add(pinsGroup);

// The layer the model's meshes are also on: the pins' occlusion test renders it alone (pins.js).
export const OCCLUDER_LAYER = 1;

export const state = {
  bundle: null,
  cameras: new Map(), // id → entry (see buildCamera in camera_view.js)
  selectedId: null,
  mode: "free", // "free" | "camera" (letterboxed to the camera's photo, its intrinsics)
  alwaysPhotos: false,
  opacity: 1,
  bounds: new THREE.Box3(),
  serverQuality: null, // the last answer of /registration/quality for the selected camera
  serverError: null,
  model: null, // the site model's glTF scene, when there is one
  modelLook: "solid", // "solid" | "outline": outline while viewing from a camera
  hasModel: false, // the model is loaded (and so may hide pins)
};

// ---- sprites (the camera icon, the keypoint ring) -------------------------------------------

export const iconTexture = canvasTexture((ctx, w) => {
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

export const vec = (p) => new THREE.Vector3(p.x, p.y, p.z);
export const quat = (q) => new THREE.Quaternion(q.x, q.y, q.z, q.w).normalize();

export function buildKeypoints(bundle) {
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

export async function loadModel() {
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
  state.hasModel = true;
  state.model = gltf.scene;
  state.bounds.union(new THREE.Box3().setFromObject(gltf.scene));
  return gltf.scene;
}

export function disposeWorld() {
  world.traverse((o) => {
    if (o.geometry) o.geometry.dispose();
    if (o.material) {
      if (o.material.map && o.material.map !== iconTexture && o.material.map !== ringTexture) o.material.map.dispose();
      o.material.dispose();
    }
  });
  world.clear();
  state.hasModel = false;
  state.cameras.clear();
  state.bounds.makeEmpty();
}

export function viewportSize() {
  return renderer.getSize(new THREE.Vector2());
}

// Canvas pixels (origin top-left, y down) of world points seen by the viewer; null behind it.
export function project(points) {
  view.updateMatrixWorld();
  const size = viewportSize();
  return points.map((p) => {
    const local = p.clone().applyMatrix4(view.matrixWorldInverse);
    if (local.z >= 0) return null; // a three.js camera looks along −z
    const ndc = local.applyMatrix4(view.projectionMatrix);
    return { x: ((ndc.x + 1) / 2) * size.x, y: ((1 - ndc.y) / 2) * size.y };
  });
}

// ---- the render loop ------------------------------------------------------------------------

// What one frame does (set once by static/admin/scene.js: visibility, labels, occlusion, draw).
let renderNow = () => renderer.render(scene, view);
export function onFrame(render) {
  renderNow = render;
}

let frameRequest = null;
const frameWaiters = [];
export function requestRender() {
  if (frameRequest !== null) return;
  frameRequest = requestAnimationFrame(() => {
    frameRequest = null;
    renderNow();
    frameWaiters.splice(0).forEach((resolve) => resolve());
  });
}
export const nextFrame = () => new Promise((resolve) => {
  frameWaiters.push(resolve);
  requestRender();
});
