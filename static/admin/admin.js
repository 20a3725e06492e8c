// The admin UI's shared behaviour: htmx settings, the CSRF header on every API call, one
// event-stream connection per page (re-dispatched as DOM events), the alarm banner.
(function () {
  "use strict";
  const csrf = () => document.querySelector('meta[name="csrf-token"]').content;

  if (window.htmx) {
    // Swap 422 answers (a form re-rendered with its errors); other 4xx/5xx raise a toast.
    htmx.config.responseHandling = [
      { code: "204", swap: false },
      { code: "[23]..", swap: true },
      { code: "422", swap: true, error: false },
      { code: "[45]..", swap: false, error: true },
    ];
    document.addEventListener("htmx:responseError", (e) => {
      avreg.toast(`${e.detail.xhr.status}: ${avreg.problemText(e.detail.xhr.responseText)}`);
    });
  }

  const avreg = (window.avreg = window.avreg || {});

  avreg.toast = function (text, kind) {
    const el = document.getElementById("toast");
    if (!el) return;
    el.textContent = text;
    el.className = kind || "error";
    el.hidden = false;
    clearTimeout(avreg._toastTimer);
    avreg._toastTimer = setTimeout(() => (el.hidden = true), 8000);
  };

  // One time format everywhere (issue 15 §3): "2026-12-17 00:49:31 CET" in the site's zone
  // (`tz`, else the page's <body data-tz>, else UTC); the Jinja filter `localtime` writes the
  // same on the server. avreg.timeText(el, iso, tz) also puts the UTC ISO time in `title`.
  avreg.pageTz = () => (document.body && document.body.dataset.tz) || "UTC";
  const formatters = new Map();
  function formatter(tz) {
    if (!formatters.has(tz)) {
      let f;
      try {
        f = new Intl.DateTimeFormat("en-GB", {
          timeZone: tz, year: "numeric", month: "2-digit", day: "2-digit", hour: "2-digit",
          minute: "2-digit", second: "2-digit", hourCycle: "h23", timeZoneName: "short",
        });
      } catch (_) {
        f = tz === "UTC" ? null : formatter("UTC");
      }
      formatters.set(tz, f);
    }
    return formatters.get(tz);
  }
  avreg.formatTime = function (iso, tz) {
    if (!iso) return "—";
    const d = iso instanceof Date ? iso : new Date(iso);
    if (Number.isNaN(d.getTime())) return String(iso);
    const f = formatter(tz || avreg.pageTz());
    if (!f) return d.toISOString().slice(0, 19).replace("T", " ") + " UTC";
    const p = {};
    for (const part of f.formatToParts(d)) p[part.type] = part.value;
    return `${p.year}-${p.month}-${p.day} ${p.hour}:${p.minute}:${p.second} ${p.timeZoneName}`;
  };
  avreg.utcIso = function (iso) {
    const d = iso instanceof Date ? iso : new Date(iso);
    return Number.isNaN(d.getTime()) ? "" : d.toISOString().replace(".000Z", "Z");
  };
  avreg.timeText = function (el, iso, tz) {
    el.textContent = avreg.formatTime(iso, tz);
    if (iso) el.title = avreg.utcIso(iso);
    else el.removeAttribute("title");
    return el;
  };
  // "42 s", "5 min", "3 h", "2 d": how old a photo or a reading is.
  avreg.age = function (seconds) {
    if (seconds === null || seconds === undefined || !Number.isFinite(seconds)) return "—";
    const s = Math.max(0, seconds);
    if (s < 90) return `${Math.round(s)} s`;
    if (s < 5400) return `${Math.round(s / 60)} min`;
    if (s < 172800) return `${Math.round(s / 3600)} h`;
    return `${Math.round(s / 86400)} d`;
  };

  avreg.problemText = function (body) {
    try {
      const p = JSON.parse(body);
      const fields = (p.errors || []).map((e) => `${e.field}: ${e.message}`).join("; ");
      return fields ? `${p.detail} (${fields})` : p.detail || p.title;
    } catch (_) {
      const doc = new DOMParser().parseFromString(body || "", "text/html");
      const err = doc.querySelector(".error");
      return (err && err.textContent) || "the request failed";
    }
  };

  // fetch() against /api/v1 with the session cookie; unsafe methods carry X-CSRFToken.
  // Resolves to the parsed JSON; rejects with an Error whose .problem is the problem+json.
  avreg.api = async function (method, path, body, options) {
    const headers = { Accept: "application/json" };
    const init = { method, headers, credentials: "same-origin" };
    if (method !== "GET" && method !== "HEAD") headers["X-CSRFToken"] = csrf();
    if (body instanceof FormData) init.body = body;
    else if (body !== undefined) {
      headers["Content-Type"] = "application/json";
      init.body = JSON.stringify(body);
    }
    const url = path.startsWith("/") ? path : "/api/v1/" + path;
    const response = await fetch(url, Object.assign(init, options || {}));
    const text = await response.text();
    if (!response.ok) {
      const error = new Error(avreg.problemText(text));
      error.status = response.status;
      try { error.problem = JSON.parse(text); } catch (_) { error.problem = null; }
      throw error;
    }
    return text ? JSON.parse(text) : null;
  };

  // One EventSource per page; listeners get CustomEvent("avreg:<type>", {detail: data}).
  avreg.EVENT_TYPES = [
    "alarm.raised", "alarm.cleared", "alarm.changed", "photo.created", "state.inferred",
    "scada.state", "annotation.created", "annotation.updated",
    "annotation.commented", "registration.updated", "annotation.deleted",
  ];
  avreg.events = function () {
    if (avreg._source) return avreg._source;
    const source = new EventSource("/api/v1/events/stream", { withCredentials: true });
    for (const type of avreg.EVENT_TYPES) {
      source.addEventListener(type, (message) => {
        let data = null;
        try { data = JSON.parse(message.data); } catch (_) { return; }
        document.dispatchEvent(new CustomEvent("avreg:" + type, { detail: data }));
        document.dispatchEvent(new CustomEvent("avreg:event", { detail: { type, data, id: message.lastEventId } }));
      });
    }
    source.addEventListener("open", () => document.body.classList.remove("offline"));
    source.addEventListener("error", () => document.body.classList.add("offline"));
    avreg._source = source;
    return source;
  };

  // The banner: re-read the count whenever an alarm event arrives.
  avreg.refreshBanner = async function () {
    const banner = document.getElementById("alarm-banner");
    if (!banner) return;
    const answer = await avreg.api("GET", "/admin/alarm-count");
    const n = answer.unacknowledged;
    banner.dataset.count = n;
    banner.querySelector(".count").textContent = n;
    banner.classList.toggle("hot", n > 0);
    document.dispatchEvent(new CustomEvent("avreg:unacknowledged", { detail: { count: n } }));
  };

  document.addEventListener("DOMContentLoaded", () => {
    if (!document.body.dataset.user) return;
    avreg.events();
    for (const type of ["alarm.raised", "alarm.cleared", "alarm.changed"]) {
      document.addEventListener("avreg:" + type, () => avreg.refreshBanner().catch(() => {}));
    }
  });

  // Editable tables (model keypoints): add and remove rows.
  document.addEventListener("click", (e) => {
    const remove = e.target.closest("[data-remove-row]");
    if (remove) {
      remove.closest("tr").remove();
      return;
    }
    if (e.target.id === "mkp-add-row") {
      const row = document.getElementById("mkp-row").content.cloneNode(true);
      document.querySelector("#mkp-table tbody").appendChild(row);
    }
  });
})();
