// The overview wall (issue 15 §1): camera wall, asset state board, alarm summary with the
// ISA-18.2 rates (GET /api/v1/alarms/metrics) as a sparkline, and health. Everything comes
// from /admin/overview.json, read again whenever the event stream reports a change (photo,
// inference, SCADA, alarm, registration), so the wall follows the plant without reloads.
// Ages tick locally between reads (against the server's clock, not the browser's).
// State for tests is on <body>: data-overview = "ready" after each render, and
// data-overview-renders counts them.
(function () {
  "use strict";
  const avreg = window.avreg;
  const root = document.getElementById("overview");
  if (!root) return;

  const THUMB_SIDE = 320;
  const RATE_HOURS = 6;
  const PRIORITIES = ["critical", "high", "medium", "low"];
  const STATES = ["active_unacknowledged", "active_acknowledged", "cleared_unacknowledged"];
  const WATCHED = [
    "photo.created", "state.inferred", "scada.state", "alarm.raised", "alarm.cleared",
    "alarm.changed", "registration.updated",
  ];
  const urls = root.dataset;
  const fill = (pattern, key, value) => pattern.replace(`{${key}}`, value);
  let skew = 0; // server clock − browser clock, ms
  let renders = 0;

  function h(tag, attrs, ...children) {
    const node = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (v === null || v === undefined || v === false) continue;
      if (k === "className") node.className = v;
      else if (k === "text") node.textContent = v;
      else if (k === "dataset") Object.assign(node.dataset, v);
      else node.setAttribute(k, v === true ? "" : v);
    }
    for (const c of children) if (c !== null && c !== undefined) node.append(c);
    return node;
  }
  const badge = (text, kind) => h("span", { className: "badge" + (kind ? " " + kind : ""), text });
  const words = (s) => String(s || "").replace(/_/g, " ");
  const serverNow = () => Date.now() + skew;
  const ageOf = (iso) => (iso ? (serverNow() - new Date(iso).getTime()) / 1000 : null);

  function stateBadge(state) {
    if (!state) return badge("unknown", "");
    const kind = state === "closed" || state === "open" ? "state" : "warn";
    return badge(state, kind);
  }
  function agreementBadge(consistent) {
    if (consistent === true) return badge("agree", "ok");
    if (consistent === false) return badge("MISMATCH", "bad");
    return badge("n/a", "");
  }
  function timeEl(iso, tz) {
    return iso ? avreg.timeText(h("time", { datetime: iso }), iso, tz) : document.createTextNode("—");
  }

  // ---- camera wall ------------------------------------------------------------------
  // The thumbnails of the last render, by URL: an unchanged photo keeps its <img> (no
  // flicker, no new request); photos are immutable, so a new photo is a new URL.
  let thumbs = new Map();
  let nextThumbs = new Map();
  function thumbnail(cam) {
    const src = `/api/v1/photos/${cam.photo.id}?max_side=${THUMB_SIDE}`;
    let img = thumbs.get(src);
    if (!img) {
      img = h("img", {
        src, alt: `latest photo of ${cam.name}`, width: THUMB_SIDE,
        height: Math.round((THUMB_SIDE * cam.photo.height) / Math.max(cam.photo.width, 1)),
      });
      img.addEventListener("error", () => {
        const card = img.closest(".ov-cam");
        img.replaceWith(h("div", { className: "ov-nophoto", text: "the photo could not be read" }));
        if (card) card.classList.add("unusable");
      });
    }
    nextThumbs.set(src, img);
    return img;
  }

  function cameraCard(cam, stale_s) {
    const link = fill(urls.cameraUrl, "camera", cam.id);
    const classes = ["ov-cam"];
    if (cam.stale) classes.push("stale");
    if (cam.unusable) classes.push("unusable");
    const thumb = cam.photo ? thumbnail(cam) : h("div", { className: "ov-nophoto", text: "no photo" });
    const facts = h("div", { className: "ov-cam-facts" });
    const age = h("span", { className: "ov-age", dataset: { captured: cam.photo ? cam.photo.captured_at : "" } });
    if (cam.photo) {
      age.textContent = avreg.age(ageOf(cam.photo.captured_at)) + " old";
      age.title = `captured ${avreg.formatTime(cam.photo.captured_at, cam.timezone)} (${avreg.utcIso(cam.photo.captured_at)})`;
    } else age.textContent = "—";
    facts.append(age);
    const reg = cam.registration;
    facts.append(h("span", {
      className: "ov-dpnp" + (reg && reg.d_pnp > 2 ? " warn" : ""),
      title: reg ? `registration #${reg.id}, f = ${reg.focal_length_scale.toFixed(3)}, ${reg.rejected} rejected keypoint(s)` : "no registration",
      text: reg ? `d_pnp ${reg.d_pnp.toFixed(2)} px` : "not registered",
    }));
    const inferred = cam.inferred;
    facts.append(inferred && inferred.usable ? stateBadge(inferred.state) : badge(inferred ? "unusable" : "no inference", inferred ? "bad" : ""));
    const problems = h("p", { className: "ov-problem" });
    problems.textContent = cam.problems.filter((p) => p !== "not registered" || !cam.photo).join(" · ");
    problems.hidden = !problems.textContent;
    return h("article", { className: classes.join(" "), dataset: { cameraId: cam.id, photoId: cam.photo ? cam.photo.id : "" } },
      h("a", { className: "ov-thumb", href: link, title: `open camera ${cam.name}` }, thumb),
      h("div", { className: "ov-cam-body" },
        h("div", { className: "ov-cam-title" },
          h("a", { href: link, text: cam.name }),
          h("span", { className: "muted", text: ` ${cam.site_name} · ${cam.asset_name}` })),
        facts, problems));
  }

  function renderWall(data) {
    const wall = document.getElementById("ov-wall");
    nextThumbs = new Map();
    wall.replaceChildren(...data.cameras.map((c) => cameraCard(c, data.stale_after_s)));
    thumbs = nextThumbs;
    document.getElementById("ov-wall-empty").hidden = data.cameras.length > 0;
    const stale = data.cameras.filter((c) => c.stale).length;
    const unusable = data.cameras.filter((c) => c.unusable).length;
    document.getElementById("ov-wall-summary").textContent =
      `${data.cameras.length} camera(s) · ${stale} stale · ${unusable} unusable`;
  }

  // ---- asset board ------------------------------------------------------------------
  function assetRow(site, a) {
    const go = h("td", { className: "ov-go" });
    if (a.camera_id) go.append(h("a", { className: "button small", href: fill(urls.cameraUrl, "camera", a.camera_id), text: "Camera", dataset: { go: "camera" } }));
    if (a.scene_camera_id && urls.sceneUrl) {
      go.append(h("a", {
        className: "button small", dataset: { go: "scene" },
        href: fill(urls.sceneUrl, "site", site.id) + "?camera=" + a.scene_camera_id, text: "3D",
      }));
    }
    const alarmCell = h("td", { className: "ov-alarm" });
    if (a.alarm) {
      const al = a.alarm;
      const text = `${words(al.condition)}${a.open_alarms > 1 ? ` (+${a.open_alarms - 1})` : ""}`;
      alarmCell.append(badge(al.priority, "prio " + al.priority), " ");
      if (urls.alarmsUrl) {
        const href = `${urls.alarmsUrl}?state=all&site_id=${site.id}#alarm-${al.id}`;
        alarmCell.append(h("a", { href, text, title: al.message, dataset: { go: "alarm" } }));
        go.append(h("a", { className: "button small", href, text: "Alarm", dataset: { go: "alarm" } }));
      } else alarmCell.append(text);
      alarmCell.append(h("span", { className: "muted", text: ` ${words(al.state.replace("_unacknowledged", " unacked").replace("_acknowledged", " acked"))}` }));
    } else alarmCell.append(h("span", { className: "muted", text: "none" }));
    const tr = h("tr", { dataset: { assetId: a.id }, className: a.consistent === false ? "mismatch" : "" },
      h("td", {}, h("a", { href: fill(urls.assetUrl, "asset", a.id), text: a.name }),
        a.scada_tag ? h("span", { className: "muted", text: ` ${a.scada_tag}` }) : null),
      h("td", { className: "ov-scada" }, stateBadge(a.scada_state),
        a.scada_quality && a.scada_quality !== "good" ? h("span", { className: "muted", text: ` ${a.scada_quality}` }) : null),
      h("td", { className: "ov-inferred" }, stateBadge(a.inferred_state)),
      h("td", { className: "ov-agree" }, agreementBadge(a.consistent)),
      h("td", { className: "ov-change" }, timeEl(a.last_change, site.timezone)),
      alarmCell, go);
    if (a.alarm && a.alarm.state === "active_unacknowledged") tr.classList.add("ov-unacked", a.alarm.priority);
    return tr;
  }

  function renderBoard(data) {
    const board = document.getElementById("ov-board");
    const blocks = [];
    for (const site of data.sites) {
      if (!site.assets.length) continue;
      const table = h("table", { className: "list ov-board-table", dataset: { siteId: site.id } },
        h("thead", {}, h("tr", {}, ...["Asset", "SCADA", "Inferred", "Agreement", "Last change", "Alarm", "Go to"].map((t) => h("th", { text: t })))),
        h("tbody", {}, ...site.assets.map((a) => assetRow(site, a))));
      blocks.push(h("div", { className: "ov-site" },
        h("h3", {}, h("a", { href: fill(urls.siteUrl, "site", site.id), text: site.name }),
          h("span", { className: "muted", text: ` ${site.kind} · ${site.timezone}` })),
        table));
    }
    board.replaceChildren(...blocks);
    document.getElementById("ov-board-empty").hidden = blocks.length > 0;
  }

  // ---- alarms -----------------------------------------------------------------------
  function renderAlarms(data) {
    const tbody = document.querySelector("#ov-alarm-table tbody");
    const by = data.alarms.by_priority;
    tbody.replaceChildren(...PRIORITIES.map((p) => h("tr", { dataset: { priority: p } },
      h("td", {}, badge(p, "prio " + p)),
      ...STATES.map((s) => {
        const n = (by[p] && by[p][s]) || 0;
        const td = h("td", { className: "num" + (n ? " nonzero" : ""), dataset: { state: s }, text: String(n) });
        return td;
      }))));
    document.getElementById("ov-alarm-extra").textContent =
      `${data.alarms.shelved} shelved · ${data.alarms.suppressed} suppressed`;
  }

  function sparkline(svg, values, threshold) {
    const W = 300, H = 60, pad = 4;
    const max = Math.max(threshold || 0, ...values, 1);
    const x = (i) => pad + (values.length > 1 ? (i * (W - 2 * pad)) / (values.length - 1) : 0);
    const y = (v) => H - pad - (v / max) * (H - 2 * pad);
    const ns = "http://www.w3.org/2000/svg";
    const mk = (tag, attrs) => {
      const n = document.createElementNS(ns, tag);
      for (const [k, v] of Object.entries(attrs)) n.setAttribute(k, v);
      return n;
    };
    const nodes = [mk("line", { class: "base", x1: pad, x2: W - pad, y1: H - pad, y2: H - pad })];
    if (threshold) {
      nodes.push(mk("line", { class: "threshold", x1: pad, x2: W - pad, y1: y(threshold), y2: y(threshold) }));
    }
    if (values.length) {
      const pts = values.map((v, i) => `${x(i).toFixed(1)},${y(v).toFixed(1)}`).join(" ");
      nodes.push(mk("polyline", { class: "line", points: pts }));
      values.forEach((v, i) => {
        if (threshold && v > threshold) nodes.push(mk("circle", { class: "flood", cx: x(i), cy: y(v), r: 3 }));
      });
    }
    svg.replaceChildren(...nodes);
    svg.dataset.points = String(values.length);
  }

  async function loadRates() {
    try {
      const m = await avreg.api("GET", `alarms/metrics?hours=${RATE_HOURS}`);
      const series = m.per_10min_per_operator_series || [];
      sparkline(document.getElementById("ov-spark-rate"), series, m.targets.flood_threshold_per_10min);
      document.getElementById("ov-rate-hours").textContent = String(RATE_HOURS);
      document.getElementById("ov-rate-avg").textContent = `${m.per_10min_per_operator_avg.toFixed(2)} (${m.rating})`;
      document.getElementById("ov-rate-peak").textContent = m.per_10min_per_operator_peak.toFixed(1);
      document.getElementById("ov-rate-floods").textContent = `${m.flood_windows} window(s), ${m.flood_time_pct.toFixed(0)} % of the time`;
      document.getElementById("ov-rate-chatter").textContent = `${m.chattering.length} alarm(s)`;
      document.getElementById("ov-rate-stale").textContent = `${m.stale} alarm(s)`;
    } catch (e) {
      document.getElementById("ov-rate-avg").textContent = `unavailable: ${e.message}`;
    }
  }

  // ---- health -----------------------------------------------------------------------
  function setFact(id, text, ok) {
    const dd = document.getElementById(id);
    dd.replaceChildren(badge(ok ? "ok" : "check", ok ? "ok" : "bad"), " ", text);
    dd.dataset.ok = ok ? "true" : "false";
  }
  function renderHealth(data) {
    const hl = data.health;
    setFact("ov-h-database", hl.database, hl.database === "ok");
    setFact("ov-h-storage", hl.storage, hl.storage === "ok");
    const w = hl.worker;
    setFact("ov-h-worker", w.mode === "in-process" ? "jobs run in the web process" : w.alive ? `alive (${w.owners.join(", ")})` : "no worker holds its leases", w.alive);
    const q = hl.queue;
    const oldest = q.oldest_queued_age_s ? `, oldest ${avreg.age(q.oldest_queued_age_s)}` : "";
    setFact("ov-h-queue", `${q.queued} queued, ${q.running} running, ${q.failed} failed${q.pending !== null ? `, ${q.pending} in the broker` : ""}${oldest}`,
      !(q.oldest_queued_age_s > 300));
    const streaming = !document.body.classList.contains("offline");
    const ev = hl.events;
    setFact("ov-h-events", `${streaming ? "connected" : "offline"}; last event #${ev.last_id}${ev.last_age_s !== null ? `, ${avreg.age(ev.last_age_s)} ago` : ""}`, streaming);
    const dd = document.getElementById("ov-h-scada");
    if (!hl.scada_sources.length) dd.replaceChildren(h("span", { className: "muted", text: "no reading yet" }));
    else {
      dd.replaceChildren(...hl.scada_sources.map((s) => h("span", { className: "ov-source" },
        badge(s.age_s > 900 ? "old" : "ok", s.age_s > 900 ? "warn" : "ok"), ` ${s.source} ${avreg.age(s.age_s)} ago `)));
    }
  }

  // ---- reading ----------------------------------------------------------------------
  let inFlight = null;
  let again = false;
  async function load() {
    if (inFlight) {
      again = true;
      return inFlight;
    }
    inFlight = (async () => {
      try {
        const data = await avreg.api("GET", "/admin/overview.json");
        skew = new Date(data.now).getTime() - Date.now();
        renderAlarms(data);
        renderHealth(data);
        renderWall(data);
        renderBoard(data);
        avreg.timeText(document.querySelector("#ov-status time") || document.getElementById("ov-status"), data.now);
        document.getElementById("ov-error").hidden = true;
        renders += 1;
        document.body.dataset.overviewRenders = String(renders);
        document.body.dataset.overview = "ready";
      } catch (e) {
        const p = document.getElementById("ov-error");
        p.textContent = `The overview could not be read: ${e.message}`;
        p.hidden = false;
      }
    })();
    await inFlight;
    inFlight = null;
    if (again) {
      again = false;
      return load();
    }
    return undefined;
  }

  function debounce(fn, ms) {
    let timer = null;
    return () => {
      clearTimeout(timer);
      timer = setTimeout(fn, ms);
    };
  }
  const reload = debounce(load, 250);
  const reloadRates = debounce(loadRates, 1000);

  document.addEventListener("DOMContentLoaded", () => {
    for (const type of WATCHED) document.addEventListener("avreg:" + type, reload);
    for (const type of ["alarm.raised", "alarm.cleared", "alarm.changed"]) document.addEventListener("avreg:" + type, reloadRates);
    const source = avreg.events();
    source.addEventListener("open", reload); // after a reconnect: catch up on what was missed
    load();
    loadRates();
    // Ages tick between events; health and rates are re-read every minute.
    setInterval(() => {
      for (const span of document.querySelectorAll("#ov-wall .ov-age[data-captured]")) {
        if (span.dataset.captured) span.textContent = avreg.age(ageOf(span.dataset.captured)) + " old";
      }
    }, 5000);
    setInterval(() => {
      load();
      loadRates();
    }, 60000);
  });
})();
