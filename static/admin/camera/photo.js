// The camera page's photo (issue 5 §3): the photo and its history, keypoints placed on it by
// clicking, dragging or the keyboard, the residuals of the registration shown drawn on it, the
// keypoint table, and saving the keypoints.
//
// Coordinates: the photo SVG's viewBox is the image in pixels (0 0 width height), origin at
// the top-left pixel's corner, x right, y down (DESIGN §4), so a pointer position maps to
// image pixels by the SVG's own screen transform, exactly, at any display scale.
import { clear, el, svgEl } from "./dom.js";
import { declutterLabels } from "./labels.js";
import {
  avreg, cam, canEdit, imagePerScreen, layers, round3, showProblem, state, svg, when,
} from "./page.js";

const DRAG_THRESHOLD_PX = 3; // screen px a press must travel to count as a drag
const NICE_FACTORS = [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000];

const samePoints = (a, b) =>
  a.length === b.length &&
  a.every((p, i) => p.name === b[i].name && Math.abs(p.x - b[i].x) < 1e-6 && Math.abs(p.y - b[i].y) < 1e-6);
const modelNames = () => new Set(state.model.map((m) => m.name));
export const dirty = () => !samePoints(state.points, state.saved);

// A pointer event → image pixels, clamped to the image.
function toImage(event) {
  const m = svg.getScreenCTM().inverse();
  const p = new DOMPoint(event.clientX, event.clientY).matrixTransform(m);
  return { x: Math.min(Math.max(p.x, 0), cam.width), y: Math.min(Math.max(p.y, 0), cam.height) };
}

// ---------------------------------------------------------------------------- drawing

export function drawKeypoints() {
  const k = imagePerScreen();
  const known = modelNames();
  const rejected = new Set(state.registration && !stale() ? state.registration.rejected_keypoints : []);
  const showNames = el("show-names").checked;
  clear(layers.keypoints);
  for (const p of state.points) {
    const g = svgEl("g", {
      class: "kp",
      "data-name": p.name,
      "data-x": p.x,
      "data-y": p.y,
      transform: `translate(${p.x} ${p.y})`,
    }, layers.keypoints);
    if (p.name === state.selected) g.classList.add("selected");
    if (!known.has(p.name)) g.classList.add("unknown");
    if (rejected.has(p.name)) g.classList.add("rejected");
    svgEl("circle", { class: "hit", r: 10 * k }, g);
    svgEl("circle", { class: "ring", r: 6 * k, "stroke-width": 2 * k }, g);
    const c = 10 * k;
    svgEl("path", { class: "cross", d: `M${-c} 0 H${-2.5 * k} M${2.5 * k} 0 H${c} M0 ${-c} V${-2.5 * k} M0 ${2.5 * k} V${c}`, "stroke-width": 1.5 * k }, g);
    if (showNames) {
      const t = svgEl("text", { x: 9 * k, y: -9 * k, "font-size": 13 * k, "stroke-width": 3 * k }, g);
      t.textContent = p.name;
    }
    const title = svgEl("title", {}, g);
    title.textContent = p.name;
  }
  if (showNames) declutterLabels(layers.keypoints, k, state.selected, cam);
  clear(layers.pending);
  if (state.pending) {
    svgEl("circle", {
      class: "pending", cx: state.pending.x, cy: state.pending.y, r: 7 * k, "stroke-width": 2 * k,
      "stroke-dasharray": `${3 * k} ${2 * k}`,
    }, layers.pending);
  }
  if (state.cursor && !state.pending) {
    const { x, y } = state.cursor;
    const c = 14 * k;
    svgEl("path", {
      class: "kb-cursor", d: `M${x - c} ${y} H${x - 3 * k} M${x + 3 * k} ${y} H${x + c} M${x} ${y - c} V${y - 3 * k} M${x} ${y + 3 * k} V${y + c}`,
      "stroke-width": 2 * k,
    }, layers.pending);
  }
}

// A magnification that makes the typical residual a visible arrow: a round number (1, 2, 5…).
function magnification(residuals) {
  const norms = residuals.filter((r) => !r.rejected).map((r) => Math.hypot(r.dx, r.dy)).sort((a, b) => a - b);
  if (!norms.length) return 1;
  const median = norms[Math.floor(norms.length / 2)] || norms[norms.length - 1];
  const wanted = (0.04 * Math.max(cam.width, cam.height)) / Math.max(median, 1e-6);
  let best = 1;
  for (const f of NICE_FACTORS) if (f <= wanted) best = f;
  return best;
}

export function drawResiduals() {
  const reg = state.registration;
  clear(layers.residuals);
  const legend = el("residual-legend");
  if (!reg || !el("show-residuals").checked) {
    legend.hidden = true;
    return;
  }
  const k = imagePerScreen();
  const factor = magnification(reg.residuals);
  for (const r of reg.residuals) {
    const g = svgEl("g", { class: "residual" + (r.rejected ? " rejected" : ""), "data-name": r.name }, layers.residuals);
    svgEl("line", {
      x1: r.x, y1: r.y, x2: r.x + factor * r.dx, y2: r.y + factor * r.dy,
      "stroke-width": 2 * k, "marker-end": "url(#residual-arrow)",
    }, g);
    if (r.rejected) {
      svgEl("circle", { class: "rejected-mark", cx: r.x, cy: r.y, r: 14 * k, "stroke-width": 2.5 * k }, g);
    }
  }
  const rejected = reg.rejected_keypoints.length;
  legend.dataset.magnification = String(factor);
  legend.innerHTML = "";
  const arrow = document.createElement("span");
  arrow.className = "swatch residual";
  legend.append(arrow, ` residual vectors (reprojected − observed) drawn ×${factor}`);
  if (rejected) {
    const ring = document.createElement("span");
    ring.className = "swatch rejected";
    legend.append(" · ", ring, ` rejected as outliers: ${reg.rejected_keypoints.join(", ")}`);
  }
  if (stale()) legend.append(" · drawn at the positions of that calibration (keypoints moved since)");
  legend.hidden = false;
}

function drawTable() {
  const tbody = el("keypoints-table").querySelector("tbody");
  const known = modelNames();
  const reg = state.registration && !stale() ? state.registration : null;
  const residual = new Map(reg ? reg.residuals.map((r) => [r.name, r]) : []);
  clear(tbody);
  for (const p of state.points) {
    const tr = document.createElement("tr");
    tr.dataset.name = p.name;
    if (p.name === state.selected) tr.classList.add("selected");
    const r = residual.get(p.name);
    const cells = [p.name, p.x.toFixed(2), p.y.toFixed(2), r ? Math.hypot(r.dx, r.dy).toFixed(2) : "—"];
    for (const text of cells) {
      const td = document.createElement("td");
      td.textContent = text;
      tr.appendChild(td);
    }
    if (!known.has(p.name)) {
      tr.classList.add("unknown");
      tr.cells[0].title = "no model keypoint has this name: it is not used by the calibration";
      tr.cells[0].append(" ", Object.assign(document.createElement("span"), { className: "badge warn", textContent: "not in model" }));
    }
    if (r && r.rejected) {
      tr.classList.add("rejected");
      tr.cells[0].append(" ", Object.assign(document.createElement("span"), { className: "badge bad", textContent: "rejected" }));
    }
    if (canEdit) {
      const td = document.createElement("td");
      const b = Object.assign(document.createElement("button"), { type: "button", className: "link", textContent: "remove" });
      b.dataset.remove = p.name;
      td.appendChild(b);
      tr.appendChild(td);
    }
    tbody.appendChild(tr);
  }
  if (!state.points.length) {
    const tr = document.createElement("tr");
    tr.className = "empty";
    tr.innerHTML = `<td colspan="${canEdit ? 5 : 4}" class="muted">No keypoints yet.</td>`;
    tbody.appendChild(tr);
  }
  const placed = state.points.filter((p) => known.has(p.name)).length;
  el("kp-count").textContent = `${placed} of ${state.model.length} model keypoints placed`;
  const unplaced = unplacedNames();
  el("kp-unplaced").textContent = unplaced.length && state.model.length ? `Not placed yet: ${unplaced.join(", ")}` : "";
  if (canEdit) {
    const isDirty = dirty();
    el("kp-save").disabled = !isDirty;
    el("kp-revert").disabled = !isDirty;
    el("kp-status").textContent = isDirty ? "unsaved changes" : "";
    el("kp-status").classList.toggle("warn", isDirty);
  }
}

export function render() {
  drawResiduals();
  drawKeypoints();
  drawTable();
  el("result-stale").hidden = !(state.registration && stale());
}

// The shown registration's keypoints differ from those on the page.
function stale() {
  const reg = state.registration;
  if (!reg) return false;
  const now = new Map(state.points.map((p) => [p.name, p]));
  return reg.residuals.some((r) => {
    const p = now.get(r.name);
    return !p || Math.abs(p.x - r.x) > 1e-3 || Math.abs(p.y - r.y) > 1e-3;
  }) || state.points.some((p) => modelNames().has(p.name) && !reg.residuals.some((r) => r.name === p.name));
}

function unplacedNames() {
  const placed = new Set(state.points.map((p) => p.name));
  return state.model.map((m) => m.name).filter((n) => !placed.has(n));
}

// ---------------------------------------------------------------------------- editing

function select(name) {
  state.selected = name;
  render();
}

function openPicker(at) {
  state.pending = at;
  const picker = el("kp-picker");
  const names = unplacedNames();
  const choose = el("kp-name");
  clear(choose);
  for (const n of names) choose.appendChild(new Option(n, n));
  el("kp-picker-choose").hidden = names.length === 0;
  el("kp-picker-none").hidden = names.length !== 0;
  if (!state.model.length) el("kp-picker-none").textContent = "The asset has no model keypoints: add them on its page first.";
  el("kp-picker-at").textContent = `x ${at.x.toFixed(1)}, y ${at.y.toFixed(1)} px`;
  // Place the popover beside the point, inside the stage.
  const stage = el("photo-stage").getBoundingClientRect();
  const box = el("photo-bg").getBoundingClientRect();
  const left = box.left - stage.left + (at.x / cam.width) * box.width;
  const top = box.top - stage.top + (at.y / cam.height) * box.height;
  picker.hidden = false;
  const w = picker.offsetWidth;
  const h = picker.offsetHeight;
  picker.style.left = `${Math.max(0, Math.min(left + 14, stage.width - w))}px`;
  picker.style.top = `${Math.max(0, Math.min(top + 14, stage.height - h))}px`;
  drawKeypoints();
  if (names.length) choose.focus();
}

export function closePicker() {
  state.pending = null;
  const picker = el("kp-picker");
  if (picker) {
    // Give the keyboard back to the photo (Delete removes the selected point).
    if (picker.contains(document.activeElement)) svg.focus({ preventScroll: true });
    picker.hidden = true;
  }
  drawKeypoints();
}

function addPending() {
  const name = el("kp-name").value;
  if (!state.pending || !name) return;
  state.points.push({ name, x: round3(state.pending.x), y: round3(state.pending.y) });
  state.selected = name;
  closePicker();
  render();
}

function removePoint(name) {
  state.points = state.points.filter((p) => p.name !== name);
  if (state.selected === name) state.selected = null;
  render();
}

// Editing the keypoints; `marks` is camera/marks.js's {openMarkForm, closeMarkForm}: a click
// in "Mark anomaly" mode opens its form, Escape closes it.
export function installEditing(marks) {
  let press = null; // {id, name, start: {clientX, clientY}, offset: {dx, dy}, dragging}

  svg.addEventListener("pointerdown", (e) => {
    if (e.button !== 0) return;
    if (state.markMode) {
      press = { id: e.pointerId, name: null, start: e, dragging: false, mark: true };
      e.preventDefault();
      return;
    }
    if (e.target.closest("g.mark")) return; // a link to the annotation's page
    const g = e.target.closest("g.kp");
    const at = toImage(e);
    if (g) {
      const p = state.points.find((q) => q.name === g.dataset.name);
      press = { id: e.pointerId, name: p.name, start: e, offset: { dx: p.x - at.x, dy: p.y - at.y }, dragging: false };
      svg.setPointerCapture(e.pointerId);
      if (state.selected !== p.name) select(p.name);
    } else {
      press = { id: e.pointerId, name: null, start: e, dragging: false };
    }
    e.preventDefault();
  });

  svg.addEventListener("pointermove", (e) => {
    if (!press || e.pointerId !== press.id || !press.name) return;
    const moved = Math.hypot(e.clientX - press.start.clientX, e.clientY - press.start.clientY);
    if (!press.dragging && moved < DRAG_THRESHOLD_PX) return;
    press.dragging = true;
    const at = toImage(e);
    const p = state.points.find((q) => q.name === press.name);
    p.x = round3(Math.min(Math.max(at.x + press.offset.dx, 0), cam.width));
    p.y = round3(Math.min(Math.max(at.y + press.offset.dy, 0), cam.height));
    drawKeypoints();
  });

  svg.addEventListener("pointerup", (e) => {
    if (!press || e.pointerId !== press.id) return;
    const done = press;
    press = null;
    if (svg.hasPointerCapture(e.pointerId)) svg.releasePointerCapture(e.pointerId);
    if (done.name) {
      if (done.dragging) render();
      return;
    }
    const moved = Math.hypot(e.clientX - done.start.clientX, e.clientY - done.start.clientY);
    if (moved >= DRAG_THRESHOLD_PX) return;
    if (done.mark) {
      marks.openMarkForm(toImage(e));
      return;
    }
    state.selected = null;
    openPicker(toImage(e));
    render();
  });

  svg.addEventListener("pointercancel", () => {
    press = null;
    render();
  });

  // The keyboard (issue 15 §3), with the photo focused: arrows move the crosshair, or the
  // selected point; Shift ×10, Alt one pixel; Enter or Space places a point at the
  // crosshair (the name picker opens); [ and ] select the previous / next point; Escape
  // lets go of the selection and the crosshair.
  svg.addEventListener("keydown", (e) => {
    if (state.markMode || state.pending) return;
    const arrows = { ArrowLeft: [-1, 0], ArrowRight: [1, 0], ArrowUp: [0, -1], ArrowDown: [0, 1] };
    const step = e.altKey ? 1 : Math.max(cam.width, cam.height) * (e.shiftKey ? 0.05 : 0.005);
    if (arrows[e.key]) {
      e.preventDefault();
      const [dx, dy] = arrows[e.key];
      const clampX = (v) => round3(Math.min(Math.max(v, 0), cam.width));
      const clampY = (v) => round3(Math.min(Math.max(v, 0), cam.height));
      const p = state.selected && state.points.find((q) => q.name === state.selected);
      if (p) {
        p.x = clampX(p.x + dx * step);
        p.y = clampY(p.y + dy * step);
        render();
      } else {
        const c = state.cursor || { x: cam.width / 2, y: cam.height / 2 };
        state.cursor = { x: clampX(c.x + dx * step), y: clampY(c.y + dy * step) };
        svg.dataset.cursor = `${state.cursor.x},${state.cursor.y}`;
        drawKeypoints();
      }
    } else if ((e.key === "Enter" || e.key === " ") && !state.selected) {
      e.preventDefault();
      openPicker(state.cursor || { x: cam.width / 2, y: cam.height / 2 });
    } else if (e.key === "[" || e.key === "]") {
      e.preventDefault();
      if (!state.points.length) return;
      const i = state.points.findIndex((q) => q.name === state.selected);
      const n = state.points.length;
      const next = e.key === "]" ? (i + 1) % n : (i <= 0 ? n - 1 : i - 1);
      select(state.points[next].name);
    } else if (e.key === "Escape") {
      state.cursor = null;
      delete svg.dataset.cursor;
      if (state.selected) select(null);
      else drawKeypoints();
    }
  });

  el("kp-add").addEventListener("click", addPending);
  el("kp-cancel").addEventListener("click", closePicker);
  el("kp-name").addEventListener("keydown", (e) => {
    if (e.key === "Enter") {
      e.preventDefault();
      addPending();
    }
  });
  document.addEventListener("keydown", (e) => {
    if (e.key === "Escape" && state.markPending) {
      marks.closeMarkForm();
      return;
    }
    if (e.key === "Escape" && state.pending) {
      closePicker();
      return;
    }
    const typing = e.target.closest && e.target.closest("input, select, textarea");
    if ((e.key === "Delete" || e.key === "Backspace") && state.selected && !typing) {
      e.preventDefault();
      removePoint(state.selected);
    }
  });

  el("keypoints-table").addEventListener("click", (e) => {
    const remove = e.target.closest("[data-remove]");
    if (remove) {
      removePoint(remove.dataset.remove);
      return;
    }
    const tr = e.target.closest("tr[data-name]");
    if (tr) select(tr.dataset.name);
  });

  el("kp-save").addEventListener("click", () => saveKeypoints().catch(() => {}));
  el("kp-revert").addEventListener("click", () => {
    state.points = state.saved.map((p) => ({ ...p }));
    state.selected = null;
    closePicker();
    render();
  });
  window.addEventListener("beforeunload", (e) => {
    if (dirty()) {
      e.preventDefault();
      e.returnValue = "";
    }
  });
}


// ---------------------------------------------------------------------------- keypoints

export function setKeypoints(items) {
  state.saved = items.map((p) => ({ name: p.name, x: p.x, y: p.y }));
  state.points = state.saved.map((p) => ({ ...p }));
}

export async function saveKeypoints() {
  const body = state.points.map((p) => ({ name: p.name, x: p.x, y: p.y }));
  clear(el("kp-errors"));
  el("kp-save").disabled = true;
  el("kp-status").textContent = "saving…";
  try {
    const answer = await avreg.api("PUT", `cameras/${cam.id}/keypoints`, body);
    setKeypoints(answer.items);
    render();
    el("kp-status").textContent = `saved ${answer.items.length} keypoints`;
    el("kp-status").classList.remove("warn");
    el("kp-status").dataset.saved = String(answer.items.length);
    return answer;
  } catch (error) {
    // Field "3.x" names the fourth keypoint: say which one.
    showProblem(el("kp-errors"), error, (field) => {
      const i = Number(String(field).split(".")[0]);
      return Number.isInteger(i) && body[i] ? `${body[i].name}: ` : "";
    });
    el("kp-status").textContent = "not saved";
    drawTable();
    throw error;
  }
}

// ---------------------------------------------------------------------------- photos

function imageUrl(photo, newest) {
  const side = Math.max(photo.width, photo.height);
  // Browsers show no TIFF, and big photos are heavy: ask for a JPEG thumbnail then.
  const needThumb = photo.content_type === "image/tiff" || side > 2048;
  const q = needThumb ? `?max_side=${Math.min(2048, side - 1)}` : "";
  return newest ? `/api/v1/cameras/${cam.id}/photos/latest${q}` : `/api/v1/photos/${photo.id}${q}`;
}

export function showPhoto(index) {
  const image = el("photo-image");
  const label = el("photo-time");
  const slider = el("photo-slider");
  if (!state.photos.length) {
    state.photoIndex = -1;
    image.setAttribute("visibility", "hidden");
    image.removeAttribute("href");
    delete image.dataset.photoId;
    delete label.dataset.capturedAt;
    label.textContent = `No photo yet: keypoints can still be placed on this ${cam.width}×${cam.height} px canvas.`;
    slider.hidden = true;
    el("photo-latest").hidden = true;
    return;
  }
  state.photoIndex = index;
  const photo = state.photos[index];
  const newest = index === state.photos.length - 1;
  // The latest-photo URL names no photo: when a newer one arrives under the same URL the
  // browser would keep the old picture, so that one is asked for by its id.
  let url = imageUrl(photo, newest);
  if (image.getAttribute("href") === url && image.dataset.photoId !== String(photo.id)) url = imageUrl(photo, false);
  image.setAttribute("href", url);
  image.setAttribute("visibility", "visible");
  image.dataset.photoId = String(photo.id);
  slider.max = String(state.photos.length - 1);
  slider.value = String(index);
  slider.hidden = state.photos.length < 2;
  el("photo-latest").hidden = newest;
  label.dataset.photoId = String(photo.id);
  label.dataset.capturedAt = photo.captured_at;
  label.textContent = `Captured ${when(photo.captured_at)} · ${newest ? "latest" : "older"} · ${index + 1} of ${state.photos.length}`;
}

export async function loadPhotos() {
  const page = await avreg.api("GET", `cameras/${cam.id}/photos?limit=500`);
  const wasNewest = state.photoIndex === state.photos.length - 1;
  const shownId = state.photoIndex >= 0 ? state.photos[state.photoIndex].id : null;
  state.photos = page.items.slice().reverse();
  let index = state.photos.length - 1;
  if (!wasNewest && shownId !== null) {
    const keep = state.photos.findIndex((p) => p.id === shownId);
    if (keep >= 0) index = keep;
  }
  showPhoto(index);
}

// A photo from the operator's disk (a fresh install has no camera server yet): the same
// upload a camera server makes; the page then shows it as the newest.
export async function uploadPhoto(file) {
  const errors = el("photo-upload-errors");
  clear(errors);
  const form = new FormData();
  form.append("file", file);
  el("photo-time").textContent = `Uploading ${file.name}…`;
  try {
    const photo = await avreg.api("POST", `cameras/${cam.id}/photos`, form);
    await loadPhotos();
    const index = state.photos.findIndex((p) => p.id === photo.id);
    if (index >= 0) showPhoto(index);
  } catch (error) {
    showProblem(errors, error, () => `${file.name}: `);
    showPhoto(state.photoIndex >= 0 ? state.photoIndex : 0);
  }
}
