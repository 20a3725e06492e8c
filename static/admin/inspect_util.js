// Helpers shared by the issue 15 pages (tunnel.js, cloud.js, drift.js, jobs.js): element
// building without innerHTML, number formats, job progress cells, a poller.
export const api = (...args) => window.avreg.api(...args);

export function el(tag, attrs, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") node.className = v;
    else if (k === "dataset") Object.assign(node.dataset, v);
    else if (k === "text") node.textContent = v;
    else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    else node.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children.flat()) {
    if (c === undefined || c === null) continue;
    node.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return node;
}

export function num(v, digits = 2) {
  return v === null || v === undefined || Number.isNaN(v) ? "–" : Number(v).toFixed(digits);
}

export function when(iso) {
  if (!iso) return "–";
  const d = new Date(iso);
  return d.toISOString().replace("T", " ").slice(0, 19) + " UTC";
}

export function duration(job) {
  if (!job || !job.started_at) return "–";
  const end = job.finished_at ? new Date(job.finished_at) : new Date();
  const s = Math.max(0, (end - new Date(job.started_at)) / 1000);
  if (s < 60) return `${s.toFixed(1)} s`;
  const m = Math.floor(s / 60);
  return m < 60 ? `${m} min ${Math.round(s % 60)} s` : `${Math.floor(m / 60)} h ${m % 60} min`;
}

const BADGE = { done: "ok", failed: "bad", queued: "warn", running: "warn", processing: "warn" };
export function badge(status) {
  return el("span", { class: `badge ${BADGE[status] || ""}`, dataset: { status }, text: status });
}

// A <progress> with its percentage and the job's stage beside it.
export function progressCell(job, status) {
  const fraction = status === "done" ? 1 : job ? job.progress || 0 : 0;
  const pct = `${Math.round(fraction * 100)} %`;
  return el(
    "span", { class: "progress-cell" },
    el("progress", { max: "1", value: String(fraction), "aria-label": pct }),
    el("span", { class: "pct", text: pct }),
    job && job.stage && status !== "done" ? el("span", { class: "muted stage", text: job.stage }) : null,
  );
}

// Call fn every `ms` while it resolves true, or after the number of ms it resolves to;
// stops when it resolves false.
export function poll(fn, ms) {
  let timer = null;
  const tick = async () => {
    let again = true;
    try { again = await fn(); } catch (err) { again = true; console.warn(err); }
    const delay = typeof again === "number" ? again : ms;
    timer = again === false ? null : setTimeout(tick, delay);
  };
  tick();
  return { stop: () => clearTimeout(timer), kick: () => { clearTimeout(timer); tick(); } };
}

export function showProblem(box, err) {
  box.replaceChildren();
  const fields = (err.problem && err.problem.errors) || [];
  box.append(el("p", { class: "error", text: err.message }));
  for (const f of fields) box.append(el("p", { class: "error", dataset: { field: f.field }, text: `${f.field}: ${f.message}` }));
}

// A page link from a template like /admin/point-clouds/999999999.
export function link(template, id) {
  return template.replace("999999999", String(id));
}
