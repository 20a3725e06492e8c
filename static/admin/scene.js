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
//
// This entry wires the page's modules, one job each: scene/world.js (renderer, scene, viewer,
// shared state, the site model, the render loop), scene/camera_view.js (cameras, photos,
// "view from this camera", the model's outline, d_av), scene/pins.js (annotation pins, their
// occlusion by the model, marking), scene/labels.js (text sprites and their placement).
import * as THREE from "three";
import {
  controls, load, overview, serverQuality, setModelLook, updateHud, updateVisibility, viewFrom,
  wireCameraView,
} from "./scene/camera_view.js";
import { declutterLabels } from "./scene/labels.js";
import {
  loadPins, marking, OCCLUSION, occlusionMode, pins, rayAt, renderOccluders, setMarkMode, wirePins,
} from "./scene/pins.js";
import {
  avreg, initialCamera, nextFrame, onFrame, pinsGroup, project, renderer, root, scene, state, statusLine,
  vec, view, viewportSize,
} from "./scene/world.js";

let resolveReady, rejectReady;
const ready = new Promise((resolve, reject) => {
  resolveReady = resolve;
  rejectReady = reject;
});
ready.catch(() => {}); // a failed load is reported on the page (status line, toast)

function renderNow() {
  updateVisibility();
  setModelLook(state.mode === "camera" ? "outline" : "solid");
  declutterLabels(scene, view, viewportSize(), root);
  renderOccluders();
  renderer.render(scene, view);
  updateHud();
}
onFrame(renderNow);
wireCameraView();
wirePins();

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