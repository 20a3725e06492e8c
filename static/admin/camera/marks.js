// The camera page's anomaly marks. Marks are annotations (issue 8): a click in "Mark anomaly"
// mode is the image pixel of the keypoint placement (toImage in camera/photo.js, rounded the
// same way), POSTed to /cameras/{id}/annotations, which casts its ray on the site model /
// cylinder / overlay. Every pin of the site is drawn where THIS camera's current registration
// projects it (GET /cameras/{id}/annotations).
import { clear, el, svgEl } from "./dom.js";
import {
  annotationUrl, avreg, cam, imagePerScreen, layers, root, round3, showProblem, state, svg,
} from "./page.js";
import { closePicker } from "./photo.js";

export async function loadMarks() {
  try {
    state.marks = await avreg.api("GET", `cameras/${cam.id}/annotations?frame=wcs`);
    state.marksError = null;
  } catch (error) {
    state.marks = null;
    state.marksError = error.status === 409 ? "not registered: marks show once the camera is calibrated" : error.message;
  }
  drawMarks();
  return state.marks;
}

export function drawMarks() {
  const layer = layers.marks;
  clear(layer);
  const k = imagePerScreen();
  const status = el("marks-status");
  const show = el("show-marks").checked;
  // Pins the site model hides from this camera (`occluded`) are left out unless asked for;
  // then they are drawn faded with a dashed ring.
  const showHidden = el("show-hidden-marks").checked;
  layer.style.pointerEvents = state.markMode ? "none" : "";
  const seen = state.marks;
  let shown = 0, outside = 0, behind = 0, hidden = 0;
  if (seen && show) {
    const sx = cam.width / seen.width, sy = cam.height / seen.height;
    for (const a of seen.items) {
      if (!a.pixel) {
        behind++;
        continue;
      }
      if (!a.in_image) {
        outside++;
        continue;
      }
      if (a.occluded) {
        hidden++;
        if (!showHidden) continue;
      }
      const x = a.pixel.x * sx, y = a.pixel.y * sy;
      const url = annotationUrl(a.id);
      const parent = url ? svgEl("a", { href: url, class: "mark-link" }, layer) : layer;
      const g = svgEl("g", {
        class: `mark ${a.severity} ${a.status}${a.occluded ? " occluded" : ""}`, transform: `translate(${x} ${y})`,
        "data-annotation-id": a.id, "data-x": x, "data-y": y,
      }, parent);
      svgEl("title", {}, g).textContent = `#${a.id} ${a.label} · ${a.severity} · ${a.status.replace("_", " ")}` +
        (a.occluded ? " · hidden from this camera" : "");
      const ring = svgEl("circle", { class: "ring", r: 8 * k, "stroke-width": 3 * k }, g);
      if (a.occluded) ring.setAttribute("stroke-dasharray", `${4 * k} ${3 * k}`);
      svgEl("circle", { class: "dot", r: 1.8 * k }, g);
      const t = svgEl("text", { x: 10 * k, y: 16 * k, "font-size": 13 * k, "stroke-width": 3 * k }, g);
      t.textContent = a.label;
      if (!a.occluded) shown++;
    }
  }
  if (state.markPending) {
    svgEl("circle", {
      class: "pending", cx: state.markPending.x, cy: state.markPending.y, r: 8 * k, "stroke-width": 2 * k,
      "stroke-dasharray": `${3 * k} ${2 * k}`,
    }, layer);
  }
  if (state.marksError) status.textContent = `Marks: ${state.marksError}`;
  else if (seen) {
    const extra = [
      hidden ? `${hidden} hidden by the site model${showHidden ? ", drawn faded" : ""}` : "",
      outside ? `${outside} outside the photo` : "",
      behind ? `${behind} behind the camera` : "",
    ].filter(Boolean);
    status.textContent = `${shown} mark${shown === 1 ? "" : "s"} on this photo` + (extra.length ? ` (${extra.join(", ")})` : "") +
      (seen.items.length ? " · drawn through this camera's registration" : "");
  } else status.textContent = "";
  status.dataset.shown = String(shown);
  status.dataset.hidden = String(hidden);
}

function setMarkMode(on) {
  state.markMode = on;
  el("mark-mode").checked = on;
  el("photo-stage").classList.toggle("marking", on);
  el("mark-mode-label").classList.toggle("marking", on);
  if (on) closePicker();
  else closeMarkForm();
  drawMarks();
}

export function openMarkForm(at) {
  state.markPending = { x: round3(at.x), y: round3(at.y) };
  const form = el("mark-form");
  clear(el("mark-form-errors"));
  el("mark-form-at").textContent = `x ${state.markPending.x.toFixed(1)}, y ${state.markPending.y.toFixed(1)} px`;
  const stage = el("photo-stage").getBoundingClientRect();
  const box = el("photo-bg").getBoundingClientRect();
  const left = box.left - stage.left + (at.x / cam.width) * box.width;
  const top = box.top - stage.top + (at.y / cam.height) * box.height;
  form.hidden = false;
  const w = form.offsetWidth;
  const h = form.offsetHeight;
  form.style.left = `${Math.max(0, Math.min(left + 14, stage.width - w))}px`;
  form.style.top = `${Math.max(0, Math.min(top + 14, stage.height - h))}px`;
  drawMarks();
  el("mark-label").focus();
}

export function closeMarkForm() {
  state.markPending = null;
  const form = el("mark-form");
  if (form) {
    if (form.contains(document.activeElement)) svg.focus({ preventScroll: true });
    form.hidden = true;
    delete form.dataset.state;
  }
  drawMarks();
}

async function submitMark() {
  const form = el("mark-form");
  const at = state.markPending;
  if (!at) return;
  const errors = el("mark-form-errors");
  clear(errors);
  const body = { x: at.x, y: at.y, label: el("mark-label").value.trim(), severity: el("mark-severity").value };
  const note = el("mark-note").value.trim();
  if (note) body.note = note;
  const photo = state.photoIndex >= 0 ? state.photos[state.photoIndex] : null;
  if (photo) body.photo_id = photo.id;
  if (!body.label) {
    showProblem(errors, { problem: { errors: [{ field: "label", message: "give the anomaly a label" }] } }, () => "");
    return;
  }
  el("mark-save").disabled = true;
  form.dataset.state = "running";
  try {
    const a = await avreg.api("POST", `cameras/${cam.id}/annotations?frame=wcs`, body);
    form.dataset.state = "done";
    el("mark-label").value = "";
    el("mark-note").value = "";
    root.dataset.lastAnnotation = String(a.id);
    closeMarkForm();
    avreg.toast(`Marked #${a.id} “${a.label}” on the ${a.surface} at ${a.distance.toFixed(2)} m`, "info");
    await loadMarks();
  } catch (error) {
    form.dataset.state = "failed";
    const label = (field) => (field === "surface" ? "" : `${field}: `);
    showProblem(errors, error, label);
    // Shown below the photo too, so the reason stays after the form is closed.
    showProblem(el("mark-errors"), error, label);
  } finally {
    el("mark-save").disabled = false;
  }
}

export function installMarking() {
  el("mark-mode").addEventListener("change", (e) => setMarkMode(e.target.checked));
  el("mark-form").addEventListener("submit", (e) => {
    e.preventDefault();
    submitMark();
  });
  el("mark-cancel").addEventListener("click", closeMarkForm);
}
