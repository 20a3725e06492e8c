// Drift correction pages (issue 15 §2). The list (drift.html): upload a trajectory zip and
// watch each one's job progress. One trajectory (trajectory.html): its summary, the per-frame
// RMSE before/after plot and CDF (paper 002 Figs. 10, 16), and a frame stepper showing the
// photo, the render at the drifted pose, and the edges of photo and render laid over each
// other before and after the correction (the "after" render is the API's render moved to the
// corrected pose through its XYZ map). Edges are a display: Sobel magnitude in the browser.
import { api, badge, el, link, num, poll, progressCell, showProblem, when } from "./inspect_util.js";

// ---- the list -------------------------------------------------------------------------------
const listRoot = document.getElementById("drift-root");
if (listRoot) {
  const tbody = document.querySelector("#trajectories-table tbody");
  const status = document.getElementById("drift-status");
  const refresh = async () => {
    const page = await api("GET", "trajectories?limit=100");
    tbody.replaceChildren(...page.items.map((t) => {
      const s = t.summary || {};
      return el("tr", { dataset: { trajectoryId: t.id, status: t.status } },
        el("td", {}, el("a", { href: link(listRoot.dataset.trajectoryPage, t.id), class: "trajectory-link", text: t.name || `trajectory ${t.id}` })),
        el("td", { text: t.n_frames }),
        el("td", {}, badge(t.status), t.job && t.job.error ? el("div", { class: "error small", text: t.job.error.split("\n")[0] }) : null),
        el("td", {}, progressCell(t.job, t.status)),
        el("td", { text: t.summary ? `${s.localized} / ${t.n_frames}` : "–" }),
        el("td", { text: t.summary ? `${num(s.median_rmse_before_px)} → ${num(s.median_rmse_after_px)}` : "–" }),
        el("td", { text: when(t.created_at) }));
    }));
    if (!page.items.length) tbody.append(el("tr", {}, el("td", { colspan: "7", class: "muted", text: "No trajectories yet." })));
    const busy = page.items.filter((t) => t.status === "queued" || t.status === "running").length;
    status.textContent = `${page.items.length} trajectory(ies)` + (busy ? `, ${busy} in progress` : "");
    listRoot.dataset.ready = "true";
    return busy > 0 ? 1000 : 5000; // new uploads by others show up too, more slowly
  };
  let poller = poll(refresh, 1000);
  const form = document.getElementById("trajectory-upload");
  if (form) {
    form.addEventListener("submit", async (e) => {
      e.preventDefault();
      const errors = document.getElementById("trajectory-upload-errors");
      errors.replaceChildren();
      const data = new FormData();
      const file = document.getElementById("trajectory-file").files[0];
      if (file) data.append("file", file);
      const name = document.getElementById("trajectory-name").value.trim();
      if (name) data.append("name", name);
      try {
        const t = await api("POST", "trajectories", data);
        window.avreg.toast(`trajectory ${t.id} uploaded: ${t.n_frames} frames`, "ok");
        form.reset();
      } catch (err) {
        showProblem(errors, err);
      }
      poller.stop();
      poller = poll(refresh, 1000);
    });
  }
}

// ---- one trajectory -------------------------------------------------------------------------
const root = document.getElementById("trajectory-root");
if (root) {
  const id = root.dataset.trajectoryId;
  const nFrames = Number(root.dataset.nFrames);
  const statusLine = document.getElementById("trajectory-status");
  const progress = document.getElementById("trajectory-progress");
  const slider = document.getElementById("frame-slider");
  const state = { frames: [], index: 0, agreement: {} };
  window.avregTrajectory = state;

  const fact = (dl, k, v) => dl.append(el("dt", { text: k }), el("dd", { text: v }));

  const load = async () => {
    const t = await api("GET", `trajectories/${id}`);
    statusLine.dataset.status = t.status;
    if (t.status !== "done") {
      const job = t.job;
      progress.hidden = t.status === "failed";
      progress.value = job ? job.progress : 0;
      statusLine.textContent = t.status === "failed"
        ? `Failed: ${(job && job.error) || "see the jobs page"}`
        : `${t.status} · ${Math.round((job ? job.progress : 0) * 100)} %${job && job.stage ? " · " + job.stage : ""}`;
      root.dataset.ready = "true";
      return t.status !== "failed";
    }
    progress.hidden = true;
    const s = t.summary || {};
    statusLine.textContent = `done · ${s.localized} of ${t.n_frames} frames localised`;
    const dl = document.getElementById("summary-facts");
    dl.replaceChildren();
    for (const [k, v] of Object.entries(s)) {
      fact(dl, k.replaceAll("_", " "), typeof v === "number" ? (Number.isInteger(v) ? String(v) : num(v, 3)) : JSON.stringify(v));
    }
    document.getElementById("csv-link").href = t.links.csv;
    document.getElementById("rmse-plot").src = t.links.rmse_plot;
    document.getElementById("cdf-plot").src = t.links.cdf_plot;
    state.frames = (await api("GET", `trajectories/${id}/frames`)).items;
    document.getElementById("trajectory-body").hidden = false;
    await show(0);
    return false;
  };

  const image = (url) => new Promise((resolve, reject) => {
    const img = new Image();
    img.onload = () => resolve(img);
    img.onerror = () => reject(new Error(`${url} did not load`));
    img.src = url;
  });

  // Sobel magnitude → a boolean edge map (the strongest ~8 % of gradients); `mask` drops
  // pixels next to empty (black) parts of a reprojected render.
  function edges(img, w, h, maskEmpty) {
    const c = new OffscreenCanvas(w, h);
    const g = c.getContext("2d");
    g.drawImage(img, 0, 0, w, h);
    const d = g.getImageData(0, 0, w, h).data;
    const grey = new Float32Array(w * h);
    const empty = new Uint8Array(w * h);
    for (let i = 0; i < w * h; i++) {
      grey[i] = 0.299 * d[4 * i] + 0.587 * d[4 * i + 1] + 0.114 * d[4 * i + 2];
      empty[i] = maskEmpty && d[4 * i] === 0 && d[4 * i + 1] === 0 && d[4 * i + 2] === 0 ? 1 : 0;
    }
    const mag = new Float32Array(w * h);
    const hist = new Uint32Array(256);
    for (let y = 1; y < h - 1; y++) {
      for (let x = 1; x < w - 1; x++) {
        const i = y * w + x;
        if (maskEmpty && (empty[i] || empty[i - 1] || empty[i + 1] || empty[i - w] || empty[i + w] ||
            empty[i - w - 1] || empty[i - w + 1] || empty[i + w - 1] || empty[i + w + 1])) continue;
        const gx = grey[i - w + 1] + 2 * grey[i + 1] + grey[i + w + 1] - grey[i - w - 1] - 2 * grey[i - 1] - grey[i + w - 1];
        const gy = grey[i + w - 1] + 2 * grey[i + w] + grey[i + w + 1] - grey[i - w - 1] - 2 * grey[i - w] - grey[i - w + 1];
        mag[i] = Math.hypot(gx, gy);
        hist[Math.min(255, Math.floor(mag[i] / 8))]++;
      }
    }
    let total = 0; for (const v of hist) total += v;
    let acc = 0; let bin = 255;
    for (; bin > 0; bin--) { acc += hist[bin]; if (acc > total * 0.08) break; }
    const thr = Math.max(bin * 8, 40);
    const out = new Uint8Array(w * h);
    for (let i = 0; i < w * h; i++) out[i] = mag[i] >= thr ? 1 : 0;
    return { map: out, data: d };
  }

  // Share of render edge pixels with a photo edge within 2 px (a display of alignment).
  function agreement(renderEdges, photoEdges, w, h) {
    let n = 0; let hit = 0;
    for (let y = 2; y < h - 2; y++) {
      for (let x = 2; x < w - 2; x++) {
        if (!renderEdges[y * w + x]) continue;
        n++;
        search: for (let dy = -2; dy <= 2; dy++) {
          for (let dx = -2; dx <= 2; dx++) if (photoEdges[(y + dy) * w + x + dx]) { hit++; break search; }
        }
      }
    }
    return n ? hit / n : null;
  }

  function paint(canvasId, w, h, base, layers) {
    const c = document.getElementById(canvasId);
    c.width = w; c.height = h;
    const g = c.getContext("2d");
    const img = g.createImageData(w, h);
    for (let i = 0; i < w * h; i++) {
      let r = base[4 * i], gg = base[4 * i + 1], b = base[4 * i + 2];
      if (layers.length) { const v = (0.299 * r + 0.587 * gg + 0.114 * b) * 0.45; r = gg = b = v; }
      for (const [map, colour] of layers) if (map[i]) { [r, gg, b] = colour; }
      img.data[4 * i] = r; img.data[4 * i + 1] = gg; img.data[4 * i + 2] = b; img.data[4 * i + 3] = 255;
    }
    g.putImageData(img, 0, 0);
  }

  const PHOTO = [0, 220, 255]; const RENDER = [255, 60, 200]; const BOTH = [255, 255, 255];
  function overlay(photoE, renderE) {
    const both = new Uint8Array(photoE.length);
    for (let i = 0; i < both.length; i++) both[i] = photoE[i] && renderE[i] ? 1 : 0;
    return [[photoE, PHOTO], [renderE, RENDER], [both, BOTH]];
  }

  async function show(index) {
    state.index = Math.max(0, Math.min(nFrames - 1, index));
    slider.value = String(state.index);
    const fr = state.frames[state.index] || {};
    document.getElementById("frame-label").textContent = `frame ${state.index + 1} / ${nFrames}${fr.name ? ` · ${fr.name}` : ""}`;
    const dl = document.getElementById("frame-facts");
    dl.replaceChildren();
    fact(dl, "status", fr.status || "–");
    fact(dl, "RMSE before → after", `${num(fr.rmse_before_px)} → ${num(fr.rmse_after_px)} px`);
    fact(dl, "inliers / matches", `${fr.inliers ?? "–"} / ${fr.matches ?? "–"}`);
    if (fr.rotation_error_deg !== undefined) fact(dl, "rotation error before → after", `${num(fr.rotation_error_before_deg, 3)} → ${num(fr.rotation_error_deg, 3)}°`);
    if (fr.translation_error_m !== undefined) fact(dl, "position error before → after", `${num(fr.translation_error_before_m, 3)} → ${num(fr.translation_error_m, 3)} m`);
    const base = `/api/v1/trajectories/${id}/frames/${state.index}.png`;
    const [photo, render] = await Promise.all([image(`${base}?view=image`), image(`${base}?view=render`)]);
    const w = photo.naturalWidth; const h = photo.naturalHeight;
    const pe = edges(photo, w, h, false);
    const re = edges(render, w, h, false);
    paint("view-photo", w, h, pe.data, []);
    paint("view-render", w, h, re.data, []);
    paint("view-before", w, h, pe.data, overlay(pe.map, re.map));
    const before = agreement(re.map, pe.map, w, h);
    let after = null;
    const caption = document.getElementById("after-caption");
    if (fr.status === "ok") {
      const corrected = await image(`${base}?view=render_corrected`);
      const ce = edges(corrected, w, h, true);
      paint("view-after", w, h, pe.data, overlay(pe.map, ce.map));
      after = agreement(ce.map, pe.map, w, h);
      caption.textContent = `Edges after correction · ${num(after * 100, 0)} % of render edges within 2 px of a photo edge (before: ${num(before * 100, 0)} %)`;
    } else {
      paint("view-after", w, h, pe.data, []);
      caption.textContent = `No correction for this frame (${fr.status || "not localised"})`;
    }
    state.agreement = { index: state.index, before, after };
    root.dataset.frame = String(state.index);
  }

  slider.addEventListener("input", () => show(Number(slider.value)));
  document.getElementById("frame-prev").addEventListener("click", () => show(state.index - 1));
  document.getElementById("frame-next").addEventListener("click", () => show(state.index + 1));
  document.addEventListener("keydown", (e) => {
    if (e.target.closest && e.target.closest("input, textarea, select")) return;
    if (e.key === "ArrowLeft") show(state.index - 1);
    if (e.key === "ArrowRight") show(state.index + 1);
  });
  poll(load, 1000);
}
