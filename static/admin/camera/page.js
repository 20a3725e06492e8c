// The camera page's elements and shared state, used by static/admin/camera.js and its modules
// (camera/photo.js, camera/calibration.js, camera/marks.js), with the helpers they share.
import { clear, el } from "./dom.js";

export const root = document.getElementById("camera-page");
export const avreg = window.avreg;
export const cam = {
  id: Number(root.dataset.cameraId),
  assetId: Number(root.dataset.assetId),
  width: Number(root.dataset.width),
  height: Number(root.dataset.height),
};
export const canEdit = root.dataset.canEdit === "true";
export const siteId = Number(root.dataset.siteId);
export const annotationUrl = (id) => (root.dataset.annotationUrl ? root.dataset.annotationUrl.replace("999999999", id) : null);

export const svg = el("camera-svg");
// Through the DOM, not a style attribute: the Content-Security-Policy allows no inline style.
svg.style.aspectRatio = `${svg.viewBox.baseVal.width} / ${svg.viewBox.baseVal.height}`;
export const layers = {
  keypoints: el("layer-keypoints"),
  residuals: el("layer-residuals"),
  pending: el("layer-pending"),
  marks: el("layer-marks"),
};

export const state = {
  model: [], // [{name, x, y, z}] of the asset
  points: [], // [{name, x, y}] as edited, image px
  saved: [], // the same, as last read from or written to the server
  selected: null, // name of the selected keypoint
  pending: null, // {x, y}: a click waiting for its name
  cursor: null, // {x, y}: the keyboard's crosshair (arrow keys move it, Enter places a point)
  registration: null, // the registration shown (API shape)
  registrations: [],
  photos: [], // oldest first (the slider runs left = oldest to right = newest)
  photoIndex: -1,
  marks: null, // GET /cameras/{id}/annotations: the site's pins reprojected through this camera
  marksError: null,
  markMode: false,
  markPending: null, // {x, y}: a click waiting for its label
};

// ---------------------------------------------------------------------------- helpers

export const round3 = (v) => Math.round(v * 1000) / 1000;
// The one time format of the UI (static/admin/admin.js), in the page's site zone.
export const when = (iso) => window.avreg.formatTime(iso);

// Screen px per image px, to draw markers at a constant size on screen.
export function imagePerScreen() {
  const box = el("photo-bg").getBoundingClientRect();
  return box.width > 0 ? cam.width / box.width : 1;
}

export function showProblem(container, error, label) {
  clear(container);
  const problems = (error.problem && error.problem.errors) || [];
  const lines = problems.length ? problems.map((p) => [p.field, `${label(p.field)}${p.message}`]) : [["form", error.message]];
  for (const [field, text] of lines) {
    const p = document.createElement("p");
    p.className = "error";
    p.dataset.field = field;
    p.textContent = text;
    container.appendChild(p);
  }
}
