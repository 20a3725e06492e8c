// The control room's pages (issue 5 §5), all through the JSON API:
// - the alarm console: rows kept live from the event stream (updated in place), a horn that
//   (static/admin/horn.js, on every page) repeats while an alarm waits, acknowledge / confirm / shelve / unshelve
//   with a comment, the journal, teleport to the 3D view, the paper's alarm dialog;
// - the SCADA report (SCADA vs inferred state per asset), re-read when either side changes;
// - the event log, newest first, paged back in time, new events by long-poll.
// State for tests and scripts is on <body>: data-console / data-scada / data-events = "ready",
// data-horn = "silent" | "sounding" | "muted" | "blocked" | "unavailable".
(function () {
  "use strict";
  const avreg = window.avreg;

  // ---- helpers ---------------------------------------------------------------------------

  const $ = (sel, root) => (root || document).querySelector(sel);
  const slot = (root, name) => root.querySelector(`[data-slot="${name}"]`);
  const clone = (id) => document.getElementById(id).content.firstElementChild.cloneNode(true);

  function labels() {
    const node = document.getElementById("alarm-labels");
    return node ? JSON.parse(node.textContent) : { sites: {}, assets: {} };
  }

  const fmtTime = (iso) => avreg.formatTime(iso);
  const timeCell = (td, iso) => avreg.timeText(td, iso);

  function badge(text, kind) {
    const span = document.createElement("span");
    span.className = "badge" + (kind ? " " + kind : "");
    span.textContent = text;
    return span;
  }

  function debounce(fn, ms) {
    let timer = null;
    return function () {
      clearTimeout(timer);
      timer = setTimeout(fn, ms);
    };
  }

  // API field names come as `query.since` or `json.minutes`; the page names fields bare.
  const bareField = (field) => String(field || "form").replace(/^(query|json|body)\./, "");

  function clearErrors(root) {
    for (const p of root.querySelectorAll("p.error[data-field]")) {
      p.textContent = "";
      p.hidden = true;
    }
  }

  // Show an API error next to its field (errors[{field, message}]), else on the form's line
  // or, where the form has none, as a toast.
  function showErrors(root, error, prefix) {
    const problems = (error.problem && error.problem.errors) || [];
    let placed = false;
    for (const item of problems) {
      const target = root && root.querySelector(`p.error[data-field="${bareField(item.field)}"]`);
      if (target) {
        target.textContent = item.message;
        target.hidden = false;
        placed = true;
      }
    }
    if (placed) return;
    const text = `${prefix ? prefix + ": " : ""}${error.status ? error.status + " " : ""}${error.message}`;
    const line = root && root.querySelector('p.error[data-field="form"]');
    if (line) {
      line.textContent = text;
      line.hidden = false;
    } else {
      avreg.toast(text);
    }
  }

  function setQuery(params) {
    const url = new URL(window.location.href);
    url.search = "";
    for (const [k, v] of Object.entries(params)) if (v !== "" && v != null) url.searchParams.set(k, v);
    history.replaceState(null, "", url.pathname + url.search);
  }

  // Start once the event stream is connected (or has failed): the stream begins at "now"
  // when it connects, so reading after that misses nothing in between.
  function whenStreamOpen(start) {
    const source = avreg.events();
    let started = false;
    const go = () => {
      if (started) return;
      started = true;
      start();
    };
    if (source.readyState === EventSource.OPEN) go();
    else {
      source.addEventListener("open", go, { once: true });
      source.addEventListener("error", go, { once: true });
    }
  }

  // ---- the alarm console ------------------------------------------------------------------

  const STATE_TESTS = {
    active: (a) => a.active,
    cleared: (a) => !a.active,
    unacknowledged: (a) => !a.acknowledged,
    acknowledged: (a) => a.acknowledged,
    confirmed: (a) => a.confirmed,
    shelved: (a) => isShelved(a),
    suppressed: (a) => a.suppressed,
    open: (a) => a.active || !a.acknowledged,
    normal: (a) => !a.active && a.acknowledged,
    active_unacknowledged: (a) => a.active && !a.acknowledged,
    active_acknowledged: (a) => a.active && a.acknowledged,
    cleared_unacknowledged: (a) => !a.active && !a.acknowledged,
  };
  const PAST = {
    acknowledge: "acknowledged",
    confirm: "confirmed",
    shelve: "shelved",
    unshelve: "unshelved",
  };

  function isShelved(a) {
    return Boolean(a.shelved_until) && Date.parse(a.shelved_until) > Date.now();
  }

  function initConsole(root) {
    const canOperate = root.dataset.canOperate === "true";
    const sceneUrl = root.dataset.sceneUrl;
    const assetUrl = root.dataset.assetUrl;
    const names = labels();
    const form = document.getElementById("alarm-filters");
    const tbody = $("#alarms-table tbody", root);
    const more = $("#alarms-more", root);
    const rows = new Map(); // alarm id → {alarm, tr, detail}
    const asking = new Set(); // asset ids being looked up
    let current = null; // the filters of what is shown
    let nextCursor = null;
    let loading = 0;
    let buffered = new Set(); // alarm ids whose events came while a page was loading
    let generation = 0;
    const focusId = Number((window.location.hash.match(/^#alarm-(\d+)$/) || [])[1] || 0);
    let focused = false;
    let shelfTimer = null;

    // -- filters
    function readFilters() {
      const data = new FormData(form);
      const f = {
        state: data.get("state") || "all",
        priority: data.getAll("priority"),
        site_id: data.get("site_id") || "",
        since: data.get("since") || "",
        until: data.get("until") || "",
      };
      const errors = {};
      for (const key of ["since", "until"]) {
        if (!f[key]) continue;
        const d = new Date(f[key]); // datetime-local: the browser's local time
        if (Number.isNaN(d.getTime())) errors[key] = "not a date and time";
        else f[key + "Iso"] = d.toISOString();
      }
      return { f, errors };
    }

    function apiQuery(f, cursor) {
      const q = new URLSearchParams({ limit: "50" });
      if (f.state !== "all") q.set("state", f.state);
      if (f.priority.length) q.set("priority", f.priority.join(","));
      if (f.site_id) q.set("site_id", f.site_id);
      if (f.sinceIso) q.set("since", f.sinceIso);
      if (f.untilIso) q.set("until", f.untilIso);
      if (cursor) q.set("cursor", cursor);
      return q.toString();
    }

    function matches(a, f) {
      if (!f) return true;
      if (f.state !== "all" && !STATE_TESTS[f.state](a)) return false;
      if (f.priority.length && !f.priority.includes(a.priority)) return false;
      if (f.site_id && String(a.site_id) !== f.site_id) return false;
      if (f.sinceIso) {
        const since = Date.parse(f.sinceIso);
        const raised = Date.parse(a.raised_at);
        const cleared = a.cleared_at ? Date.parse(a.cleared_at) : -Infinity;
        if (!(raised >= since || cleared >= since)) return false;
      }
      if (f.untilIso && Date.parse(a.raised_at) > Date.parse(f.untilIso)) return false;
      return true;
    }

    // -- rendering
    function assetName(a) {
      const known = names.assets[String(a.asset_id)];
      if (known) return known.name;
      lookUpAsset(a.asset_id);
      return `asset ${a.asset_id}`;
    }

    async function lookUpAsset(id) {
      if (asking.has(id)) return;
      asking.add(id);
      try {
        const asset = await avreg.api("GET", `assets/${id}`);
        names.assets[String(id)] = { name: asset.name, site_id: asset.site_id };
        for (const entry of rows.values()) if (entry.alarm.asset_id === id) render(entry);
      } catch (_) {
        // an asset deleted since: the id stays as its label
      }
    }

    function stateBadges(cell, a) {
      cell.replaceChildren(
        a.active ? badge("active", "bad") : badge("cleared", "ok"),
        a.acknowledged ? badge("acknowledged", "ok") : badge("unacknowledged", "warn"),
      );
      if (a.confirmed) cell.append(badge("confirmed", "ok"));
      if (isShelved(a)) {
        const b = badge(`shelved until ${fmtTime(a.shelved_until).slice(11, 16)}`, "shelved");
        b.title = a.shelved_until;
        cell.append(b);
      }
      if (a.suppressed) cell.append(badge("suppressed", "suppressed"));
    }

    function render(entry) {
      const { alarm: a, tr } = entry;
      tr.dataset.alarmId = a.id;
      tr.dataset.state = a.state;
      tr.className = `alarm prio-${a.priority} ${a.active ? "active" : "cleared"}` +
        (a.id === focusId ? " focus" : "") +
        (a.acknowledged ? " acked" : " unacked") + (isShelved(a) ? " shelved" : "") +
        (a.suppressed ? " suppressed" : "");
      const prio = slot(tr, "priority");
      prio.textContent = a.priority;
      prio.className = `badge prio ${a.priority}`;
      const asset = slot(tr, "asset");
      asset.textContent = assetName(a);
      asset.href = assetUrl.replace("{asset}", a.asset_id);
      slot(tr, "site").textContent = names.sites[String(a.site_id)] || `site ${a.site_id}`;
      slot(tr, "condition").textContent = a.condition.replace(/_/g, " ");
      slot(tr, "message").textContent = a.message;
      stateBadges(slot(tr, "states"), a);
      timeCell(slot(tr, "raised"), a.raised_at);
      timeCell(slot(tr, "cleared"), a.cleared_at);
      const quick = tr.querySelector('[data-action="quick-ack"]');
      if (quick) quick.hidden = a.acknowledged;
      if (entry.detail) renderActions(entry);
    }

    function renderActions(entry) {
      const actions = entry.detail.querySelector("form.alarm-actions");
      if (!actions) return;
      const a = entry.alarm;
      const shelved = isShelved(a);
      const show = {
        acknowledge: !a.acknowledged,
        confirm: a.acknowledged && !a.confirmed,
        shelve: a.active && !shelved,
        unshelve: shelved,
      };
      for (const [action, visible] of Object.entries(show)) {
        actions.querySelector(`[data-action="${action}"]`).hidden = !visible;
      }
      actions.querySelector(".minutes").hidden = !show.shelve;
    }

    function renderJournal(entry, journal) {
      if (!entry.detail) return;
      const body = entry.detail.querySelector("table.journal tbody");
      body.replaceChildren();
      for (const e of journal) {
        const tr = document.createElement("tr");
        tr.dataset.action = e.action;
        const cells = [fmtTime(e.at), e.action, e.user, e.comment || ""];
        cells.forEach((text, i) => {
          const td = document.createElement("td");
          td.textContent = text;
          if (i === 0) td.title = e.at;
          if (i === 3 && !e.comment) td.className = "muted";
          tr.append(td);
        });
        body.append(tr);
      }
    }

    async function loadJournal(entry) {
      try {
        const alarm = await avreg.api("GET", `alarms/${entry.alarm.id}`);
        entry.alarm = alarm;
        render(entry);
        renderJournal(entry, alarm.journal);
      } catch (e) {
        showErrors(entry.detail, e, "journal");
      }
    }

    function placeRow(entry) {
      // Newest (highest id) first; a detail row stays under its alarm.
      let before = null;
      for (const other of tbody.querySelectorAll("tr.alarm")) {
        if (Number(other.dataset.alarmId) < entry.alarm.id) {
          before = other;
          break;
        }
      }
      tbody.insertBefore(entry.tr, before);
    }

    function upsert(alarm) {
      let entry = rows.get(alarm.id);
      if (!entry) {
        if (!matches(alarm, current)) return;
        entry = { alarm, tr: clone("alarm-row"), detail: null };
        rows.set(alarm.id, entry);
        render(entry);
        placeRow(entry);
      } else {
        // Events carry the alarm without its journal; keep the last one read.
        entry.alarm = Object.assign({}, alarm, { journal: entry.alarm.journal });
        if (!matches(entry.alarm, current) && !entry.detail) {
          remove(entry);
          return;
        }
        render(entry);
      }
      afterChange();
    }

    function remove(entry) {
      entry.tr.remove();
      if (entry.detail) entry.detail.remove();
      rows.delete(entry.alarm.id);
      afterChange();
    }

    function afterChange() {
      const n = rows.size;
      $("#alarms-empty", root).hidden = n > 0 || loading > 0;
      $("#alarms-shown").textContent = `${n} alarm${n === 1 ? "" : "s"} shown`;
      scheduleShelfExpiry();
    }

    // Shelving runs out without an event unless a tick process announces it: re-read then.
    function scheduleShelfExpiry() {
      clearTimeout(shelfTimer);
      const now = Date.now();
      let soonest = Infinity;
      for (const { alarm } of rows.values()) {
        const t = alarm.shelved_until ? Date.parse(alarm.shelved_until) : Infinity;
        if (t > now && t < soonest) soonest = t;
      }
      if (soonest === Infinity) return;
      shelfTimer = setTimeout(() => {
        for (const entry of rows.values()) render(entry);
        avreg.refreshBanner().catch(() => {});
        scheduleShelfExpiry();
      }, Math.min(soonest - now + 250, 2 ** 31 - 1));
    }

    function toggle(entry) {
      const button = entry.tr.querySelector('[data-action="toggle"]');
      if (entry.detail) {
        entry.detail.remove();
        entry.detail = null;
        button.setAttribute("aria-expanded", "false");
        button.textContent = "Journal ▸";
        if (!matches(entry.alarm, current)) remove(entry);
        return;
      }
      entry.detail = clone("alarm-detail");
      entry.detail.dataset.alarmId = entry.alarm.id;
      entry.tr.after(entry.detail);
      button.setAttribute("aria-expanded", "true");
      button.textContent = "Journal ▾";
      renderActions(entry);
      loadJournal(entry);
    }

    // -- loading
    async function load(append) {
      const { f, errors } = readFilters();
      clearErrors(form);
      for (const [field, message] of Object.entries(errors)) {
        const p = form.querySelector(`p.error[data-field="${field}"]`);
        p.textContent = message;
        p.hidden = false;
      }
      if (Object.keys(errors).length) return;
      const mine = append ? generation : ++generation;
      loading += 1;
      // assistive technology (and tests) know the table is being replaced until it is
      tbody.closest("table").setAttribute("aria-busy", "true");
      $("#alarms-error", root).hidden = true;
      try {
        const page = await avreg.api("GET", "alarms?" + apiQuery(f, append ? nextCursor : null));
        if (mine !== generation) return;
        if (!append) {
          current = f;
          for (const entry of rows.values()) {
            entry.tr.remove();
            if (entry.detail) entry.detail.remove();
          }
          rows.clear();
        }
        for (const alarm of page.items) {
          if (rows.has(alarm.id)) continue;
          const entry = { alarm, tr: clone("alarm-row"), detail: null };
          rows.set(alarm.id, entry);
          render(entry);
          tbody.append(entry.tr);
        }
        nextCursor = page.next_cursor;
        more.hidden = !nextCursor;
        // Arrived from the overview's link (#alarm-<id>): that alarm, opened, in view.
        if (focusId && !focused && rows.has(focusId)) {
          focused = true;
          const entry = rows.get(focusId);
          if (!entry.detail) toggle(entry);
          entry.tr.scrollIntoView({ block: "center" });
        }
      } catch (e) {
        if (mine !== generation) return;
        if (e.problem && e.problem.errors) showErrors(form, e);
        else {
          const p = $("#alarms-error", root);
          p.textContent = `The alarms could not be read: ${e.message}`;
          p.hidden = false;
        }
      } finally {
        loading -= 1;
        if (loading === 0) tbody.closest("table").setAttribute("aria-busy", "false");
        afterChange();
      }
      // Alarms that changed while the page was on its way: read them again, fresh.
      if (loading === 0 && buffered.size) {
        const ids = [...buffered];
        buffered = new Set();
        await Promise.all(ids.map(async (id) => {
          try {
            upsert(await avreg.api("GET", `alarms/${id}`));
          } catch (_) {
            // gone: nothing to show
          }
        }));
      }
    }

    function filtersChanged() {
      const { f } = readFilters();
      setQuery({
        state: f.state === "open" ? "" : f.state,
        priority: f.priority.join(","),
        site_id: f.site_id,
        since: f.since,
        until: f.until,
      });
      load(false);
    }

    // -- actions
    async function act(entry, action, actionsForm) {
      const body = {};
      const comment = actionsForm ? actionsForm.elements.comment.value.trim() : "";
      if (comment) body.comment = comment;
      if (action === "shelve") {
        const text = actionsForm.elements.minutes.value.trim();
        body.minutes = text === "" ? null : Number(text);
      }
      if (actionsForm) clearErrors(actionsForm);
      const buttons = (actionsForm || entry.tr).querySelectorAll("button");
      buttons.forEach((b) => (b.disabled = true));
      try {
        const alarm = await avreg.api("POST", `alarms/${entry.alarm.id}/${action}`, body);
        entry.alarm = alarm;
        if (rows.get(alarm.id) === entry) render(entry);
        renderJournal(entry, alarm.journal);
        if (actionsForm) actionsForm.elements.comment.value = "";
        avreg.toast(`Alarm ${alarm.id} ${PAST[action]}.`, "ok");
        avreg.refreshBanner().catch(() => {});
        dismissDialog(alarm.id, action === "acknowledge");
      } catch (e) {
        showErrors(actionsForm, e, `${action} alarm ${entry.alarm.id}`);
      } finally {
        buttons.forEach((b) => (b.disabled = false));
      }
    }

    async function teleport(alarm) {
      try {
        const tp = await avreg.api("GET", `alarms/${alarm.id}/teleport?frame=gltf`);
        const url = sceneUrl.replace("{site}", alarm.site_id) + "?camera=" + tp.camera_id;
        document.body.dataset.teleport = url;
        window.location.assign(url);
      } catch (e) {
        avreg.toast(`Teleport to alarm ${alarm.id}: ${e.message}`);
      }
    }

    // -- the alarm dialog of paper 001 §5.3: Acknowledge (its OK), Dismiss, Teleport
    const dialogs = document.getElementById("alarm-dialogs");
    const MAX_DIALOGS = 2; // shown at once; the rest are counted in one line
    const MAX_KEPT = 50;

    function showDialog(alarm) {
      if (alarm.acknowledged || alarm.suppressed || isShelved(alarm)) return;
      if (dialogs.querySelector(`[data-alarm-id="${alarm.id}"]`)) return;
      const box = clone("alarm-dialog");
      box.dataset.alarmId = alarm.id;
      box._alarm = alarm;
      const prio = slot(box, "priority");
      prio.textContent = alarm.priority;
      prio.className = `badge prio ${alarm.priority}`;
      slot(box, "asset").textContent = assetName(alarm);
      slot(box, "condition").textContent = alarm.condition.replace(/_/g, " ");
      slot(box, "message").textContent = alarm.message;
      dialogs.prepend(box);
      const all = [...dialogs.querySelectorAll(".alarm-dialog")];
      all.slice(MAX_KEPT).forEach((d) => d.remove()); // the console lists them all anyway
      groupDialogs();
    }

    function dismissDialog(id, always) {
      const box = dialogs.querySelector(`[data-alarm-id="${id}"]`);
      if (box && always) box.remove();
      groupDialogs();
    }

    // Toasts are grouped (issue 15 §3): the newest MAX_DIALOGS shown, the others counted by
    // priority in one line; the console leaves room for them so the table stays visible.
    function groupDialogs() {
      const all = [...dialogs.querySelectorAll(".alarm-dialog")];
      all.forEach((d, i) => (d.hidden = i >= MAX_DIALOGS));
      const rest = all.slice(MAX_DIALOGS);
      let line = dialogs.querySelector(".alarm-dialog-more");
      if (!rest.length) {
        if (line) line.remove();
      } else {
        if (!line) {
          line = document.createElement("div");
          line.className = "alarm-dialog-more card";
          const text = document.createElement("span");
          const all = document.createElement("button");
          all.type = "button";
          all.dataset.action = "dialog-dismiss-all";
          all.textContent = "Dismiss all";
          line.append(text, " ", all);
          dialogs.append(line);
        }
        const counts = {};
        for (const d of rest) counts[d._alarm.priority] = (counts[d._alarm.priority] || 0) + 1;
        const by = ["critical", "high", "medium", "low"].filter((p) => counts[p]).map((p) => `${counts[p]} ${p}`);
        line.firstChild.textContent = `+${rest.length} more alarm${rest.length === 1 ? "" : "s"} waiting (${by.join(", ")}) — in the table`;
      }
      root.classList.toggle("with-dialogs", all.length > 0);
    }

    dialogs.addEventListener("click", (e) => {
      const button = e.target.closest("button[data-action]");
      if (!button) return;
      if (button.dataset.action === "dialog-dismiss-all") {
        dialogs.replaceChildren();
        groupDialogs();
        return;
      }
      const box = button.closest(".alarm-dialog");
      const alarm = box._alarm;
      if (button.dataset.action === "dialog-dismiss") {
        box.remove();
        groupDialogs();
      }
      else if (button.dataset.action === "dialog-teleport") teleport(alarm);
      else if (button.dataset.action === "dialog-ack") {
        const entry = rows.get(alarm.id) || { alarm, tr: box, detail: null };
        act(entry, "acknowledge", null);
      }
    });

    // -- wiring
    tbody.addEventListener("click", (e) => {
      const button = e.target.closest("button[data-action]");
      if (!button) return;
      const tr = button.closest("tr");
      const entry = rows.get(Number(tr.dataset.alarmId));
      if (!entry) return;
      const action = button.dataset.action;
      if (action === "toggle") toggle(entry);
      else if (action === "teleport") teleport(entry.alarm);
      else if (action === "quick-ack") act(entry, "acknowledge", null);
      else if (canOperate && PAST[action]) act(entry, action, button.closest("form"));
    });
    form.addEventListener("change", filtersChanged);
    form.addEventListener("submit", (e) => {
      e.preventDefault();
      filtersChanged();
    });
    $("#alarm-filters-reset").addEventListener("click", () => {
      form.elements.state.value = "open";
      for (const box of form.querySelectorAll('input[name="priority"]')) box.checked = false;
      form.elements.site_id.value = "";
      form.elements.since.value = "";
      form.elements.until.value = "";
      filtersChanged();
    });
    more.addEventListener("click", () => load(true));

    const settleBanner = debounce(() => avreg.refreshBanner().catch(() => {}), 600);
    for (const type of ["alarm.raised", "alarm.changed", "alarm.cleared"]) {
      document.addEventListener("avreg:" + type, (e) => {
        const alarm = e.detail;
        if (type === "alarm.raised") showDialog(alarm);
        else if (alarm.acknowledged) dismissDialog(alarm.id, true);
        if (loading > 0) buffered.add(alarm.id);
        else upsert(alarm);
        const entry = rows.get(alarm.id);
        if (entry && entry.detail) loadJournal(entry);
        // The banner re-reads on every alarm event (admin.js); one more read once they
        // stop settles answers that crossed on the way.
        settleBanner();
      });
    }

    whenStreamOpen(async () => {
      await load(false);
      avreg.refreshBanner().catch(() => {});
      document.body.dataset.console = "ready";
    });
  }

  // ---- the SCADA report -------------------------------------------------------------------

  function whyUnknown(item) {
    if (!item.scada_state) return "no SCADA reading";
    if (!item.inferred_state) return "no usable photo";
    if (item.scada_quality === "bad" || item.scada_state === "bad") return "SCADA quality is bad";
    if (item.scada_state === "intermediate") return "SCADA reports the switch travelling";
    return "not comparable";
  }

  const STATE_KIND = { open: "warn", closed: "ok", intermediate: "warn", bad: "bad" };

  function initScada(root) {
    const names = labels();
    const assetUrl = root.dataset.assetUrl;
    const form = document.getElementById("scada-filters");
    const tbody = $("#scada-table tbody", root);
    let generation = 0;
    let loads = 0;

    function cell(tr, content, cls) {
      const td = document.createElement("td");
      if (content instanceof Node) td.append(content);
      else td.textContent = content == null || content === "" ? "—" : String(content);
      if (cls) td.className = cls;
      tr.append(td);
      return td;
    }

    function row(item) {
      const tr = document.createElement("tr");
      tr.dataset.assetId = item.asset_id;
      tr.dataset.consistent = String(item.consistent);
      tr.className = item.consistent === false ? "mismatch" : item.consistent ? "consistent" : "unknown";
      cell(tr, names.sites[String(item.site_id)] || `site ${item.site_id}`);
      const link = document.createElement("a");
      link.href = assetUrl.replace("{asset}", item.asset_id);
      link.textContent = item.asset_name;
      cell(tr, link);
      cell(tr, item.scada_tag);
      cell(tr, item.scada_state ? badge(item.scada_state, STATE_KIND[item.scada_state]) : null, "scada-state");
      cell(tr, item.scada_quality);
      timeCell(cell(tr, ""), item.scada_source_time || item.scada_received_at);
      cell(tr, item.inferred_state ? badge(item.inferred_state, STATE_KIND[item.inferred_state]) : null, "inferred-state");
      cell(tr, item.angle_deg == null ? null : `${item.angle_deg.toFixed(1)}°`);
      cell(tr, item.confidence == null ? null : `${Math.round(item.confidence * 100)} %`);
      if (item.photo_id) {
        const a = document.createElement("a");
        a.href = `/api/v1/photos/${item.photo_id}`;
        a.target = "_blank";
        a.rel = "noopener";
        a.title = `photo ${item.photo_id}, captured ${fmtTime(item.captured_at)}`;
        const img = document.createElement("img");
        img.className = "thumb";
        img.loading = "lazy";
        img.alt = `photo ${item.photo_id}`;
        img.addEventListener("error", () => img.replaceWith(`photo ${item.photo_id}`), { once: true });
        img.src = `/api/v1/photos/${item.photo_id}?max_side=96`;
        a.append(img);
        cell(tr, a, "photo");
      } else cell(tr, null);
      const verdict = item.consistent === true ? badge("yes", "ok")
        : item.consistent === false ? badge("no — mismatch", "bad")
          : badge("—", "");
      if (item.consistent == null) verdict.title = whyUnknown(item);
      cell(tr, verdict, "verdict");
      return tr;
    }

    async function load() {
      const mine = ++generation;
      const site = form.elements.site_id.value;
      const items = [];
      let cursor = null;
      try {
        do {
          const q = new URLSearchParams({ limit: "500" });
          if (site) q.set("site_id", site);
          if (cursor) q.set("cursor", cursor);
          const page = await avreg.api("GET", "scada/report?" + q);
          items.push(...page.items);
          cursor = page.next_cursor;
        } while (cursor && items.length < 5000);
      } catch (e) {
        if (mine !== generation) return;
        const p = $("#scada-error", root);
        p.textContent = `The report could not be read: ${e.message}`;
        p.hidden = false;
        return;
      }
      if (mine !== generation) return;
      $("#scada-error", root).hidden = true;
      tbody.replaceChildren(...items.map(row));
      $("#scada-empty", root).hidden = items.length > 0;
      const bad = items.filter((i) => i.consistent === false).length;
      $("#scada-summary").textContent =
        `${items.length} asset${items.length === 1 ? "" : "s"}, ${bad} inconsistent`;
      loads += 1;
      document.body.dataset.scadaLoads = String(loads);
      document.body.dataset.scada = "ready";
    }

    const reload = debounce(load, 250);
    for (const type of ["scada.state", "state.inferred"]) {
      document.addEventListener("avreg:" + type, reload);
    }
    form.addEventListener("change", () => {
      setQuery({ site_id: form.elements.site_id.value });
      load();
    });
    form.addEventListener("submit", (e) => e.preventDefault());
    whenStreamOpen(load);
  }

  // ---- the event log ----------------------------------------------------------------------

  const PAGE = 50;
  const WINDOW = 1000; // ids per read while paging back through a filtered log

  // One readable line per event type, with names instead of ids (issue 15 §3); the raw
  // JSON stays one click away under it.
  function summary(type, d) {
    const L = labels();
    const assetOf = (id) => (L.assets && L.assets[id] ? L.assets[id].name : id != null ? `asset ${id}` : "");
    const siteOf = (id) => (L.sites && L.sites[id] ? L.sites[id] : id != null ? `site ${id}` : "");
    const cameraOf = (id) => {
      const c = L.cameras && L.cameras[id];
      return c ? `${c.name} (${assetOf(c.asset_id)})` : id != null ? `camera ${id}` : "";
    };
    const pct = (v) => (v == null ? "" : `, confidence ${Math.round(v * 100)} %`);
    if (type.startsWith("alarm.")) {
      const action = d.action || type.slice(6);
      const what = [d.priority, assetOf(d.asset_id), (d.condition || "").replace(/_/g, " ")].filter(Boolean).join(" · ");
      return `Alarm #${d.id} ${action}: ${what}${d.message ? " — " + d.message : ""}`;
    }
    if (type === "scada.state") {
      return `${assetOf(d.asset_id)} (${d.tag}): SCADA ${d.state}` +
        `${d.quality && d.quality !== "good" ? `, quality ${d.quality}` : ""}, from ${d.source}`;
    }
    if (type === "state.inferred") {
      const seen = d.usable === false || !d.state ? `unusable${d.reason ? " (" + d.reason + ")" : ""}` : d.state;
      const angle = d.angle_deg == null || d.usable === false ? "" : `, ${Number(d.angle_deg).toFixed(1)}°`;
      return `${assetOf(d.asset_id)} seen ${seen} by ${cameraOf(d.camera_id)}${angle}${d.usable === false ? "" : pct(d.confidence)}`;
    }
    if (type === "photo.created") {
      return `${cameraOf(d.camera_id)}: new photo #${d.photo_id || d.id}` +
        (d.captured_at ? `, captured ${fmtTime(d.captured_at)}` : "");
    }
    if (type === "registration.updated") {
      const dp = d.d_pnp == null ? "" : `, d_pnp ${Number(d.d_pnp).toFixed(2)} px`;
      const f = d.focal_length_scale == null ? "" : `, f = ${Number(d.focal_length_scale).toFixed(3)}`;
      return `${cameraOf(d.camera_id)}: registered (${d.method || "?"})${dp}${f}`;
    }
    if (type.startsWith("annotation.")) {
      const action = type.slice(11);
      const where = [siteOf(d.site_id), d.camera_id != null ? cameraOf(d.camera_id) : ""].filter(Boolean).join(", ");
      const extra = d.changes ? ` — changed ${Object.keys(d.changes).join(", ")}` : "";
      return `Annotation ${action}: "${d.label || d.annotation_id}" (${[d.severity, d.status].filter(Boolean).join(", ")}) on ${where}${extra}`;
    }
    const text = Object.entries(d).map(([k, v]) => `${k.replace(/_/g, " ")} ${typeof v === "object" ? JSON.stringify(v) : v}`).join(", ");
    return text.length > 160 ? text.slice(0, 157) + "…" : text;
  }

  function initEvents(root) {
    const form = document.getElementById("event-filters");
    const tbody = $("#events-table tbody", root);
    const more = $("#events-more", root);
    const list = document.getElementById("event-types");
    const prefixes = [...new Set(avreg.EVENT_TYPES.map((t) => t.split(".")[0] + ".*"))];
    for (const t of [...prefixes, ...avreg.EVENT_TYPES]) {
      const option = document.createElement("option");
      option.value = t;
      list.append(option);
    }
    let types = form.elements.types.value.trim();
    let newest = 0; // the long-poll's `after`
    let olderThan = 0; // the next page back ends at this id
    let generation = 0;
    let controller = null;

    function row(e) {
      const tr = document.createElement("tr");
      tr.dataset.eventId = e.id;
      tr.dataset.type = e.type;
      const id = document.createElement("td");
      id.textContent = e.id;
      const at = document.createElement("td");
      timeCell(at, e.created_at);
      const type = document.createElement("td");
      type.append(badge(e.type, e.type.split(".")[0]));
      const what = document.createElement("td");
      const details = document.createElement("details");
      const sum = document.createElement("summary");
      sum.textContent = summary(e.type, e.data || {});
      const pre = document.createElement("pre");
      pre.textContent = JSON.stringify(e.data, null, 2);
      details.append(sum, pre);
      what.append(details);
      tr.append(id, at, type, what);
      return tr;
    }

    function query(params) {
      const q = new URLSearchParams();
      for (const [k, v] of Object.entries(params)) if (v !== "" && v != null) q.set(k, v);
      if (types) q.set("types", types);
      return q.toString();
    }

    // The newest `PAGE` events with id ≤ hi, newest first. The API reads forward from
    // `after`, so step back a window of ids at a time: (lo, hi] holds at most hi − lo ids.
    async function pageBack(hi) {
      const got = [];
      let top = hi;
      const width = types ? WINDOW : PAGE;
      for (let round = 0; got.length < PAGE && top > 0 && round < 20; round++) {
        const lo = Math.max(0, top - width);
        const answer = await avreg.api("GET", "events?" + query({ after: lo, limit: width }));
        got.unshift(...answer.items.filter((e) => e.id <= top));
        top = lo;
      }
      const page = got.slice(-PAGE).reverse();
      const next = got.length > PAGE ? page[page.length - 1].id - 1 : top;
      return { page, next };
    }

    function showEmpty() {
      $("#events-empty", root).hidden = tbody.children.length > 0;
      const n = tbody.children.length;
      $("#events-summary").textContent = `${n} event${n === 1 ? "" : "s"} shown`;
    }

    async function older(mine) {
      more.disabled = true;
      try {
        const { page, next } = await pageBack(olderThan);
        if (mine !== generation) return;
        tbody.append(...page.map(row));
        olderThan = next;
        more.hidden = next <= 0;
      } finally {
        more.disabled = false;
        showEmpty();
      }
    }

    async function poll(mine, signal) {
      while (mine === generation) {
        try {
          const answer = await avreg.api(
            "GET", "events?" + query({ after: newest, wait: 25, limit: 200 }), undefined, { signal });
          if (mine !== generation) return;
          for (const e of answer.items) tbody.prepend(row(e));
          newest = answer.last_id;
          if (answer.items.length) showEmpty();
        } catch (e) {
          if (mine !== generation || e.name === "AbortError") return;
          const p = $("#events-error", root);
          p.textContent = `Waiting for events failed (${e.message}); trying again.`;
          p.hidden = false;
          await new Promise((resolve) => setTimeout(resolve, 3000));
        }
      }
    }

    async function start() {
      const mine = ++generation;
      if (controller) controller.abort();
      controller = new AbortController();
      clearErrors(form);
      $("#events-error", root).hidden = true;
      try {
        // Without `after` the log answers "nothing yet" and the latest id: the page's start.
        const now = await avreg.api("GET", "events?" + query({ limit: 1 }));
        if (mine !== generation) return;
        newest = now.last_id;
        olderThan = now.last_id;
        tbody.replaceChildren();
        await older(mine);
      } catch (e) {
        if (mine !== generation) return;
        showErrors(form, e);
        return;
      }
      document.body.dataset.events = "ready";
      poll(mine, controller.signal);
    }

    form.addEventListener("submit", (e) => {
      e.preventDefault();
      types = form.elements.types.value.trim().replace(/\s+/g, "");
      setQuery({ types });
      start();
    });
    more.addEventListener("click", () => older(generation));
    window.addEventListener("pagehide", () => controller && controller.abort());
    start();
  }

  // ---- start ------------------------------------------------------------------------------

  const consoleRoot = document.getElementById("alarm-console");
  if (consoleRoot) initConsole(consoleRoot);
  const scadaRoot = document.getElementById("scada-report");
  if (scadaRoot) initScada(scadaRoot);
  const logRoot = document.getElementById("event-log");
  if (logRoot) initEvents(logRoot);
})();
