// The camera page (issue 5 §3): keypoints placed on the photo by clicking, calibration, the
// residuals drawn on the photo, the d_pnp(f) curve of paper 001 Fig. 14, registration and
// photo history. Everything goes through the JSON API (window.avreg.api, admin.js).
//
// This entry wires the page's modules, one job each: camera/photo.js (the photo, keypoint
// placement, residuals, saving keypoints), camera/calibration.js (calibrate, the registrations),
// camera/marks.js (anomaly marks), camera/plot.js (the d_pnp(f) curve), with camera/page.js
// (the page's elements and state), camera/dom.js and camera/labels.js (helpers).
import {
  calibrate, formRange, loadRegistrations, markRegistered, showRegistration,
} from "./camera/calibration.js";
import { el } from "./camera/dom.js";
import { closeMarkForm, drawMarks, installMarking, loadMarks, openMarkForm } from "./camera/marks.js";
import { avreg, cam, canEdit, root, siteId, state, svg } from "./camera/page.js";
import {
  drawKeypoints, drawResiduals, installEditing, loadPhotos, render, setKeypoints, showPhoto, uploadPhoto,
} from "./camera/photo.js";
import { plot } from "./camera/plot.js";

// ---------------------------------------------------------------------------- start

async function start() {
  el("show-names").addEventListener("change", drawKeypoints);
  el("show-residuals").addEventListener("change", drawResiduals);
  el("show-marks").addEventListener("change", drawMarks);
  el("show-hidden-marks").addEventListener("change", drawMarks);
  el("photo-slider").addEventListener("input", (e) => showPhoto(Number(e.target.value)));
  el("photo-latest").addEventListener("click", () => showPhoto(state.photos.length - 1));
  el("plot-button").addEventListener("click", () => plot(cam, formRange(), state.registration).catch(() => {}));
  el("plot-all-keypoints").addEventListener("change", () => plot(cam, formRange(), state.registration).catch(() => {}));
  el("registrations").addEventListener("click", (e) => {
    const tr = e.target.closest("tr[data-registration-id]");
    if (!tr) return;
    const reg = state.registrations.find((r) => r.id === Number(tr.dataset.registrationId));
    if (reg) showRegistration(reg);
  });
  if (canEdit) {
    installEditing({ openMarkForm, closeMarkForm });
    el("calibrate-form").addEventListener("submit", (e) => {
      e.preventDefault();
      calibrate();
    });
    installMarking();
    el("photo-file").addEventListener("change", (e) => {
      const file = e.target.files[0];
      e.target.value = "";
      if (file) uploadPhoto(file);
    });
  }
  new ResizeObserver(() => {
    drawKeypoints();
    drawResiduals();
    drawMarks();
  }).observe(svg);

  const [model, keypoints] = await Promise.all([
    avreg.api("GET", `assets/${cam.assetId}/model-keypoints`),
    avreg.api("GET", `cameras/${cam.id}/keypoints`),
  ]);
  state.model = model.items;
  setKeypoints(keypoints.items);
  render();
  const [registrations] = await Promise.all([loadRegistrations(), loadPhotos()]);
  const current = registrations.find((r) => r.current);
  if (current) showRegistration(current);
  await loadMarks();
  for (const type of ["annotation.created", "annotation.updated", "annotation.deleted"]) {
    document.addEventListener("avreg:" + type, (e) => {
      if (e.detail && e.detail.site_id === siteId) loadMarks();
    });
  }

  document.addEventListener("avreg:photo.created", (e) => {
    if (e.detail && e.detail.camera_id === cam.id) loadPhotos().catch(() => {});
  });
  document.addEventListener("avreg:registration.updated", async (e) => {
    if (!e.detail || e.detail.camera_id !== cam.id) return;
    const shownWasCurrent = !state.registration || state.registration.current;
    const items = await loadRegistrations().catch(() => []);
    const current = items.find((r) => r.current);
    // Someone else calibrated: follow the new current registration unless an older one is open.
    if (current && shownWasCurrent && (!state.registration || state.registration.id !== current.id)) {
      showRegistration(current);
      markRegistered();
    }
    loadMarks();
  });
  root.dataset.ready = "true";
}

start().catch((error) => {
  avreg.toast(`The camera page could not load: ${error.message}`);
  throw error;
});
