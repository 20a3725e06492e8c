// The jobs page (issue 15 §2): kind, state, progress, duration, error and retry, kept live
// by polling GET /api/v1/jobs (faster while anything is queued or running).
import { api, badge, duration, el, poll, progressCell } from "./inspect_util.js";

const root = document.getElementById("jobs-root");
const canEdit = root.dataset.canEdit === "true";
const tbody = document.querySelector("#jobs-table tbody");
const line = document.getElementById("jobs-status-line");
const statusSel = document.getElementById("jobs-status");
const kindInput = document.getElementById("jobs-kind");
const more = document.getElementById("jobs-more");
let pages = 1;
let next = null;

function query(cursor) {
  const q = new URLSearchParams({ limit: "50" });
  if (statusSel.value) q.set("status", statusSel.value);
  if (kindInput.value.trim()) q.set("kind", kindInput.value.trim());
  if (cursor) q.set("cursor", cursor);
  return `jobs?${q}`;
}

async function retry(job, button) {
  button.disabled = true;
  try {
    await api("POST", `jobs/${job.id}/retry`);
    window.avreg.toast(`job ${job.id} queued again`, "ok");
  } catch (err) {
    window.avreg.toast(err.message);
  }
  poller.kick();
}

function row(job) {
  const retryCell = el("td");
  if (canEdit && job.status === "failed") {
    const b = el("button", { type: "button", class: "retry", text: "Retry" });
    b.addEventListener("click", () => retry(job, b));
    retryCell.append(b);
  }
  return el(
    "tr", { id: `job-${job.id}`, dataset: { jobId: job.id, status: job.status } },
    el("td", { text: job.id }),
    el("td", {}, el("code", { text: job.kind })),
    el("td", {}, badge(job.status)),
    el("td", {}, progressCell(job, job.status)),
    el("td", { class: "duration", text: duration(job) }),
    el("td", { text: `${job.attempts}/${job.max_attempts}` }),
    el("td", { class: "error-cell", text: job.error ? job.error.split("\n")[0] : "" , title: job.error || null }),
    retryCell,
  );
}

async function refresh() {
  let items = [];
  let cursor = null;
  for (let i = 0; i < pages; i++) {
    const page = await api("GET", query(cursor));
    items = items.concat(page.items);
    cursor = page.next_cursor;
    if (!cursor) break;
  }
  next = cursor;
  tbody.replaceChildren(...items.map(row));
  if (!items.length) tbody.append(el("tr", {}, el("td", { colspan: "8", class: "muted", text: "No jobs." })));
  more.hidden = !next;
  const live = items.filter((j) => j.status === "queued" || j.status === "running").length;
  line.textContent = `${items.length} job(s)` + (live ? `, ${live} in progress` : "") + ` · updated ${new Date().toLocaleTimeString()}`;
  root.dataset.ready = "true";
  return true;
}

const poller = poll(async () => {
  try {
    await refresh();
  } catch (err) {
    line.textContent = err.message;
  }
  return true;
}, 1500);
statusSel.addEventListener("change", () => poller.kick());
kindInput.addEventListener("change", () => poller.kick());
more.addEventListener("click", () => { pages += 1; poller.kick(); });
