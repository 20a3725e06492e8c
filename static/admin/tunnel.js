// Tunnel inspection of a site (issue 15 §2): its point clouds with status and live job
// progress (polled while any is queued or processing), links to each cloud's page, upload.
import { api, badge, el, link, num, poll, progressCell, showProblem, when } from "./inspect_util.js";

const root = document.getElementById("tunnel-root");
const siteId = root.dataset.siteId;
const tbody = document.querySelector("#clouds-table tbody");
const status = document.getElementById("tunnel-status");

async function jobOf(cloud) {
  if (!cloud.job_id || cloud.status === "done") return null;
  try { return await api("GET", `jobs/${cloud.job_id}`); } catch (_) { return null; }
}

function row(cloud, job) {
  const fit = cloud.fit;
  return el(
    "tr", { dataset: { cloudId: cloud.id, status: cloud.status } },
    el("td", {}, el("a", { href: link(root.dataset.cloudPage, cloud.id), class: "cloud-link", text: cloud.name })),
    el("td", {}, badge(cloud.status), cloud.error ? el("div", { class: "error small", text: cloud.error.split("\n")[0] }) : null),
    el("td", {}, progressCell(job, cloud.status),
       cloud.job_id ? el("a", { class: "small", href: `${root.dataset.jobsPage}#job-${cloud.job_id}`, text: ` job ${cloud.job_id}` }) : null),
    el("td", { text: cloud.n_points.toLocaleString("en") }),
    el("td", { text: fit ? `${num(fit.radius, 3)} m` : "–" }),
    el("td", { text: fit && fit.rms_mm !== null ? `${num(fit.rms_mm, 1)} mm` : "–" }),
    el("td", { class: "defects", text: cloud.defects ? cloud.defects.length : "–" }),
    el("td", { text: when(cloud.created_at) }),
  );
}

async function refresh() {
  const page = await api("GET", `sites/${siteId}/point-clouds?limit=200`);
  const jobs = await Promise.all(page.items.map(jobOf));
  tbody.replaceChildren(...page.items.map((c, i) => row(c, jobs[i])));
  if (!page.items.length) tbody.append(el("tr", {}, el("td", { colspan: "8", class: "muted", text: "No point clouds yet." })));
  const busy = page.items.filter((c) => c.status === "queued" || c.status === "processing").length;
  status.textContent = `${page.items.length} point cloud(s)` + (busy ? `, ${busy} being processed` : "");
  root.dataset.ready = "true";
  return busy > 0 ? 1000 : 5000; // new uploads by others show up too, more slowly
}

let poller = poll(refresh, 1000);

const form = document.getElementById("cloud-upload");
if (form) {
  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    const errors = document.getElementById("cloud-upload-errors");
    errors.replaceChildren();
    const data = new FormData();
    const file = document.getElementById("cloud-file").files[0];
    if (file) data.append("file", file);
    const name = document.getElementById("cloud-name").value.trim();
    if (name) data.append("name", name);
    data.append("tolerance_mm", document.getElementById("cloud-tolerance").value);
    data.append("axis", document.getElementById("cloud-axis").value);
    const button = document.getElementById("cloud-upload-submit");
    button.disabled = true;
    try {
      const answer = await api("POST", `sites/${siteId}/point-clouds`, data);
      window.avreg.toast(`point cloud ${answer.point_cloud.id} uploaded; job ${answer.job.id} fits it`, "ok");
      form.reset();
    } catch (err) {
      showProblem(errors, err);
    } finally {
      button.disabled = false;
    }
    poller.stop();
    poller = poll(refresh, 1000);
  });
}
