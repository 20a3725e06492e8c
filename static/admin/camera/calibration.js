// The camera page's calibration (issue 5 §3): the calibrate form (POST /cameras/{id}/calibrate,
// saving the keypoints first), the registration shown, the registration history, and the
// d_pnp(f) plot of the registration shown (camera/plot.js).
import { clear, el } from "./dom.js";
import { loadMarks } from "./marks.js";
import { avreg, cam, state, when } from "./page.js";
import { dirty, render, saveKeypoints } from "./photo.js";
import { plot } from "./plot.js";

const DEFAULT_F_MIN = 0.4;
const DEFAULT_F_MAX = 4.0;

function clearFieldErrors() {
  for (const p of el("calibrate-form").querySelectorAll("p.error[data-field]")) {
    p.hidden = true;
    p.textContent = "";
  }
  clear(el("calibrate-errors"));
}

export function formRange() {
  const form = el("calibrate-form");
  if (!form && state.registration) {
    // A viewer has no form: the range of the registration shown.
    const p = state.registration.params;
    return { f_min: p.f_min ?? DEFAULT_F_MIN, f_max: p.f_max ?? DEFAULT_F_MAX };
  }
  const read = (name, fallback) => {
    const text = form ? form.elements[name].value.trim() : "";
    return text === "" ? fallback : Number(text);
  };
  return { f_min: read("f_min", DEFAULT_F_MIN), f_max: read("f_max", DEFAULT_F_MAX) };
}

function showCalibrationErrors(error) {
  const problems = (error.problem && error.problem.errors) || [];
  const general = el("calibrate-errors");
  let placed = false;
  for (const pr of problems) {
    const field = String(pr.field).replace(/^query\./, "");
    const slot = el("calibrate-form").querySelector(`p.error[data-field="${field}"]`);
    if (slot) {
      slot.textContent = pr.message;
      slot.hidden = false;
      placed = true;
    } else {
      const p = document.createElement("p");
      p.className = "error";
      p.dataset.field = field;
      p.textContent = pr.message;
      general.appendChild(p);
      placed = true;
    }
  }
  if (!placed) {
    const p = document.createElement("p");
    p.className = "error";
    p.dataset.field = "form";
    p.textContent = error.status ? `${error.status}: ${error.message}` : error.message;
    general.appendChild(p);
  }
}

export async function calibrate() {
  const form = el("calibrate-form");
  const button = el("calibrate-button");
  clearFieldErrors();
  const body = { method: form.elements.method.value };
  for (const name of ["f_min", "f_max"]) {
    const text = form.elements[name].value.trim();
    if (text !== "") body[name] = Number(text);
  }
  button.disabled = true;
  el("calibrate-status").textContent = "";
  form.dataset.state = "running";
  try {
    if (dirty()) {
      el("calibrate-status").textContent = "saving keypoints…";
      try {
        await saveKeypoints();
      } catch (_) {
        el("calibrate-status").textContent = "the keypoints could not be saved";
        form.dataset.state = "failed";
        return;
      }
    }
    el("calibrate-status").textContent = "calibrating…";
    const reg = await avreg.api("POST", `cameras/${cam.id}/calibrate?frame=unity`, body);
    el("calibrate-status").textContent = `done in ${reg.elapsed_ms.toFixed(1)} ms`;
    showRegistration(reg);
    markRegistered();
    await loadRegistrations();
    loadMarks();
    form.dataset.state = "done";
  } catch (error) {
    el("calibrate-status").textContent = "";
    showCalibrationErrors(error);
    form.dataset.state = "failed";
  } finally {
    button.disabled = false;
  }
}

export function markRegistered() {
  const badge = el("camera-status");
  badge.innerHTML = '<span class="badge ok">registered</span>';
}

export function showRegistration(reg) {
  state.registration = reg;
  const box = el("calibration-result");
  box.hidden = false;
  box.dataset.registrationId = String(reg.id);
  const set = (key, text) => {
    const dd = box.querySelector(`dd[data-key="${key}"]`);
    dd.textContent = text;
    return dd;
  };
  el("result-title").textContent = `#${reg.id} · ${reg.method} · ${when(reg.created_at)}${reg.created_by ? " · " + reg.created_by : ""}${reg.current ? " · current" : ""}`;
  set("focal_length_scale", reg.focal_length_scale.toFixed(4)).dataset.value = String(reg.focal_length_scale);
  set("fx", `${reg.intrinsics.fx.toFixed(1)} px`).dataset.value = String(reg.intrinsics.fx);
  set("d_pnp", `${reg.d_pnp.toFixed(2)} px`).dataset.value = String(reg.d_pnp);
  set("ex_pct", `${reg.ex_pct.toFixed(3)} %`).dataset.value = String(reg.ex_pct);
  set("ey_pct", `${reg.ey_pct.toFixed(3)} %`).dataset.value = String(reg.ey_pct);
  set("n_keypoints", `${reg.n_keypoints} matched, ${reg.n_inliers} kept`).dataset.value = String(reg.n_keypoints);
  const rejected = set("rejected_keypoints", reg.rejected_keypoints.length ? reg.rejected_keypoints.join(", ") : "none");
  rejected.dataset.value = reg.rejected_keypoints.join(",");
  rejected.classList.toggle("error", reg.rejected_keypoints.length > 0);
  set("elapsed_ms", `${reg.elapsed_ms.toFixed(1)} ms`).dataset.value = String(reg.elapsed_ms);
  set("vertical_fov_deg", `${reg.camera.vertical_fov_deg.toFixed(2)}°`);
  for (const tr of el("registrations").querySelectorAll("tr[data-registration-id]")) {
    tr.classList.toggle("selected", Number(tr.dataset.registrationId) === reg.id);
  }
  render();
  const range = { f_min: reg.params.f_min ?? DEFAULT_F_MIN, f_max: reg.params.f_max ?? DEFAULT_F_MAX };
  plot(cam, range, reg).catch(() => {});
}

export async function loadRegistrations() {
  const page = await avreg.api("GET", `cameras/${cam.id}/registrations?limit=100&frame=unity`);
  state.registrations = page.items;
  const tbody = el("registrations").querySelector("tbody");
  clear(tbody);
  for (const r of page.items) {
    const tr = document.createElement("tr");
    tr.dataset.registrationId = String(r.id);
    tr.dataset.method = r.method;
    if (state.registration && state.registration.id === r.id) tr.classList.add("selected");
    const cells = [
      `#${r.id}`,
      when(r.created_at),
      r.created_by || "—",
      r.method,
      r.focal_length_scale.toFixed(4),
      r.intrinsics.fx.toFixed(1),
      r.d_pnp.toFixed(2),
      `${r.ex_pct.toFixed(2)} % / ${r.ey_pct.toFixed(2)} %`,
      `${r.n_inliers}/${r.n_keypoints}${r.rejected_keypoints.length ? " (" + r.rejected_keypoints.join(", ") + " rejected)" : ""}`,
    ];
    for (const text of cells) {
      const td = document.createElement("td");
      td.textContent = text;
      tr.appendChild(td);
    }
    const td = document.createElement("td");
    if (r.current) td.innerHTML = '<span class="badge ok">current</span>';
    tr.appendChild(td);
    tbody.appendChild(tr);
  }
  if (!page.items.length) {
    tbody.innerHTML = '<tr class="empty"><td colspan="10" class="muted">No calibration yet.</td></tr>';
  }
  return page.items;
}
