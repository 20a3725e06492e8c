// The site's 360° tours on its tunnel page (issue 16 §2): status, stations, a link to each
// tour's viewer; polled while any is being built.
import { api, badge, el, link, poll, when } from "../inspect_util.js";

const root = document.getElementById("tunnel-root");
const card = document.getElementById("tours-card");
const tbody = document.querySelector("#tours-table tbody");

async function refresh() {
  const page = await api("GET", `sites/${root.dataset.siteId}/tours?limit=200`);
  tbody.replaceChildren(...page.items.map((t) => el(
    "tr", { dataset: { tourId: t.id, status: t.status } },
    el("td", {}, el("a", { href: link(card.dataset.tourPage, t.id), class: "tour-link", text: t.name })),
    el("td", {}, badge(t.status), t.error ? el("div", { class: "error small", text: t.error.split("\n")[0] }) : null),
    el("td", { text: t.n_stations }),
    el("td", { text: when(t.created_at) }),
  )));
  if (!page.items.length) tbody.append(el("tr", {}, el("td", { colspan: "4", class: "muted", text: "No tours yet: POST /api/v1/sites/{id}/tours with rig capture ids." })));
  card.dataset.ready = "true";
  return page.items.some((t) => t.status === "queued" || t.status === "processing") ? 1000 : 10000;
}

poll(refresh, 1000);
