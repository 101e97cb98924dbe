// Belfry dashboard: zones and their events. Hand-written, no dependencies, no build step.
//
// This script owns the zones layer of the map (filled polygons with their names and how many
// tags are inside), zone editing for a token that may change things (drawing a new zone;
// renaming one, changing its colour, kind, dwell and heights, moving, adding and removing its
// corners; deleting one), and the events panel (newest first, filled from
// `GET /api/v1/events` and then live from the WebSocket). `app.js` owns the page, the token,
// the map's transform and the stream; it creates this part once with `belfryZones(page)`
// and calls it: `render()` when the map changes, `onEvent(msg)` for every
// `{"type":"event"}` message, `streamOpened()` and `lagged()`. docs/dashboard.md says what
// is shown and why the counts are derived as they are.
"use strict";

window.belfryZones = function belfryZones(page) {
  const { $, svgEl, api, apiJson, errorText, run, state, sx, sy, toWorld } = page;

  // The events the page reads when it loads: those of the last hour.
  const EVENT_LOOKBACK_S = 3600;
  // Events kept per kind, and rows shown: the panel is a window on what just happened, the
  // API has the rest.
  const EVENTS_KEPT_PER_KIND = 200;
  const EVENTS_SHOWN = 200;
  const EVENT_PAGE = 1000;
  // At most this many pages at load (50,000 events, an hour of a very busy hall).
  const EVENT_MAX_PAGES = 50;
  // After the stream (re)opens, the events of this many seconds before the newest one seen
  // are read again: those derived while the page was not subscribed.
  const CATCH_UP_MARGIN_S = 10;
  const CATCH_UP_DELAY_MS = 2000;
  // A pointer that moved less than this between down and up clicked.
  const CLICK_SLOP_PX = 4;
  // A click this close to the last vertex adds none (the second click of a double-click).
  const SAME_VERTEX_PX = 3;
  // Editing a zone's shape: the handles' radii (CSS pixels; app.css makes them larger on a
  // touch screen), a press held this long on a corner without moving removes it, as does a
  // second press on it within DOUBLE_PRESS_MS; a zone keeps at least MIN_CORNERS.
  const HANDLE_R = 7;
  const MID_R = 5;
  const LONG_PRESS_MS = 600;
  const DOUBLE_PRESS_MS = 400;
  const MIN_CORNERS = 3;
  // Fill colours of zones without their own `colour`, chosen by a hash of the id so that a
  // zone keeps its colour from load to load.
  const PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf"];
  const KINDS = ["enter", "exit", "dwell", "lost", "found", "anchor_down", "anchor_up", "gateway_down", "gateway_up"];

  const zs = {
    zones: new Map(), // id -> Zone, as GET /api/v1/zones gives it
    selected: null, // id of the selected zone
    // zone id -> Map(tag id -> {t, inside}): the latest enter/dwell/exit of each pair seen.
    visits: new Map(),
    // zone id -> Set(tag id): inside by position when the events were first loaded, for
    // pairs without an event since (see occupants).
    seeded: new Map(),
    events: [], // newest first
    perKind: new Map(), // kind -> how many of `events`
    seen: new Map(), // event key -> t: an event read twice (stream and API) is listed once
    seenLimit: 50000, // the size at which `seen` forgets keys 10 min older than the newest
    newestT: null,
    loadedFrom: null, // `from` of the first load
    ready: false, // the first load is done
    fetches: 0, // event fetches completed (for the tests)
    canEdit: false,
    // The zone being drawn: {vertices: [[x, y], ...] metres, hover: [x, y] | null,
    // phase: "drawing" | "naming"}; or being edited: {edit: id, shape: [[x, y], ...] metres
    // while its corners are edited, else null}.
    draft: null,
    confirmDelete: false,
  };

  // ---------------------------------------------------------------------------------------
  // Geometry

  function zoneColour(z) {
    if (z.colour) return z.colour;
    let h = 0;
    for (const c of z.id) h = (h * 31 + c.charCodeAt(0)) >>> 0;
    return PALETTE[h % PALETTE.length];
  }

  // Ray casting: whether (x, y) is inside the polygon (on the boundary: either).
  function contains(poly, x, y) {
    let inside = false;
    for (let i = 0, j = poly.length - 1; i < poly.length; j = i++) {
      const [xi, yi] = poly[i];
      const [xj, yj] = poly[j];
      if ((yi > y) !== (yj > y) && x < xi + ((y - yi) * (xj - xi)) / (yj - yi)) inside = !inside;
    }
    return inside;
  }

  // Where the label goes: the centroid, or for a concave zone whose centroid is outside it,
  // the middle of the longest inside stretch of the horizontal line through the centroid.
  function labelPoint(poly) {
    let a = 0;
    let cx = 0;
    let cy = 0;
    for (let i = 0, j = poly.length - 1; i < poly.length; j = i++) {
      const [x0, y0] = poly[j];
      const [x1, y1] = poly[i];
      const f = x0 * y1 - x1 * y0;
      a += f;
      cx += (x0 + x1) * f;
      cy += (y0 + y1) * f;
    }
    if (Math.abs(a) < 1e-12) return poly[0];
    const c = [cx / (3 * a), cy / (3 * a)];
    if (contains(poly, c[0], c[1])) return c;
    const xs = [];
    for (let i = 0, j = poly.length - 1; i < poly.length; j = i++) {
      const [xi, yi] = poly[i];
      const [xj, yj] = poly[j];
      if ((yi > c[1]) !== (yj > c[1])) xs.push(xi + ((c[1] - yi) * (xj - xi)) / (yj - yi));
    }
    xs.sort((p, q) => p - q);
    let best = null;
    for (let k = 0; k + 1 < xs.length; k += 2) {
      if (!best || xs[k + 1] - xs[k] > best[1] - best[0]) best = [xs[k], xs[k + 1]];
    }
    return best ? [(best[0] + best[1]) / 2, c[1]] : poly[0];
  }

  function inHeight(z, tz) {
    if (!Number.isFinite(tz)) return true;
    return !(typeof z.z_min_m === "number" && tz < z.z_min_m) && !(typeof z.z_max_m === "number" && tz > z.z_max_m);
  }

  // ---------------------------------------------------------------------------------------
  // Occupancy: from the server's events, which carry its hysteresis and uncertainty margins.

  function visitsOf(zone) {
    let m = zs.visits.get(zone);
    if (!m) { m = new Map(); zs.visits.set(zone, m); }
    return m;
  }

  // The tags inside a zone: those whose latest enter/dwell/exit the page has seen is an
  // enter or a dwell, and, for a tag with no such event since the first load, whether its
  // position then was inside (a visit that began before the hour the page reads).
  function occupants(id) {
    const out = new Set();
    const visits = zs.visits.get(id) || new Map();
    for (const tag of zs.seeded.get(id) || []) if (!visits.has(tag)) out.add(tag);
    for (const [tag, v] of visits) if (v.inside) out.add(tag);
    return out;
  }

  function seedFromPositions() {
    zs.seeded.clear();
    for (const z of zs.zones.values()) {
      const set = new Set();
      for (const rec of state.tags.values()) {
        const e = rec.est;
        if (e && contains(z.polygon, e.x, e.y) && inHeight(z, e.z)) set.add(rec.id);
      }
      zs.seeded.set(z.id, set);
    }
  }

  // ---------------------------------------------------------------------------------------
  // Events

  const eventKey = (e) => [e.t, e.kind, e.tag || "", e.zone || "", e.anchor || "", e.gateway || ""].join("\u0001");

  // Adds an event (from the API or the stream); false if it was already there.
  function addEvent(e, via) {
    if (typeof e.t !== "number" || typeof e.kind !== "string") return false;
    const key = eventKey(e);
    if (zs.seen.has(key)) return false;
    zs.seen.set(key, e.t);
    if (zs.newestT === null || e.t > zs.newestT) zs.newestT = e.t;
    if (e.zone && e.tag && (e.kind === "enter" || e.kind === "exit" || e.kind === "dwell")) {
      const visits = visitsOf(e.zone);
      const prev = visits.get(e.tag);
      if (!prev || e.t >= prev.t) visits.set(e.tag, { t: e.t, inside: e.kind !== "exit" });
    }
    const row = Object.assign({}, e, { via });
    delete row.type;
    // Newest first; events mostly come in time order, so the place is near the front.
    let i = 0;
    while (i < zs.events.length && zs.events[i].t > e.t) i++;
    zs.events.splice(i, 0, row);
    const n = (zs.perKind.get(e.kind) || 0) + 1;
    zs.perKind.set(e.kind, n);
    if (n > EVENTS_KEPT_PER_KIND) {
      for (let j = zs.events.length - 1; j >= 0; j--) {
        if (zs.events[j].kind === e.kind) { zs.events.splice(j, 1); break; }
      }
      zs.perKind.set(e.kind, n - 1);
    }
    if (zs.seen.size > zs.seenLimit) {
      for (const [k, t] of zs.seen) if (t < zs.newestT - 600) zs.seen.delete(k);
      zs.seenLimit = zs.seen.size + 10000;
    }
    return true;
  }

  // Every page of events from `from` on (the cursor `next`), at most EVENT_MAX_PAGES;
  // whether that was all of them.
  async function fetchEvents(from) {
    let after = null;
    let added = 0;
    let complete = false;
    for (let p = 0; p < EVENT_MAX_PAGES && !complete; p++) {
      let url = `/api/v1/events?from=${from.toFixed(3)}&limit=${EVENT_PAGE}`;
      if (after !== null) url += `&after=${after}`;
      const body = await apiJson(url);
      for (const e of body.events) if (addEvent(e, "api")) added += 1;
      complete = body.next === undefined || body.next === null;
      after = body.next;
    }
    zs.fetches += 1;
    if (added) changed();
    return complete;
  }

  let catchUpTimer = null;
  function catchUpSoon(delayMs) {
    if (catchUpTimer) return;
    catchUpTimer = setTimeout(() => {
      catchUpTimer = null;
      // Not before the first load is in: the catch-up starts where it ended.
      if (!zs.ready) { catchUpSoon(delayMs); return; }
      const base = zs.newestT === null ? page.nowS() : Math.min(zs.newestT, page.nowS());
      run("events", fetchEvents(Math.max(zs.loadedFrom, base - CATCH_UP_MARGIN_S)));
    }, delayMs);
  }

  // ---------------------------------------------------------------------------------------
  // Loading

  async function loadZones() {
    const list = await apiJson("/api/v1/zones");
    zs.zones = new Map(list.map((z) => [z.id, z]));
    if (zs.selected && !zs.zones.has(zs.selected)) select(null);
    changed();
  }

  // The zones, then the events of the last hour; `tagsLoaded` (the first tag list) gives the
  // positions for visits that began before that hour.
  async function start(tagsLoaded) {
    await loadZones();
    if (!zs.ready) {
      zs.loadedFrom = page.nowS() - EVENT_LOOKBACK_S;
      // More than the pages allow (pages run oldest first): the last 10 minutes at least,
      // for the panel; the counts may then miss visits of the hour's start.
      if (!(await fetchEvents(zs.loadedFrom))) {
        page.showStatus("events: more in the last hour than the page reads; the latest 10 min are shown");
        await fetchEvents(page.nowS() - 600);
      }
      await tagsLoaded;
      seedFromPositions();
      zs.ready = true;
      changed();
    }
  }

  // ---------------------------------------------------------------------------------------
  // Drawing

  let renderPending = false;
  function changed() {
    if (renderPending) return;
    renderPending = true;
    setTimeout(() => { renderPending = false; render(); renderList(); renderEvents(); }, 100);
  }

  const pts = (poly) => poly.map(([x, y]) => `${sx(x)},${sy(y)}`).join(" ");

  function render() {
    const layer = $("layer-zones");
    layer.replaceChildren();
    const show = $("toggle-zones").checked;
    if (show) {
      for (const z of [...zs.zones.values()].sort((p, q) => p.id.localeCompare(q.id))) {
        const n = occupants(z.id).size;
        const colour = zoneColour(z);
        const g = svgEl("g", {
          class: `zone${zs.selected === z.id ? " selected" : ""}`, "data-zone": z.id, "data-count": n,
        }, layer);
        const shape = svgEl("polygon", {
          class: "zone-shape", "data-zone": z.id, points: pts(z.polygon), fill: colour, stroke: colour,
        }, g);
        svgEl("title", {}, shape).textContent = `${z.name} (${z.id})${z.kind ? `, ${z.kind}` : ""}: ${n} inside`;
        const [lx, ly] = labelPoint(z.polygon);
        const label = svgEl("text", { class: "zone-label", x: sx(lx), y: sy(ly), "text-anchor": "middle" }, g);
        label.textContent = z.name;
        const count = svgEl("text", {
          class: "zone-count", x: sx(lx), y: sy(ly) + 15, "text-anchor": "middle", "data-zone": z.id,
        }, g);
        count.textContent = `${n} inside`;
      }
    }
    renderDraft();
  }

  function renderDraft() {
    const layer = $("layer-draft");
    layer.replaceChildren();
    const d = zs.draft;
    if (d && d.shape) { renderShape(layer, d.shape); return; }
    if (!d || !d.vertices) return;
    const poly = d.vertices.slice();
    if (d.phase === "drawing" && d.hover) poly.push(d.hover);
    if (poly.length) svgEl("polygon", { class: "zone-draft", points: pts(poly) }, layer);
    for (const [x, y] of d.vertices) {
      svgEl("circle", { class: "zone-vertex", cx: sx(x), cy: sy(y), r: 4, "data-x-m": x, "data-y-m": y }, layer);
    }
  }

  // The outline being edited, a dot in the middle of each edge (`data-edge`: the edge from
  // corner i to the next) and a handle on each corner (`data-i`, its place in metres).
  function renderShape(layer, poly) {
    svgEl("polygon", { class: "zone-draft", points: pts(poly) }, layer);
    for (let i = 0; i < poly.length; i++) {
      const [x0, y0] = poly[i];
      const [x1, y1] = poly[(i + 1) % poly.length];
      svgEl("circle", {
        class: "zone-mid", cx: (sx(x0) + sx(x1)) / 2, cy: (sy(y0) + sy(y1)) / 2, r: MID_R, "data-edge": i,
      }, layer);
    }
    poly.forEach(([x, y], i) => {
      svgEl("circle", { class: "zone-handle", cx: sx(x), cy: sy(y), r: HANDLE_R, "data-i": i, "data-x-m": x, "data-y-m": y }, layer);
    });
  }

  function renderList() {
    const ul = $("zone-list");
    ul.replaceChildren();
    const list = [...zs.zones.values()].sort((p, q) => p.name.localeCompare(q.name) || p.id.localeCompare(q.id));
    for (const z of list) {
      const li = document.createElement("li");
      li.dataset.zone = z.id;
      if (zs.selected === z.id) li.classList.add("selected");
      const sw = document.createElement("span");
      sw.className = "swatch";
      sw.style.background = zoneColour(z);
      const name = document.createElement("span");
      name.className = "name";
      name.textContent = z.name;
      const info = document.createElement("span");
      info.className = "info";
      const n = occupants(z.id).size;
      info.dataset.count = n;
      info.textContent = `${n} inside${z.kind ? ` · ${z.kind}` : ""}`;
      li.title = `${z.id}${z.dwell_s ? `, dwell after ${z.dwell_s} s` : ""}`;
      li.append(sw, name, info);
      li.addEventListener("click", () => select(zs.selected === z.id ? null : z.id));
      ul.appendChild(li);
    }
    $("zone-count").textContent = `${list.length}`;
  }

  // ---------------------------------------------------------------------------------------
  // The events panel

  const timeFmt = new Intl.DateTimeFormat(undefined, {
    hour: "2-digit", minute: "2-digit", second: "2-digit", hourCycle: "h23", timeZoneName: "short",
  });
  const dateFmt = new Intl.DateTimeFormat(undefined, { month: "short", day: "numeric" });
  const fullFmt = new Intl.DateTimeFormat(undefined, { dateStyle: "full", timeStyle: "long" });
  function eventTime(t) {
    const d = new Date(t * 1000);
    const today = d.toDateString() === new Date().toDateString();
    return `${today ? "" : `${dateFmt.format(d)} `}${timeFmt.format(d)}`;
  }
  function duration(s) {
    if (!Number.isFinite(s)) return "";
    if (s < 90) return `${s.toFixed(s < 10 ? 1 : 0)} s`;
    if (s < 5400) return `${(s / 60).toFixed(0)} min`;
    return `${(s / 3600).toFixed(1)} h`;
  }
  const DURATION_WORD = { exit: "inside", dwell: "inside", lost: "silent", found: "silent for", anchor_up: "down", gateway_up: "down" };

  function renderEvents() {
    const kind = $("event-kind").value;
    const rows = zs.events.filter((e) => !kind || e.kind === kind).slice(0, EVENTS_SHOWN);
    const ul = $("event-list");
    ul.replaceChildren();
    for (const e of rows) {
      const li = document.createElement("li");
      li.className = "event";
      Object.assign(li.dataset, { t: e.t, kind: e.kind, tag: e.tag || "", zone: e.zone || "", via: e.via });
      const time = document.createElement("time");
      time.className = "ev-time";
      time.dateTime = new Date(e.t * 1000).toISOString();
      time.title = fullFmt.format(new Date(e.t * 1000));
      time.textContent = eventTime(e.t);
      const badge = document.createElement("span");
      badge.className = `badge kind-${e.kind}`;
      badge.textContent = e.kind.replace("_", " ");
      const who = document.createElement("span");
      who.className = "ev-tag";
      const subject = e.tag || e.anchor || e.gateway || "";
      who.textContent = e.tag ? page.tagName(e.tag) : subject;
      who.title = subject;
      const where = document.createElement("span");
      where.className = "ev-zone";
      const z = e.zone && zs.zones.get(e.zone);
      where.textContent = e.zone ? (z ? z.name : e.zone) : "";
      if (e.zone) where.title = e.zone;
      const info = document.createElement("span");
      info.className = "info";
      info.textContent = typeof e.duration_s === "number" ? `${DURATION_WORD[e.kind] || ""} ${duration(e.duration_s)}`.trim() : "";
      li.append(time, badge, who, where, info);
      ul.appendChild(li);
    }
    const total = kind ? (zs.perKind.get(kind) || 0) : zs.events.length;
    $("event-count").textContent = rows.length < total ? `${rows.length} of ${total}` : `${rows.length}`;
  }

  // ---------------------------------------------------------------------------------------
  // Selecting and editing

  function select(id) {
    zs.selected = id;
    zs.confirmDelete = false;
    if (zs.draft && zs.draft.edit) zs.draft = null;
    if (id && zs.canEdit && !(zs.draft && zs.draft.vertices)) {
      zs.draft = { edit: id, shape: null };
      $("zone-name").value = zs.zones.get(id).name;
      fillProps(zs.zones.get(id));
    }
    showEditor();
    render();
    renderList();
  }

  function startDrawing() {
    if (!zs.canEdit) return;
    zs.selected = null;
    zs.confirmDelete = false;
    state.follow = false;
    zs.draft = { vertices: [], hover: null, phase: "drawing" };
    // Enter finishes the zone, Space would start it again: the button lets go of the focus.
    $("zone-new").blur();
    $("zone-name").value = "";
    $("zone-id").value = "";
    fillProps(null);
    showEditor();
    render();
    renderList();
  }

  function stopEditing() {
    zs.draft = null;
    zs.confirmDelete = false;
    if (zs.selected) zs.selected = null;
    showEditor();
    render();
    renderList();
  }

  // Editing the selected zone's corners: a copy of its outline, saved with the rest.
  function startShape() {
    const d = zs.draft;
    if (!zs.canEdit || !d || !d.edit || d.shape) return;
    state.follow = false; // the map stays put under the pointer
    d.shape = zs.zones.get(d.edit).polygon.map((p) => p.slice());
    showEditor();
    renderDraft();
  }

  function cancelShape() {
    const d = zs.draft;
    endDrag(null);
    if (d) d.shape = null;
    showEditor();
    renderDraft();
  }

  function removeCorner(i) {
    const d = zs.draft;
    if (!d || !d.shape) return;
    if (d.shape.length <= MIN_CORNERS) { setError(`a zone keeps at least ${MIN_CORNERS} corners`); return; }
    d.shape.splice(i, 1);
    showEditor();
    renderDraft();
  }

  // The colour, kind, dwell and height fields: those of zone `z` (none for a new one).
  function fillProps(z) {
    $("zone-colour").value = (z && z.colour) || "";
    $("zone-kind").value = (z && z.kind) || "";
    const num = (v) => (typeof v === "number" ? String(v) : "");
    $("zone-dwell").value = num(z && z.dwell_s);
    $("zone-zmin").value = num(z && z.z_min_m);
    $("zone-zmax").value = num(z && z.z_max_m);
    syncPicker(z);
  }

  // The picker shows the text's colour (#rgb, #rgba, #rrggbb, #rrggbbaa without the alpha),
  // or the zone's palette colour while the text is empty.
  function syncPicker(z) {
    const t = $("zone-colour").value.trim();
    const long = /^#([0-9a-f]{6})(?:[0-9a-f]{2})?$/i.exec(t);
    const short = /^#([0-9a-f])([0-9a-f])([0-9a-f])[0-9a-f]?$/i.exec(t);
    let hex = long ? `#${long[1]}` : short ? `#${short[1]}${short[1]}${short[2]}${short[2]}${short[3]}${short[3]}` : null;
    if (!hex && !t) {
      const zone = z || (zs.draft && zs.draft.edit && zs.zones.get(zs.draft.edit));
      hex = zone ? zoneColour(zone) : PALETTE[0];
    }
    if (hex) $("zone-colour-pick").value = hex.toLowerCase();
  }

  // The fields as the zone's keys: undefined (so not sent) when empty; the server checks the
  // values (a number field that is no number at all is the page's own error).
  function readProps() {
    const colour = $("zone-colour").value.trim();
    const kind = $("zone-kind").value;
    const out = { colour: colour || undefined, kind: kind === "" ? undefined : kind };
    for (const [el, key] of [["zone-dwell", "dwell_s"], ["zone-zmin", "z_min_m"], ["zone-zmax", "z_max_m"]]) {
      const t = $(el).value.trim();
      if (t === "") { out[key] = undefined; continue; }
      const v = Number(t);
      if (!Number.isFinite(v)) throw new RefusedError(`${key}: ${JSON.stringify(t)} is not a number`);
      out[key] = v;
    }
    return out;
  }

  function finishDrawing() {
    const d = zs.draft;
    if (!d || !d.vertices || d.vertices.length < 3) return;
    d.phase = "naming";
    d.hover = null;
    showEditor();
    renderDraft();
    $("zone-name").focus();
  }

  function setError(text) {
    $("zone-error").textContent = text || "";
    $("zone-error").hidden = !text;
  }

  function showEditor() {
    const d = zs.draft;
    const box = $("zone-editor");
    document.body.classList.toggle("zone-drawing", Boolean(d && d.vertices && d.phase === "drawing"));
    box.hidden = !d || !zs.canEdit;
    setError("");
    if (box.hidden) return;
    const drawing = Boolean(d.vertices);
    const shaping = Boolean(d.shape);
    const n = drawing ? d.vertices.length : 0;
    $("zone-editor-title").textContent = drawing ? "New zone" : `Zone ${d.edit}`;
    $("zone-help").textContent = shaping ?
      `${d.shape.length} corners. Drag one to move it; double-click or long-press one to remove it; ` +
        "click or drag the dot in the middle of an edge to add one. Save, or cancel the shape." :
      !drawing ? "Change the zone and save, edit its shape, or delete it." :
      d.phase === "drawing" ?
        `Click the map to add corners (${n} so far); double-click or finish to close it, Esc cancels.` :
        `${n} corners. Name it and save; Esc cancels.`;
    $("zone-id-row").hidden = !drawing;
    $("zone-props").hidden = drawing && d.phase === "drawing";
    $("zone-shape").hidden = drawing || shaping;
    $("zone-finish").hidden = !drawing || d.phase !== "drawing";
    $("zone-finish").disabled = n < 3;
    $("zone-undo").hidden = !drawing;
    $("zone-undo").disabled = n === 0;
    $("zone-save").disabled = drawing && n < 3;
    $("zone-delete").hidden = drawing || shaping;
    $("zone-confirm").hidden = drawing || shaping || !zs.confirmDelete;
    if (!drawing && zs.confirmDelete) $("zone-confirm-name").textContent = zs.zones.get(d.edit).name;
  }

  // An id from the name: letters, digits and `._:-`, unique among the zones.
  function idFromName(name) {
    const base = name.normalize("NFKD").replace(/[\u0300-\u036f]/g, "").toLowerCase()
      .replace(/[^a-z0-9._:-]+/g, "-").replace(/^-+|-+$/g, "").slice(0, 60) || "zone";
    let id = base;
    for (let k = 2; zs.zones.has(id); k++) id = `${base}-${k}`;
    return id;
  }

  // PUT the zone; the server's error, word for word, when it refuses.
  async function putZone(id, body) {
    const resp = await api(`/api/v1/zones/${encodeURIComponent(id)}`, {
      method: "PUT", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body),
    });
    if (!resp.ok) throw new RefusedError(await errorText(resp) || `refused: ${resp.status}`);
    return resp.json();
  }
  class RefusedError extends Error {}

  async function save() {
    const d = zs.draft;
    if (!d) return;
    const name = $("zone-name").value;
    try {
      if (d.vertices) {
        if (d.vertices.length < 3) return;
        const given = $("zone-id").value.trim();
        if (given && zs.zones.has(given)) {
          setError(`a zone with id ${given} exists: choose another id`);
          return;
        }
        const id = given || idFromName(name);
        const z = await putZone(id, Object.assign({ name, polygon: d.vertices }, readProps()));
        zs.zones.set(z.id, z);
      } else {
        // The zone as the API gave it, with the fields (an empty one: the key left out) and
        // the edited corners.
        const body = Object.assign({}, zs.zones.get(d.edit), { name }, readProps());
        if (d.shape) body.polygon = d.shape;
        const z = await putZone(d.edit, body);
        zs.zones.set(z.id, z);
      }
      stopEditing();
      await loadZones();
    } catch (e) {
      if (e instanceof page.AuthError) return;
      setError(e.message);
    }
  }

  async function remove() {
    const d = zs.draft;
    if (!d || !d.edit) return;
    try {
      const resp = await api(`/api/v1/zones/${encodeURIComponent(d.edit)}`, { method: "DELETE" });
      if (!resp.ok) throw new RefusedError(await errorText(resp) || `refused: ${resp.status}`);
      zs.zones.delete(d.edit);
      stopEditing();
      await loadZones();
    } catch (e) {
      if (e instanceof page.AuthError) return;
      setError(e.message);
    }
  }

  // What the token may do (the API's `X-Belfry-Access`): the editing controls are there only
  // for `admin` (or an open API).
  function setAccess(access) {
    zs.canEdit = access === "admin" || access === "open";
    $("zone-new").hidden = !zs.canEdit;
    if (!zs.canEdit && zs.draft) zs.draft = null;
    showEditor();
    renderDraft();
  }

  // ---------------------------------------------------------------------------------------
  // Interaction

  const map = $("map");
  let down = null;
  const mapPoint = (e) => {
    const r = map.getBoundingClientRect();
    return { px: e.clientX - r.left, py: e.clientY - r.top };
  };
  // A press and release in one place is a click. Not the `click` event: the map redraws its
  // links every frame and its zones as counts change, and a browser may send no click when
  // the element pressed on left the page before the release (app.js captures the pointer,
  // so the release always comes to the map).
  map.addEventListener("pointerdown", (e) => {
    // A press on a tag or a cluster of the canvas (app.js) is not one on a zone.
    if (e.button !== 0 || e.belfryHit) { down = null; return; }
    const z = e.target.closest && e.target.closest("[data-zone]");
    down = { x: e.clientX, y: e.clientY, zone: z ? z.dataset.zone : null };
  });
  map.addEventListener("pointerup", (e) => {
    const was = down;
    down = null;
    if (!was || e.button !== 0 || Math.hypot(e.clientX - was.x, e.clientY - was.y) > CLICK_SLOP_PX) return;
    const d = zs.draft;
    if (d && d.vertices && d.phase === "drawing") {
      const { px, py } = mapPoint(e);
      const last = d.vertices[d.vertices.length - 1];
      if (last && Math.hypot(sx(last[0]) - px, sy(last[1]) - py) <= SAME_VERTEX_PX) return;
      const w = toWorld(px, py);
      // Millimetres: well below a pixel at any useful zoom, and a tidy body.
      d.vertices.push([Math.round(w.x * 1000) / 1000, Math.round(w.y * 1000) / 1000]);
      showEditor();
      renderDraft();
      return;
    }
    if (d && (d.vertices || d.shape)) return;
    if (was.zone) select(was.zone === zs.selected ? null : was.zone);
    else if (zs.selected) select(null);
  });
  map.addEventListener("dblclick", (e) => {
    if (!zs.draft || !zs.draft.vertices) return;
    e.preventDefault();
    finishDrawing();
  });
  map.addEventListener("pointermove", (e) => {
    const d = zs.draft;
    if (!d || !d.vertices || d.phase !== "drawing") return;
    const { px, py } = mapPoint(e);
    const w = toWorld(px, py);
    d.hover = [w.x, w.y];
    renderDraft();
  });
  map.addEventListener("pointerleave", () => {
    if (zs.draft && zs.draft.hover) { zs.draft.hover = null; renderDraft(); }
  });

  // The corners of a zone being edited: a press on a handle is not the map's (no pan, no
  // click on a zone); the map captures the pointer, so the drag goes on wherever it goes and
  // however often the handles are drawn again. The corner moves by the pointer's offset
  // since the press, in metres of the map's transform, rounded to the millimetre.
  const mm = (v) => Math.round(v * 1000) / 1000;
  let vdrag = null; // {i, x0, y0, start: [x, y], moved, corner, pointerId, t, timer}
  let lastPress = null; // {i, t}: the last press on a corner that did not move it
  $("layer-draft").addEventListener("pointerdown", (e) => {
    const d = zs.draft;
    const el = e.target.closest && e.target.closest(".zone-handle, .zone-mid");
    if (!el || !d || !d.shape || !zs.canEdit || e.button !== 0) return;
    e.stopPropagation();
    e.preventDefault();
    endDrag(null);
    const corner = el.classList.contains("zone-handle");
    let i;
    if (corner) {
      i = Number(el.dataset.i);
      if (lastPress && lastPress.i === i && e.timeStamp - lastPress.t <= DOUBLE_PRESS_MS) {
        lastPress = null;
        removeCorner(i);
        return;
      }
    } else {
      // A new corner in the middle of the edge, which this press may drag on.
      const k = Number(el.dataset.edge);
      const [x0, y0] = d.shape[k];
      const [x1, y1] = d.shape[(k + 1) % d.shape.length];
      i = k + 1;
      d.shape.splice(i, 0, [mm((x0 + x1) / 2), mm((y0 + y1) / 2)]);
      lastPress = null;
      showEditor();
    }
    vdrag = { i, x0: e.clientX, y0: e.clientY, start: d.shape[i].slice(), moved: false, corner, pointerId: e.pointerId, t: e.timeStamp };
    map.setPointerCapture(e.pointerId);
    if (corner) {
      vdrag.timer = setTimeout(() => {
        if (!vdrag || vdrag.moved) return;
        const k = vdrag.i;
        vdrag = null;
        lastPress = null;
        removeCorner(k);
      }, LONG_PRESS_MS);
    }
    renderDraft();
  });
  map.addEventListener("pointermove", (e) => {
    const d = zs.draft;
    if (!vdrag || e.pointerId !== vdrag.pointerId || !d || !d.shape) return;
    const dx = e.clientX - vdrag.x0;
    const dy = e.clientY - vdrag.y0;
    if (!vdrag.moved && Math.hypot(dx, dy) <= CLICK_SLOP_PX) return;
    vdrag.moved = true;
    const a = toWorld(0, 0);
    const b = toWorld(dx, dy);
    d.shape[vdrag.i] = [mm(vdrag.start[0] + b.x - a.x), mm(vdrag.start[1] + b.y - a.y)];
    renderDraft();
  });
  // The end of a press: one that did not move a corner may be the first of a double-click.
  function endDrag(e) {
    if (!vdrag) return;
    clearTimeout(vdrag.timer);
    lastPress = e && !vdrag.moved && vdrag.corner ? { i: vdrag.i, t: vdrag.t } : null;
    vdrag = null;
    renderDraft();
  }
  map.addEventListener("pointerup", (e) => { if (vdrag && e.pointerId === vdrag.pointerId) endDrag(e); });
  map.addEventListener("pointercancel", (e) => { if (vdrag && e.pointerId === vdrag.pointerId) endDrag(null); });
  // A long press on a handle is the corner's removal, not the browser's menu.
  $("layer-draft").addEventListener("contextmenu", (e) => {
    if (e.target.closest && e.target.closest(".zone-handle, .zone-mid")) e.preventDefault();
  });

  document.addEventListener("keydown", (e) => {
    const d = zs.draft;
    if (!d) return;
    const typing = e.target && (e.target.tagName === "INPUT" || e.target.tagName === "SELECT");
    if (e.key === "Escape") { e.preventDefault(); if (d.shape) cancelShape(); else stopEditing(); return; }
    if (!d.vertices || typing) return;
    if (e.key === "Enter") { e.preventDefault(); finishDrawing(); }
    if (e.key === "Backspace" && d.phase === "drawing") { e.preventDefault(); d.vertices.pop(); showEditor(); renderDraft(); }
  });

  $("zone-new").addEventListener("click", startDrawing);
  $("zone-finish").addEventListener("click", finishDrawing);
  $("zone-undo").addEventListener("click", () => {
    const d = zs.draft;
    if (!d || !d.vertices) return;
    d.vertices.pop();
    d.phase = "drawing";
    showEditor();
    renderDraft();
  });
  $("zone-cancel").addEventListener("click", () => { if (zs.draft && zs.draft.shape) cancelShape(); else stopEditing(); });
  $("zone-shape").addEventListener("click", startShape);
  $("zone-colour-pick").addEventListener("input", () => { $("zone-colour").value = $("zone-colour-pick").value; });
  $("zone-colour").addEventListener("input", () => syncPicker(null));
  $("zone-form").addEventListener("submit", (e) => { e.preventDefault(); run("zone", save()); });
  $("zone-delete").addEventListener("click", () => { zs.confirmDelete = true; showEditor(); });
  $("zone-confirm-no").addEventListener("click", () => { zs.confirmDelete = false; showEditor(); });
  $("zone-confirm-yes").addEventListener("click", () => run("zone", remove()));
  $("toggle-zones").addEventListener("change", render);
  $("event-kind").addEventListener("change", renderEvents);

  const kindSelect = $("event-kind");
  for (const k of KINDS) {
    const o = document.createElement("option");
    o.value = k;
    o.textContent = k.replace("_", " ");
    kindSelect.appendChild(o);
  }

  return {
    state: zs,
    start,
    loadZones,
    render,
    occupants: (id) => [...occupants(id)].sort(),
    setAccess,
    // A `{"type":"event"}` message of the stream.
    onEvent(msg) { if (addEvent(msg, "stream")) changed(); },
    // The stream (re)opened: read what was derived while the page was not subscribed (and
    // what was derived just before the subscription but stored after the first load).
    streamOpened() { catchUpSoon(CATCH_UP_DELAY_MS); },
    // The server dropped messages for this page: the events among them are in the API.
    lagged() { catchUpSoon(500); },
    // Tag names may have changed (the registry).
    tagsChanged() { changed(); },
  };
};
