// Annotations pages (issue 8 §4): the site's list with filters, live over the event stream,
// exports and BCF import; one annotation's details, its photo with the pin, life cycle,
// comments, attached photos and history. Everything goes through the JSON API (avreg.api).
//
// Pins on photos: on the photo an annotation was marked on, the pin is the marked pixel
// itself; on any other photo it is the pin reprojected through that photo's camera's current
// registration (GET /cameras/{id}/annotations), scaled to the photo's size.

const avreg = window.avreg;
const SVG_NS = "http://www.w3.org/2000/svg";
const el = (id) => document.getElementById(id);
const PAGE_SIZE = 500;

// The one time format of the UI (static/admin/admin.js), in the page's site zone.
const when = (iso) => window.avreg.formatTime(iso);
const fmt = (v, digits = 3) => (v === null || v === undefined || !Number.isFinite(v) ? "—" : v.toFixed(digits));
const xyz = (p, digits = 3) => (p ? `${fmt(p.x, digits)}, ${fmt(p.y, digits)}, ${fmt(p.z, digits)}` : "—");
const statusText = (s) => String(s).replace("_", " ");

function node(tag, attrs, text) {
  const n = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (k === "className") n.className = v;
    else if (k === "dataset") Object.assign(n.dataset, v);
    else n.setAttribute(k, v);
  }
  if (text !== undefined) n.textContent = text;
  return n;
}

function svgEl(tag, attrs, parent) {
  const n = document.createElementNS(SVG_NS, tag);
  for (const [k, v] of Object.entries(attrs || {})) n.setAttribute(k, v);
  if (parent) parent.appendChild(n);
  return n;
}

function badge(kind, value) {
  return node("span", { className: `badge ${kind} ${value}` }, kind === "status" ? statusText(value) : value);
}

// All pages of a listing (the API pages by cursor).
async function allPages(path) {
  const items = [];
  let cursor = null;
  do {
    const sep = path.includes("?") ? "&" : "?";
    const page = await avreg.api("GET", `${path}${sep}limit=${PAGE_SIZE}${cursor ? "&cursor=" + cursor : ""}`);
    items.push(...page.items);
    cursor = page.next_cursor;
  } while (cursor);
  return items;
}

function showErrors(form, container, error) {
  for (const p of form.querySelectorAll("p.error[data-field]")) {
    p.hidden = true;
    p.textContent = "";
  }
  if (container) container.replaceChildren();
  if (!error) return;
  const problems = (error.problem && error.problem.errors) || [];
  let placed = false;
  for (const pr of problems) {
    const field = String(pr.field).replace(/^(json|form|query)\./, "");
    const slot = form.querySelector(`p.error[data-field="${field}"]`);
    if (slot) {
      slot.textContent = pr.message;
      slot.hidden = false;
      placed = true;
    }
  }
  if (!placed && container) {
    container.appendChild(node("p", { className: "error", dataset: { field: problems[0] ? problems[0].field : "form" } },
      error.status ? `${error.status}: ${error.message}` : error.message));
  }
}

// A photo (its meta: id, width, height, content_type) as an SVG in image pixels, with pins
// [{x, y, label, severity, id}] at image pixels of that photo.
function photoWithPins(photo, pins, options = {}) {
  const W = photo.width, H = photo.height;
  const svg = svgEl("svg", {
    viewBox: `0 0 ${W} ${H}`, class: "ann-svg", role: "img", "aria-label": `photo ${photo.id} with the pin`,
  });
  svg.style.aspectRatio = `${W} / ${H}`; // CSSOM: the CSP allows no style attribute
  svg.dataset.photoId = String(photo.id);
  const side = Math.max(W, H);
  const thumb = options.maxSide && side > options.maxSide ? options.maxSide : null;
  const needThumb = photo.content_type === "image/tiff" ? Math.min(2048, side - 1) : thumb;
  svgEl("rect", { x: 0, y: 0, width: W, height: H, class: "photo-bg" }, svg);
  svgEl("image", {
    href: `/api/v1/photos/${photo.id}${needThumb ? "?max_side=" + needThumb : ""}`,
    x: 0, y: 0, width: W, height: H, preserveAspectRatio: "none",
  }, svg);
  const layer = svgEl("g", { class: "pins" }, svg);
  const k = side / 900; // marker size: about constant on a photo ~900 px wide on screen
  for (const p of pins) {
    const g = svgEl("g", {
      class: `pin ${p.severity}`, transform: `translate(${p.x} ${p.y})`,
      "data-annotation-id": p.id, "data-x": p.x, "data-y": p.y,
    }, layer);
    svgEl("circle", { r: 9 * k, class: "ring", "stroke-width": 3 * k }, g);
    svgEl("circle", { r: 2 * k, class: "dot" }, g);
    const t = svgEl("text", { x: 12 * k, y: -12 * k, "font-size": 18 * k, "stroke-width": 4 * k }, g);
    t.textContent = p.label;
  }
  return svg;
}

// ============================================================================ the list page

function listPage(root) {
  const siteId = Number(root.dataset.siteId);
  const detailUrl = (id) => root.dataset.detailUrl.replace("999999999", id);
  const cameraUrl = (id) => (root.dataset.cameraUrl ? root.dataset.cameraUrl.replace("999999999", id) : null);
  const form = el("ann-filters");
  const cameraNames = new Map([...el("filter-camera").options].filter((o) => o.value).map((o) => [Number(o.value), o.textContent]));
  const fields = ["status", "severity", "camera_id", "assignee"];

  function filters() {
    const q = new URLSearchParams();
    for (const name of fields) {
      const v = form.elements[name].value.trim();
      if (v) q.set(name, v);
    }
    return q;
  }

  function updateLinks() {
    const q = filters();
    const frame = el("export-frame").value;
    const withFrame = new URLSearchParams(q);
    withFrame.set("frame", frame);
    const base = `/api/v1/sites/${siteId}/annotations`;
    el("export-bcf").href = `${base}/export.bcf${q.toString() ? "?" + q : ""}`;
    el("export-csv").href = `${base}/export.csv?${withFrame}`;
    el("export-json").href = `${base}/export.json?${withFrame}`;
  }

  let loading = null;
  let again = false;
  async function load() {
    if (loading) {
      again = true;
      return loading;
    }
    loading = (async () => {
      const q = filters();
      q.set("frame", "wcs");
      let items;
      try {
        items = await allPages(`sites/${siteId}/annotations?${q}`);
      } catch (error) {
        el("ann-count").textContent = "";
        el("ann-count").appendChild(node("span", { className: "error" }, error.message));
        return;
      }
      render(items);
    })().finally(() => {
      loading = null;
      if (again) {
        again = false;
        load();
      }
    });
    return loading;
  }

  function render(items) {
    const tbody = el("annotations-table").querySelector("tbody");
    tbody.replaceChildren();
    for (const a of items) {
      const tr = node("tr", { dataset: { annotationId: a.id, status: a.status, severity: a.severity } });
      const link = node("a", { href: detailUrl(a.id) }, a.label);
      const cells = [
        node("td", {}, `#${a.id}`),
        node("td", {}, ""),
        node("td", {}, ""),
        node("td", {}, ""),
        node("td", {}, a.assignee || "—"),
        node("td", {}, ""),
        node("td", {}, a.surface),
        node("td", { className: "num" }, xyz(a.world)),
        node("td", { className: "num" }, String(a.n_comments)),
        node("td", {}, when(a.updated_at)),
      ];
      cells[1].appendChild(link);
      cells[2].appendChild(badge("sev", a.severity));
      cells[3].appendChild(badge("status", a.status));
      if (a.camera_id) {
        const name = cameraNames.get(a.camera_id) || `camera ${a.camera_id}`;
        const url = cameraUrl(a.camera_id);
        cells[5].appendChild(url ? node("a", { href: url }, name) : document.createTextNode(name));
      } else cells[5].textContent = "3D view";
      tr.append(...cells);
      tbody.appendChild(tr);
    }
    if (!items.length) {
      tbody.appendChild(node("tr", { className: "empty" })).appendChild(
        node("td", { colspan: 10, className: "muted" }, filters().toString() ? "No annotation matches the filters." : "No annotations on this site yet."));
    }
    el("ann-count").textContent = `${items.length} annotation${items.length === 1 ? "" : "s"}`;
    el("ann-count").dataset.count = String(items.length);
    root.dataset.loaded = String((Number(root.dataset.loaded) || 0) + 1);
  }

  // Filters from and to the address bar, so a filtered list can be shared.
  const initial = new URLSearchParams(window.location.search);
  for (const name of fields) if (initial.get(name)) form.elements[name].value = initial.get(name);
  if (initial.get("frame")) el("export-frame").value = initial.get("frame");

  function changed() {
    const url = new URL(window.location.href);
    url.search = filters().toString();
    history.replaceState(null, "", url);
    updateLinks();
    load();
  }
  form.addEventListener("change", changed);
  form.addEventListener("submit", (e) => {
    e.preventDefault();
    changed();
  });
  let typing = null;
  el("filter-assignee").addEventListener("input", () => {
    clearTimeout(typing);
    typing = setTimeout(changed, 300);
  });
  el("filter-clear").addEventListener("click", () => {
    for (const name of fields) form.elements[name].value = "";
    changed();
  });
  el("export-frame").addEventListener("change", updateLinks);

  for (const type of ["annotation.created", "annotation.updated", "annotation.commented", "annotation.deleted"]) {
    document.addEventListener("avreg:" + type, (e) => {
      if (e.detail && e.detail.site_id === siteId) load();
    });
  }

  const importForm = el("bcf-import");
  if (importForm) {
    importForm.addEventListener("submit", async (e) => {
      e.preventDefault();
      const file = el("import-file").files[0];
      showErrors(importForm, null, null);
      el("import-result").hidden = true;
      if (!file) {
        const slot = importForm.querySelector('p.error[data-field="file"]');
        slot.textContent = "Choose a BCF file first.";
        slot.hidden = false;
        return;
      }
      const body = new FormData();
      body.append("file", file);
      el("import-button").disabled = true;
      el("import-status").textContent = `importing ${file.name}…`;
      importForm.dataset.state = "running";
      try {
        const report = await avreg.api("POST", `sites/${siteId}/annotations/import`, body);
        showReport(report);
        el("import-status").textContent = `${file.name} imported`;
        importForm.dataset.state = "done";
        load();
      } catch (error) {
        el("import-status").textContent = "";
        const slot = importForm.querySelector('p.error[data-field="file"]');
        slot.textContent = error.message;
        slot.hidden = false;
        importForm.dataset.state = "failed";
      } finally {
        el("import-button").disabled = false;
      }
    });
  }

  function showReport(report) {
    const box = el("import-result");
    box.hidden = false;
    for (const key of ["created", "updated", "unchanged", "skipped"]) {
      const dd = box.querySelector(`dd[data-key="${key}"]`);
      const list = report[key];
      dd.dataset.count = String(list.length);
      dd.replaceChildren();
      if (key === "skipped") dd.textContent = String(list.length);
      else {
        dd.append(`${list.length}`);
        list.forEach((id, i) => {
          dd.append(i ? ", " : " — ");
          dd.append(node("a", { href: detailUrl(id) }, `#${id}`));
        });
      }
    }
    const skipped = el("import-skipped");
    skipped.replaceChildren();
    for (const s of report.skipped) {
      skipped.appendChild(node("li", { className: "muted" }, `skipped ${s.title ? "“" + s.title + "” " : ""}(${s.guid || "?"}): ${s.reason || JSON.stringify(s)}`));
    }
    for (const w of report.warnings || []) {
      skipped.appendChild(node("li", { className: "warn" }, `${w.guid || ""}: ${(w.warnings || []).join("; ")}`));
    }
  }

  updateLinks();
  load().then(() => {
    root.dataset.ready = "true";
  });
}

// ============================================================================ the detail page

function detailPage(root) {
  const id = Number(root.dataset.annotationId);
  const canEdit = root.dataset.canEdit === "true";
  const cameraUrl = (cid) => (root.dataset.cameraUrl ? root.dataset.cameraUrl.replace("999999999", cid) : null);
  const state = { a: null, frame: "wcs", photoMeta: new Map(), editing: false };

  async function meta(photoId) {
    if (!state.photoMeta.has(photoId)) state.photoMeta.set(photoId, avreg.api("GET", `photos/${photoId}/meta`));
    return state.photoMeta.get(photoId);
  }

  // Where the pin shows on a photo: the marked pixel on the photo it was marked on, else its
  // reprojection through the photo's camera's current registration (scaled to the photo).
  async function pinOn(photo, a) {
    if (a.photo_id === photo.id && a.marked) return { x: a.marked.x, y: a.marked.y };
    let seen;
    try {
      seen = await avreg.api("GET", `cameras/${photo.camera_id}/annotations?frame=wcs`);
    } catch (error) {
      return { error: error.status === 409 ? "its camera is not registered" : error.message };
    }
    const item = seen.items.find((s) => s.id === a.id);
    if (!item || !item.pixel) return { error: "behind that camera" };
    const sx = photo.width / seen.width, sy = photo.height / seen.height;
    return { x: item.pixel.x * sx, y: item.pixel.y * sy, inImage: item.in_image };
  }

  async function drawMainPhoto(a) {
    const box = el("ann-photo");
    const caption = el("ann-photo-caption");
    let photo = null;
    if (a.photo_id) photo = await meta(a.photo_id).catch(() => null);
    if (!photo && a.camera_id) {
      // Marked on the camera's view without a photo id: its newest photo, pin reprojected.
      const page = await avreg.api("GET", `cameras/${a.camera_id}/photos?limit=1`).catch(() => ({ items: [] }));
      photo = page.items[0] || null;
    }
    box.replaceChildren();
    if (!photo) {
      el("ann-no-photo").hidden = false;
      caption.textContent = "";
      return;
    }
    el("ann-no-photo").hidden = true;
    const pin = await pinOn(photo, a);
    const pins = pin.error ? [] : [{ x: pin.x, y: pin.y, label: a.label, severity: a.severity, id: a.id }];
    box.appendChild(photoWithPins(photo, pins));
    const cam = photo.camera_id ? ` · camera ${photo.camera_id}` : "";
    caption.textContent = `photo #${photo.id}${cam} · ${when(photo.captured_at)}` +
      (pin.error ? ` · pin not shown: ${pin.error}` : a.photo_id === photo.id && a.marked ? " · the marked pixel" : " · reprojected");
    root.dataset.photoId = String(photo.id);
  }

  async function drawAttached(a) {
    const box = el("ann-photos");
    box.replaceChildren();
    const others = a.photos.filter((p) => p.photo_id !== a.photo_id);
    if (!others.length) {
      box.appendChild(node("p", { className: "muted" }, "No other photo attached yet."));
      return;
    }
    for (const link of others.slice().reverse()) {
      const fig = node("figure", { className: "ann-attached", dataset: { photoId: link.photo_id } });
      box.appendChild(fig);
      const photo = await meta(link.photo_id).catch(() => null);
      if (!photo) {
        fig.appendChild(node("p", { className: "muted" }, `photo #${link.photo_id} is not available`));
        continue;
      }
      const pin = await pinOn(photo, a);
      const pins = pin.error ? [] : [{ x: pin.x, y: pin.y, label: a.label, severity: a.severity, id: a.id }];
      fig.appendChild(photoWithPins(photo, pins, { maxSide: 1024 }));
      fig.appendChild(node("figcaption", { className: "muted" },
        `#${photo.id} · camera ${photo.camera_id} · ${when(photo.captured_at)} · attached by ${link.attached_by || "—"}` +
        (pin.error ? ` · pin not shown: ${pin.error}` : "")));
    }
  }

  function fillDetails(a, posed) {
    const set = (key, text) => {
      const dd = el("ann-metrics").querySelector(`dd[data-key="${key}"]`);
      dd.textContent = text;
      return dd;
    };
    set("world", `${xyz(a.world)} m`).dataset.value = JSON.stringify(a.world);
    set("position", `${xyz(posed.position)} (${posed.axis_mapping})`).dataset.value = JSON.stringify(posed.position);
    const detail = a.surface_detail || {};
    const extra = Object.entries(detail).filter(([k]) => k !== "model_sha256").map(([k, v]) => `${k.replace(/_/g, " ")} ${typeof v === "number" && !Number.isInteger(v) ? fmt(v, 3) : v}`);
    set("surface", `${a.surface}${extra.length ? " · " + extra.join(", ") : ""}`);
    set("distance", a.distance === null ? "—" : `${fmt(a.distance, 3)} m`);
    set("normal", posed.normal ? xyz(posed.normal, 3) : "—");
    const camDd = set("camera", "");
    if (a.camera_id) {
      const url = cameraUrl(a.camera_id);
      camDd.appendChild(url ? node("a", { href: url }, `camera ${a.camera_id}`) : document.createTextNode(`camera ${a.camera_id}`));
    } else camDd.textContent = "placed in the 3D view";
    set("pixel", a.pixel ? `x ${fmt(a.pixel.x, 2)}, y ${fmt(a.pixel.y, 2)} px` : "—");
    const vp = posed.viewpoint;
    set("viewpoint", vp ? xyz(vp.position) : "—");
    set("direction", vp ? xyz(vp.direction, 4) : "—");
    set("up", vp ? xyz(vp.up, 4) : "—");
    set("fov", vp ? `${fmt(vp.vertical_fov_deg, 2)}° vertical · aspect ${fmt(vp.aspect_ratio, 3)}` : "—");
    set("created", `${when(a.created_at)} · ${a.created_by || "—"}`);
    set("updated", `${when(a.updated_at)} · ${a.updated_by || "—"}`);
    set("note", a.note || "—");
    set("guid", a.guid);
    el("ann-title").textContent = a.label;
    el("ann-severity").replaceWith(Object.assign(badge("sev", a.severity), { id: "ann-severity" }));
    el("ann-status").replaceWith(Object.assign(badge("status", a.status), { id: "ann-status" }));
    root.dataset.status = a.status;
  }

  function fillForm(a) {
    const form = el("ann-edit");
    if (!form || state.editing) return;
    el("edit-status").value = a.status;
    el("edit-severity").value = a.severity;
    el("edit-label").value = a.label;
    el("edit-assignee").value = a.assignee || "";
    el("edit-note").value = a.note || "";
  }

  function drawComments(a) {
    const ul = el("comments");
    ul.replaceChildren();
    for (const c of a.comments) {
      const li = node("li", { dataset: { commentId: c.id } });
      li.append(node("span", { className: "muted" }, `${c.author || "—"} · ${when(c.created_at)}`), node("p", {}, c.text));
      ul.appendChild(li);
    }
    if (!a.comments.length) ul.appendChild(node("li", { className: "muted" }, "No comments yet."));
  }

  function describe(field, pair) {
    const [old, now] = pair;
    const show = (v) => (v === null || v === undefined || v === "" ? "—" : field === "status" ? statusText(v) : String(v));
    if (field === "comment_id") return `comment #${now}`;
    if (field === "photo_id") return `photo #${now}`;
    return `${field}: ${show(old)} → ${show(now)}`;
  }

  async function drawHistory() {
    const items = (await avreg.api("GET", `annotations/${id}/history`)).items;
    const tbody = el("history").querySelector("tbody");
    tbody.replaceChildren();
    for (const h of items) {
      const tr = node("tr", { dataset: { action: h.action } });
      const changes = Object.entries(h.changes || {})
        .filter(([, pair]) => !(h.action === "created" && (pair[1] === null || pair[1] === undefined)))
        .map(([f, pair]) => describe(f, pair));
      tr.append(node("td", {}, when(h.at)), node("td", {}, h.by || "—"), node("td", {}, h.action.replace("_", " ")),
        node("td", { className: "changes" }, changes.join("; ")));
      tbody.appendChild(tr);
    }
    el("history").dataset.count = String(items.length);
  }

  async function load() {
    const [a, posed] = await Promise.all([
      avreg.api("GET", `annotations/${id}?frame=wcs`),
      state.frame === "wcs" ? null : avreg.api("GET", `annotations/${id}?frame=${state.frame}`),
    ]);
    a.marked = a.pixel; // the pixel it was marked at (on its own camera's photo)
    state.a = a;
    fillDetails(a, posed || a);
    fillForm(a);
    drawComments(a);
    await Promise.all([drawHistory(), drawMainPhoto(a), drawAttached(a)]);
    root.dataset.loaded = String((Number(root.dataset.loaded) || 0) + 1);
  }

  el("detail-frame").addEventListener("change", async (e) => {
    state.frame = e.target.value;
    const posed = await avreg.api("GET", `annotations/${id}?frame=${state.frame}`);
    fillDetails(state.a, posed);
  });

  if (canEdit) {
    const form = el("ann-edit");
    form.addEventListener("input", () => (state.editing = true));
    form.addEventListener("submit", async (e) => {
      e.preventDefault();
      showErrors(form, el("edit-errors"), null);
      const a = state.a;
      const body = {};
      const status = el("edit-status").value;
      const severity = el("edit-severity").value;
      const label = el("edit-label").value.trim();
      const assignee = el("edit-assignee").value.trim();
      const note = el("edit-note").value;
      if (status !== a.status) body.status = status;
      if (severity !== a.severity) body.severity = severity;
      if (label !== a.label) body.label = label;
      if (assignee !== (a.assignee || "")) body.assignee = assignee || null;
      if (note !== (a.note || "")) body.note = note || null;
      if (!Object.keys(body).length) {
        el("edit-status-line").textContent = "nothing changed";
        return;
      }
      el("edit-save").disabled = true;
      form.dataset.state = "running";
      try {
        await avreg.api("PATCH", `annotations/${id}`, body);
        state.editing = false;
        el("edit-status-line").textContent = "saved";
        form.dataset.state = "done";
        await load();
      } catch (error) {
        showErrors(form, el("edit-errors"), error);
        el("edit-status-line").textContent = "not saved";
        form.dataset.state = "failed";
      } finally {
        el("edit-save").disabled = false;
      }
    });
    el("ann-delete").addEventListener("click", async () => {
      if (!window.confirm(`Delete annotation #${id} with its comments and history?`)) return;
      try {
        await avreg.api("DELETE", `annotations/${id}`);
        window.location.assign(root.dataset.listUrl);
      } catch (error) {
        avreg.toast(error.message);
      }
    });
    const cform = el("comment-form");
    cform.addEventListener("submit", async (e) => {
      e.preventDefault();
      showErrors(cform, null, null);
      const text = el("comment-text").value.trim();
      if (!text) {
        const slot = cform.querySelector('p.error[data-field="text"]');
        slot.textContent = "Write something first.";
        slot.hidden = false;
        return;
      }
      el("comment-button").disabled = true;
      try {
        await avreg.api("POST", `annotations/${id}/comments`, { text });
        el("comment-text").value = "";
        await load();
      } catch (error) {
        showErrors(cform, null, error);
        if (cform.querySelector("p.error:not([hidden])") === null) avreg.toast(error.message);
      } finally {
        el("comment-button").disabled = false;
      }
    });
    const attach = el("attach-latest");
    if (attach) {
      attach.addEventListener("click", async () => {
        const camId = Number(root.dataset.cameraId);
        el("attach-errors").replaceChildren();
        el("attach-status").textContent = "attaching…";
        try {
          const page = await avreg.api("GET", `cameras/${camId}/photos?limit=1`);
          if (!page.items.length) throw new Error("the camera has no photo yet");
          await avreg.api("POST", `annotations/${id}/photos`, { photo_id: page.items[0].id });
          el("attach-status").textContent = `photo #${page.items[0].id} attached`;
          await load();
        } catch (error) {
          el("attach-status").textContent = "";
          el("attach-errors").appendChild(node("p", { className: "error" }, error.message));
        }
      });
    }
  }

  for (const type of ["annotation.updated", "annotation.commented"]) {
    document.addEventListener("avreg:" + type, (e) => {
      if (e.detail && e.detail.annotation_id === id) load().catch(() => {});
    });
  }
  document.addEventListener("avreg:annotation.deleted", (e) => {
    if (e.detail && e.detail.annotation_id === id) {
      root.dataset.deleted = "true";
      avreg.toast("This annotation was deleted.", "info");
    }
  });

  load()
    .then(() => (root.dataset.ready = "true"))
    .catch((error) => {
      root.dataset.ready = "error";
      avreg.toast(`The annotation could not load: ${error.message}`);
    });
}

const listRoot = el("annotations-page");
const detailRoot = el("annotation-page");
if (listRoot) listPage(listRoot);
if (detailRoot) detailPage(detailRoot);

export { photoWithPins };
