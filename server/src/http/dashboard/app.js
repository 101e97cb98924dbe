// Belfry dashboard: hand-written, no dependencies, no build step.
//
// This script owns the page: the token, the REST calls and the live WebSocket, the floor map
// (an SVG drawn in screen pixels from facility metres), the side panel and history playback.
// The zones layer, zone editing and the events panel are `zones.js` (`belfryZones`), which
// this script creates and drives.
// How anchor health, link fates and the uncertainty ellipse are derived is explained in
// docs/dashboard.md; the short version is next to each function below.
//
// `window.belfry` exposes the state for people debugging in the console and for the browser
// tests (tests/e2e/dashboard.rs); nothing in the page depends on it.
"use strict";

// ---- Error hooks, first of all: the browser tests assert that this list stays empty. ----
window.__belfryErrors = [];
(function installErrorHooks() {
  const push = (what) => window.__belfryErrors.push(String(what));
  // Capture phase: also catches resources (images, scripts) that fail to load.
  window.addEventListener("error", (e) => {
    if (e.target && e.target !== window && e.target.tagName) {
      push(`failed to load ${e.target.tagName.toLowerCase()} ${e.target.src || e.target.href || ""}`);
    } else {
      push(`${e.message} at ${e.filename}:${e.lineno}`);
    }
  }, true);
  window.addEventListener("unhandledrejection", (e) => push(`unhandled rejection: ${e.reason && e.reason.stack || e.reason}`));
  document.addEventListener("securitypolicyviolation", (e) => push(`CSP ${e.violatedDirective}: ${e.blockedURI}`));
  const original = console.error.bind(console);
  console.error = (...args) => { push(args.map(String).join(" ")); original(...args); };
})();

// Everything else needs the DOM: it runs once the document is parsed.
function main() {
  const SVG_NS = "http://www.w3.org/2000/svg";
  const TOKEN_KEY = "belfry.token";
  // chi-square quantile, 2 degrees of freedom, 95 %: the x-y ellipse holds the true position
  // with 95 % probability if the estimate is Gaussian with this covariance.
  const CHI2_95_2DOF = 5.991464547107979;
  // An anchor not named in any range report for this long is "silent".
  const ANCHOR_SILENT_MS = 10000;
  // Anchor health looks at the last this many range reports that name the anchor.
  const ANCHOR_WINDOW = 50;
  // Share of those reports replaced or gated from which an anchor is flagged "NLOS".
  const ANCHOR_NLOS_SHARE = 0.3;
  // A gateway not heard from for this long is "stale".
  const GATEWAY_STALE_S = 15;
  // Estimates kept per tag for its trail; drawn: the last TRAIL_SHORT, or all with
  // "long trails" on.
  const TRAIL_POINTS = 40;
  const TRAIL_SHORT = 6;
  const MAX_BACKOFF_MS = 15000;
  // The badge says "behind" when even the freshest estimate of the last second is this much
  // older (on the browser's clock, less the smallest age seen: clocks may disagree) than the
  // freshest ones usually are; "dropping" for this long after the server said it dropped
  // messages for the page.
  const BEHIND_S = 2;
  const DROPPING_MS = 30000;
  // Rows of the virtualised tag list, CSS pixels (a tap target: at least 32).
  const ROW_H = 34;

  // ---------------------------------------------------------------------------------------
  // State

  const state = {
    anchors: new Map(), // id -> {id, x, y, z, ranging}
    anchorStats: new Map(), // id -> {lastHeardMs, fates: []}
    tags: new Map(), // id -> tag record (see tagRecord)
    gateways: [],
    floorplan: null, // {url, bounds:[xmin,ymin,xmax,ymax], source}
    geometry: null, // {grid, url, lo, hi}
    selected: null,
    follow: false,
    conn: "connecting",
    lagged: 0,
    laggedAtMs: -Infinity,
    // How far behind the page is (s): see BEHIND_S.
    behindS: 0,
    mode: "live",
    // The map and the list show the tags that pass these ("" = any).
    filter: { status: "", kind: "", group: "" },
    // What the token may do, from the API's `X-Belfry-Access` header: "read", "admin",
    // "open" (no tokens configured), or null before the first answer.
    access: null,
  };
  // The zones layer and the events panel (zones.js), created before the first render.
  let zones = null;
  const view = { cx: 0, cy: 0, k: 40, w: 0, h: 0, userMoved: false };
  // Playback: `tags` the played-back ids, `tracks` id -> stored rows, `recs` one record per
  // played-back tag at the cursor (what the map, the list and the detail show); `tag` and
  // `rows` are the first tag's (one-tag playback as before).
  const history = {
    tag: null, tags: [], tracks: new Map(), recs: [], rows: [], t0: 0, t1: 0, cur: 0,
    playing: false, speed: 5, from: 0, to: 0,
  };
  // Figures for the browser benchmark and the console (`belfry.perf`): nothing depends on them.
  const perf = {
    msgs: 0, estimates: 0, older: 0, frames: 0, draws: 0, drawMs: 0,
    frameStamps: new Float64Array(4096), frameN: 0,
    // Age of each estimate (browser clock minus its `t`) when a frame first drew it; its age
    // when the page handled its message; the time from that to the frame (the page's part).
    lag: new Float64Array(1 << 18), lagN: 0,
    recvAge: new Float64Array(1 << 18), recvN: 0,
    pageLag: new Float64Array(1 << 18), pageN: 0,
    clicks: [], longTaskMs: 0, since: performance.now(),
  };
  // Set whenever what the canvas shows changed; the next frame draws, the others do nothing.
  let dirty = true;
  // Tags whose marker is gliding to its latest estimate.
  const animating = new Set();
  // The live records that pass the filter, sorted by id; rebuilt when `filterDirty`.
  let visible = [];
  let filterDirty = true;
  let world = { xmin: 0, ymin: 0, xmax: 10, ymax: 10 };

  const $ = (id) => document.getElementById(id);
  const svgEl = (name, attrs, parent) => {
    const el = document.createElementNS(SVG_NS, name);
    for (const [k, v] of Object.entries(attrs || {})) el.setAttribute(k, v);
    if (parent) parent.appendChild(el);
    return el;
  };
  // SVG elements have no `hidden` property: `display="none"` is their way.
  const showSvg = (el, on) => (on ? el.removeAttribute("display") : el.setAttribute("display", "none"));
  const fmt = (v, d = 2) => (Number.isFinite(v) ? v.toFixed(d) : "–");
  const nowS = () => Date.now() / 1000;

  // ---------------------------------------------------------------------------------------
  // Token and API

  class AuthError extends Error {}

  function takeTokenFromUrl() {
    const url = new URL(location.href);
    const t = url.searchParams.get("token");
    if (t) {
      sessionStorage.setItem(TOKEN_KEY, t);
      // Out of the address bar (and so out of screenshots and the browser history).
      url.searchParams.delete("token");
      window.history.replaceState(null, "", url.pathname + url.search + url.hash);
    }
  }
  const token = () => sessionStorage.getItem(TOKEN_KEY) || "";

  async function api(path, opts = {}) {
    const headers = Object.assign({}, opts.headers || {});
    const t = token();
    if (t) headers.Authorization = `Bearer ${t}`;
    const resp = await fetch(path, { method: opts.method || "GET", headers, body: opts.body });
    const access = resp.headers.get("x-belfry-access");
    if (access && access !== state.access) {
      state.access = access;
      if (zones) zones.setAccess(access);
    }
    if (resp.status === 401) {
      askForToken(Boolean(t));
      throw new AuthError("token needed");
    }
    return resp;
  }

  async function apiJson(path) {
    const resp = await api(path);
    if (!resp.ok) throw new Error(`${path}: ${resp.status} ${await errorText(resp)}`);
    return resp.json();
  }

  async function errorText(resp) {
    try { return (await resp.json()).error || ""; } catch (_) { return ""; }
  }

  let asking = false;
  function askForToken(refused) {
    if (asking) return;
    asking = true;
    stopStream();
    $("token-error").hidden = !refused;
    $("token-dialog").hidden = false;
    $("token-input").value = "";
    $("token-input").focus();
  }

  $("token-form").addEventListener("submit", (e) => {
    e.preventDefault();
    const t = $("token-input").value.trim();
    if (!t) return;
    sessionStorage.setItem(TOKEN_KEY, t);
    $("token-dialog").hidden = true;
    asking = false;
    start();
  });

  // Runs a task of the page; an AuthError has been handled (the prompt is up), anything else
  // is reported in the status line, never left as an unhandled rejection.
  function run(what, promise) {
    return promise.catch((e) => {
      if (e instanceof AuthError) return;
      showStatus(`${what}: ${e.message}`);
    });
  }
  function showStatus(text) {
    $("history-status").textContent = text;
  }

  // ---------------------------------------------------------------------------------------
  // Loading

  async function loadAnchors() {
    const list = await apiJson("/api/v1/anchors");
    state.anchors.clear();
    for (const a of list) {
      state.anchors.set(a.id, { id: a.id, x: a.position[0], y: a.position[1], z: a.position[2], ranging: a.ranging });
    }
    computeWorld();
    renderStatic();
  }

  // The floor plan is polled (an upload shows up without a reload); the ETag makes an
  // unchanged one a bodiless 304.
  let floorplanEtag = null;
  async function loadFloorplan() {
    // optional=true: "none" is a 204, not a 404 the browser would log as an error.
    const headers = floorplanEtag ? { "If-None-Match": floorplanEtag } : {};
    const resp = await api("/api/v1/floorplan?optional=true", { headers });
    if (resp.status === 304) return;
    floorplanEtag = resp.headers.get("etag");
    if (resp.status === 204 || resp.status === 404) { if (state.floorplan) setFloorplan(null); return; }
    if (!resp.ok) throw new Error(`floor plan: ${resp.status} ${await errorText(resp)}`);
    const bounds = (resp.headers.get("x-belfry-bounds") || "").split(",").map(Number);
    if (bounds.length !== 4 || bounds.some((v) => !Number.isFinite(v))) throw new Error("floor plan without bounds");
    const blob = await resp.blob();
    setFloorplan({ url: URL.createObjectURL(blob), bounds, source: resp.headers.get("x-belfry-floorplan-source") });
  }
  function setFloorplan(fp) {
    if (state.floorplan) URL.revokeObjectURL(state.floorplan.url);
    state.floorplan = fp;
    computeWorld();
    renderStatic();
  }

  // Links of every tag are readable for a room, a web of lines for a hall: past this many
  // tags the page starts with the selected tag's links only (the checkbox still says all).
  const ALL_LINKS_UP_TO = 12;
  let linksDefaulted = false;
  async function loadTags() {
    const list = await apiJson("/api/v1/tags");
    if (!linksDefaulted) {
      linksDefaulted = true;
      if (list.length > ALL_LINKS_UP_TO) $("toggle-links").checked = false;
    }
    for (const s of list) {
      const rec = tagRecord(s.id);
      // The registry's entry (name, kind, group, colour), when the tag has one.
      rec.info = { name: s.name, kind: s.kind, group: s.group, colour: s.colour };
      // A summary never overrides a newer streamed estimate; it does carry the server's
      // verdict "lost" for a tag that fell silent (judged by the server's clock).
      const newer = !rec.est || s.t > rec.est.t;
      if (newer) {
        rec.est = { tag: s.id, t: s.t, x: s.x, y: s.y, z: s.z, cov: null, ranges: [], status: s.status };
        rec.ellipse = null;
        moveTag(rec, s.x, s.y, false);
      }
      if (newer || s.t === rec.est.t || s.status === "lost") setStatus(rec, s.status);
    }
    filterDirty = true;
    dirty = true;
    renderFilterOptions();
    renderSummary();
    // Full estimates (covariance, ranges) for a first picture; the stream brings the rest.
    const few = list.filter((s) => !state.tags.get(s.id).est.cov).slice(0, 50);
    await Promise.all(few.map(async (s) => {
      const resp = await api(`/api/v1/tags/${encodeURIComponent(s.id)}/position`);
      if (!resp.ok) return;
      const p = await resp.json();
      if (p.cov) onEstimate(p, false);
    }));
    renderTagList();
    if (zones) zones.tagsChanged();
  }

  async function loadGateways() {
    state.gateways = await apiJson("/api/v1/gateways");
    renderGatewayList();
  }

  // The worst-case position error of the current layout over the floor, at most ~10,000
  // cells (the endpoint allows 40,000): step chosen from the area.
  async function loadGeometry() {
    const w = world.xmax - world.xmin;
    const h = world.ymax - world.ymin;
    const step = Math.max(0.1, Math.ceil(Math.sqrt((w * h) / 10000) * 20) / 20);
    const b = [world.xmin, world.ymin, world.xmax, world.ymax].map((v) => v.toFixed(3)).join(",");
    const grid = await apiJson(`/api/v1/geometry/grid?step=${step}&bounds=${b}`);
    state.geometry = geometryImage(grid);
    renderStatic();
  }

  // The heat map's colours are absolute: the same error is the same colour on any layout
  // and floor. A log scale from GEO_LO_M (green) through 1 m (yellow) to GEO_HI_M (red).
  const GEO_LO_M = 0.1;
  const GEO_HI_M = 10;
  function geoFraction(v) {
    return Math.log(v / GEO_LO_M) / Math.log(GEO_HI_M / GEO_LO_M);
  }

  function geometryImage(grid) {
    const canvas = document.createElement("canvas");
    canvas.width = grid.nx;
    canvas.height = grid.ny;
    const ctx = canvas.getContext("2d");
    const img = ctx.createImageData(grid.nx, grid.ny);
    for (let j = 0; j < grid.ny; j++) {
      for (let i = 0; i < grid.nx; i++) {
        const v = grid.max_position_error_m[j * grid.nx + i];
        // Row j is y = ymin + j*step: image rows run top (ymax) to bottom.
        const o = ((grid.ny - 1 - j) * grid.nx + i) * 4;
        if (v === null || !Number.isFinite(v)) { img.data[o + 3] = 0; continue; }
        const [r, g, bl] = colourScale(geoFraction(v));
        img.data[o] = r; img.data[o + 1] = g; img.data[o + 2] = bl; img.data[o + 3] = 255;
      }
    }
    ctx.putImageData(img, 0, 0);
    drawScale(GEO_LO_M, GEO_HI_M);
    return { grid, url: canvas.toDataURL("image/png"), lo: GEO_LO_M, hi: GEO_HI_M };
  }

  // Green (small error) -> yellow -> red (large), clamped.
  function colourScale(f) {
    const stops = [[0, [26, 152, 80]], [0.5, [254, 224, 139]], [1, [215, 48, 39]]];
    const x = Math.min(1, Math.max(0, f));
    for (let s = 1; s < stops.length; s++) {
      if (x <= stops[s][0]) {
        const [x0, c0] = stops[s - 1];
        const [x1, c1] = stops[s];
        const u = (x - x0) / (x1 - x0);
        return c0.map((c, i) => Math.round(c + (c1[i] - c) * u));
      }
    }
    return stops[stops.length - 1][1];
  }
  function drawScale(lo, hi) {
    const c = $("geometry-scale");
    const ctx = c.getContext("2d");
    for (let x = 0; x < c.width; x++) {
      const [r, g, b] = colourScale(x / (c.width - 1));
      ctx.fillStyle = `rgb(${r},${g},${b})`;
      ctx.fillRect(x, 0, 1, c.height);
    }
    $("geometry-lo").textContent = `≤ ${lo} m`;
    $("geometry-mid").textContent = `${Math.sqrt(lo * hi)} m`;
    $("geometry-hi").textContent = `≥ ${hi} m`;
  }

  // ---------------------------------------------------------------------------------------
  // Presence: where the tags of a period spent their time, from their stored positions.
  // Each stored row counts the time until the tag's next row (at most PRESENCE_GAP_S: a
  // silent tag is not assumed to have stayed put) in the cell of the row's position; cells
  // of a step chosen for at most about 10,000 over the facility. Shown as an image under the
  // grid, from clear (no time) through light to dark purple (the 95th percentile of the
  // non-empty cells and more; one long stay would wash out the rest).
  const PRESENCE_GAP_S = 5;
  let presence = null;
  function presenceGrid(tracks) {
    const w = world.xmax - world.xmin;
    const h = world.ymax - world.ymin;
    const step = Math.max(0.1, Math.ceil(Math.sqrt((w * h) / 10000) * 20) / 20);
    const nx = Math.ceil(w / step);
    const ny = Math.ceil(h / step);
    const cells = new Float64Array(nx * ny);
    let total = 0;
    for (const rows of tracks) {
      for (let i = 0; i + 1 < rows.length; i++) {
        const dt = Math.min(PRESENCE_GAP_S, rows[i + 1].t - rows[i].t);
        const ix = Math.floor((rows[i].x - world.xmin) / step);
        const iy = Math.floor((rows[i].y - world.ymin) / step);
        if (ix < 0 || iy < 0 || ix >= nx || iy >= ny || !(dt > 0)) continue;
        cells[iy * nx + ix] += dt;
        total += dt;
      }
    }
    const vals = Array.from(cells).filter((v) => v > 0).sort((a, b) => a - b);
    const hi = vals.length ? Math.max(vals[Math.floor(0.95 * (vals.length - 1))], 1e-3) : 1;
    const canvas = document.createElement("canvas");
    canvas.width = nx;
    canvas.height = ny;
    const ctx = canvas.getContext("2d");
    const img = ctx.createImageData(nx, ny);
    for (let j = 0; j < ny; j++) {
      for (let i = 0; i < nx; i++) {
        const v = cells[j * nx + i];
        if (!(v > 0)) continue;
        const [r, g, b, a] = presenceColour(v / hi);
        const o = ((ny - 1 - j) * nx + i) * 4;
        img.data[o] = r; img.data[o + 1] = g; img.data[o + 2] = b; img.data[o + 3] = a;
      }
    }
    ctx.putImageData(img, 0, 0);
    const sc = $("presence-scale").getContext("2d");
    for (let x = 0; x < 180; x++) {
      const [r, g, b, a] = presenceColour(x / 179);
      sc.clearRect(x, 0, 1, 10);
      sc.fillStyle = `rgba(${r},${g},${b},${a / 255})`;
      sc.fillRect(x, 0, 1, 10);
    }
    $("presence-cell").textContent = `${fmt(step)} m cell`;
    $("presence-hi").textContent = `≥ ${fmt(hi, 1)} s`;
    return { xmin: world.xmin, ymin: world.ymin, step, nx, ny, cells, total, hi, url: canvas.toDataURL("image/png") };
  }
  function presenceColour(f) {
    const x = Math.min(1, Math.max(0, f));
    return [Math.round(230 - 140 * x), Math.round(200 - 180 * x), Math.round(250 - 100 * x), Math.round(90 + 150 * x)];
  }
  async function loadPresence() {
    let tracks;
    if (history.tags.length) {
      tracks = history.tags.map((t) => history.tracks.get(t));
    } else {
      const tags = pickedTags();
      if (!tags.length) throw new Error("pick a tag");
      showStatus("loading the period…");
      const m = await fetchTracks(tags, fromLocalInput($("history-from").value), fromLocalInput($("history-to").value), "json");
      tracks = [...m.values()];
    }
    presence = presenceGrid(tracks);
    showStatus(`presence: ${fmt(presence.total, 0)} s of ${tracks.length} tags`);
    renderStatic();
  }
  $("toggle-presence").addEventListener("change", (e) => {
    if (e.target.checked) run("presence", loadPresence());
    else { presence = null; renderStatic(); }
  });
  // The cell of (x, y) and its time, for the tests.
  function presenceAt(x, y) {
    if (!presence) return null;
    const ix = Math.floor((x - presence.xmin) / presence.step);
    const iy = Math.floor((y - presence.ymin) / presence.step);
    return { s: presence.cells[iy * presence.nx + ix], total: presence.total, step: presence.step };
  }

  // ---------------------------------------------------------------------------------------
  // Live stream

  let ws = null;
  let backoffMs = 500;
  let reconnectTimer = null;

  function connectStream() {
    stopStream();
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    const t = token();
    // Every event too (`{"type":"event"}`), for the events panel and the zone counts.
    const url = `${proto}//${location.host}/api/v1/stream?events=all${t ? `&token=${encodeURIComponent(t)}` : ""}`;
    const sock = new WebSocket(url);
    ws = sock;
    let opened = false;
    sock.onopen = () => {
      opened = true;
      backoffMs = 500;
      setConn("live");
      // Whatever happened while we were away: the list has the latest of every tag, the
      // events API the events.
      run("tags", loadTags());
      zones.streamOpened();
    };
    sock.onmessage = (m) => handleMessage(m.data);
    sock.onclose = () => {
      if (ws !== sock) return; // replaced on purpose
      ws = null;
      setConn("reconnecting");
      // A refused upgrade looks the same as a network error: ask the REST API why.
      if (!opened) run("stream", api("/api/v1/tags").then(() => undefined));
      const delay = backoffMs * (0.75 + Math.random() * 0.5);
      backoffMs = Math.min(backoffMs * 2, MAX_BACKOFF_MS);
      reconnectTimer = setTimeout(() => { reconnectTimer = null; if (!asking) connectStream(); }, delay);
    };
  }
  // One message of the stream: an estimate, an event or a notice.
  function handleMessage(data) {
    perf.msgs += 1;
    let msg;
    try { msg = JSON.parse(data); } catch (_) { return; }
    if (msg.type) {
      if (msg.type === "event") zones.onEvent(msg);
      if (msg.type === "lagged") {
        state.lagged += msg.dropped || 0;
        state.laggedAtMs = Date.now();
        zones.lagged();
        updateBadge();
      }
      return; // notices of other types: ignored, as the API asks
    }
    onEstimate(msg, true);
  }
  function stopStream() {
    if (reconnectTimer) { clearTimeout(reconnectTimer); reconnectTimer = null; }
    if (ws) { const s = ws; ws = null; s.close(); }
  }
  function setConn(c) {
    state.conn = c;
    updateBadge();
  }
  // The badge says what the map shows: "playback" during playback; else the stream's state,
  // "dropping" while the server drops messages for the page, "behind" when what arrives is
  // late (BEHIND_S).
  function updateBadge() {
    const el = $("conn-status");
    let st = state.conn;
    let text = state.conn;
    if (state.mode === "history") {
      st = "playback";
      text = "playback";
    } else if (state.conn === "live") {
      if (Date.now() - state.laggedAtMs < DROPPING_MS) {
        st = "dropping";
        text = `dropping (${state.lagged} dropped)`;
      } else if (state.behindS > BEHIND_S) {
        st = "behind";
        text = `behind ${fmt(state.behindS, 1)} s`;
      } else if (state.lagged) {
        text = `live (${state.lagged} dropped)`;
      }
    }
    if (el.dataset.state !== st) el.dataset.state = st;
    if (el.textContent !== text) el.textContent = text;
  }

  // Lateness: per second of the browser's clock the smallest age (now - t) of the estimates
  // received; the page is behind by how much that exceeds the smallest seen in the last
  // 5 minutes (the clocks of the gateways and of the browser need not agree).
  const lateness = { windowStart: 0, windowMin: Infinity, mins: [] };
  function noteAge(ageS, nowMs) {
    if (nowMs - lateness.windowStart >= 1000) {
      if (Number.isFinite(lateness.windowMin)) {
        lateness.mins.push(lateness.windowMin);
        if (lateness.mins.length > 300) lateness.mins.shift();
        const base = Math.min(...lateness.mins);
        state.behindS = Math.max(0, lateness.windowMin - base);
        updateBadge();
      }
      lateness.windowStart = nowMs;
      lateness.windowMin = Infinity;
    }
    if (ageS < lateness.windowMin) lateness.windowMin = ageS;
  }

  function tagRecord(id) {
    let rec = state.tags.get(id);
    if (!rec) {
      rec = {
        id, est: null, status: "ok", receivedMs: 0, interval: 500, ellipse: null,
        from: null, to: null, animStart: 0, animDur: 0, shown: null, trail: [], drawnT: null,
        // What the last frame drew (map.js): screen pixels, marker or cluster, its label.
        px: 0, py: 0, drawnAs: null, labelShown: false,
      };
      state.tags.set(id, rec);
      filterDirty = true;
    }
    return rec;
  }

  // A tag first heard on the stream: the tag list (with its registry name) soon, not at the
  // next 10 s refresh.
  let tagsSoon = null;
  function loadTagsSoon() {
    if (tagsSoon) return;
    tagsSoon = setTimeout(() => { tagsSoon = null; if (!asking) run("tags", loadTags()); }, 1000);
  }

  function onEstimate(msg, live) {
    if (live && !state.tags.has(msg.tag)) loadTagsSoon();
    const rec = tagRecord(msg.tag);
    // Never an older position over a newer one, whatever the message carries: estimates of a
    // tag are compared by their time `t`. The same `t` again is taken only when it brings
    // what the one shown lacks (the covariance and ranges a summary of GET /api/v1/tags has
    // not).
    if (rec.est && (msg.t < rec.est.t || (msg.t === rec.est.t && (rec.est.cov || !msg.cov)))) {
      perf.older += 1;
      return;
    }
    perf.estimates += 1;
    const now = performance.now();
    if (live) {
      const age = Date.now() / 1000 - msg.t;
      noteAge(age, Date.now());
      perf.recvAge[perf.recvN % perf.recvAge.length] = age;
      perf.recvN += 1;
    }
    if (rec.receivedMs) rec.interval = now - rec.receivedMs;
    rec.receivedMs = now;
    rec.est = msg;
    rec.ellipse = ellipse95(msg.cov);
    setStatus(rec, msg.status);
    moveTag(rec, msg.x, msg.y, true);
    // Live: heard now. A first picture (the REST position at load): heard at the estimate's
    // time, on the browser's clock as far as the two clocks agree.
    const heardMs = live ? Date.now() : Math.min(Date.now(), msg.t * 1000);
    for (const r of msg.ranges || []) noteRange(r, heardMs);
    if (state.selected === msg.tag) renderDetailSoon();
  }
  function setStatus(rec, status) {
    if (rec.status === status) return;
    rec.status = status;
    if (state.filter.status) filterDirty = true;
    dirty = true;
  }

  // Moving from where the marker is now to the new estimate over about the time between
  // estimates (so it keeps moving at the tag's pace), at most 1 s.
  function moveTag(rec, x, y, animate) {
    const now = performance.now();
    if (!rec.shown || !animate) {
      rec.shown = { x, y };
      rec.from = { x, y };
      rec.animDur = 0;
      animating.delete(rec);
    } else {
      rec.from = { x: rec.shown.x, y: rec.shown.y };
      rec.animDur = Math.min(1000, Math.max(100, rec.interval));
      animating.add(rec);
    }
    rec.to = { x, y };
    rec.animStart = now;
    rec.trail.push({ x, y });
    if (rec.trail.length > TRAIL_POINTS) rec.trail.shift();
    dirty = true;
  }

  // Anchor health from the stream: when a range report last named the anchor (browser
  // clock, at reception), and which share of its last ANCHOR_WINDOW reports were replaced
  // (ETOA: NLOS suspected) or refused by the gate.
  function noteRange(r, heardMs) {
    let s = state.anchorStats.get(r.anchor);
    if (!s) { s = { lastHeardMs: 0, fates: [] }; state.anchorStats.set(r.anchor, s); }
    s.lastHeardMs = Math.max(s.lastHeardMs, heardMs);
    // A range used as an NLOS measurement (the hypotheses method's posterior >= 1/2) counts
    // as NLOS like one replaced by ETOA.
    s.fates.push(nlosLikely(r) ? "nlos" : r.fate);
    if (s.fates.length > ANCHOR_WINDOW) s.fates.shift();
    renderAnchorsSoon();
  }
  function anchorHealth(id) {
    const s = state.anchorStats.get(id);
    if (!s || !s.lastHeardMs) return { health: "unheard", nlos: 0, gated: 0, ago: null };
    const n = s.fates.length;
    const nlos = s.fates.filter((f) => f === "replaced_nlos" || f === "nlos").length / n;
    const gated = s.fates.filter((f) => f === "gated").length / n;
    const agoMs = Date.now() - s.lastHeardMs;
    let health = "ok";
    if (agoMs > ANCHOR_SILENT_MS) health = "silent";
    else if (nlos + gated >= ANCHOR_NLOS_SHARE) health = "nlos";
    return { health, nlos, gated, ago: agoMs / 1000 };
  }

  // The 95 % ellipse of the x-y block of the covariance (upper triangle
  // [xx, xy, xz, yy, yz, zz], m^2): semi-axes sqrt(chi2 * eigenvalue), angle of the major axis
  // from +x, counter-clockwise, radians.
  function ellipse95(cov) {
    if (!cov) return null;
    const a = cov[0];
    const b = cov[1];
    const d = cov[3];
    if (![a, b, d].every(Number.isFinite)) return null;
    const mean = (a + d) / 2;
    const disc = Math.sqrt(((a - d) / 2) ** 2 + b * b);
    const l1 = Math.max(mean + disc, 0);
    const l2 = Math.max(mean - disc, 0);
    const s = Math.sqrt(CHI2_95_2DOF);
    return { a: s * Math.sqrt(l1), b: s * Math.sqrt(l2), angle: 0.5 * Math.atan2(2 * b, a - d) };
  }

  // ---------------------------------------------------------------------------------------
  // The map: facility metres -> SVG pixels (y up in the facility, down on the screen).

  function computeWorld() {
    const xs = [];
    const ys = [];
    for (const a of state.anchors.values()) { xs.push(a.x); ys.push(a.y); }
    if (state.floorplan) {
      const [x0, y0, x1, y1] = state.floorplan.bounds;
      xs.push(x0, x1); ys.push(y0, y1);
    }
    if (!xs.length) { xs.push(0, 10); ys.push(0, 10); }
    world = { xmin: Math.min(...xs) - 1, ymin: Math.min(...ys) - 1, xmax: Math.max(...xs) + 1, ymax: Math.max(...ys) + 1 };
    if (!view.userMoved) fitView();
  }
  function measure() {
    const r = $("map").getBoundingClientRect();
    view.w = r.width;
    view.h = r.height;
  }
  // Fits the facility beside the legend (bottom right), so no anchor hides under it: the
  // legend's width is kept free on the right, or its height at the bottom, whichever leaves
  // the larger scale.
  function fitView() {
    measure();
    const lg = $("legend").getBoundingClientRect();
    const ww = world.xmax - world.xmin;
    const wh = world.ymax - world.ymin;
    const kSide = Math.min((view.w - lg.width - 12) / ww, view.h / wh);
    const kBelow = Math.min(view.w / ww, (view.h - lg.height - 12) / wh);
    let padR = 0;
    let padB = 0;
    if (kSide >= kBelow) {
      view.k = kSide;
      padR = lg.width + 12;
    } else {
      view.k = kBelow;
      padB = lg.height + 12;
    }
    view.k = Math.max(1e-3, view.k);
    // The world's centre at the centre of what is left free.
    view.cx = (world.xmin + world.xmax) / 2 + padR / (2 * view.k);
    view.cy = (world.ymin + world.ymax) / 2 - padB / (2 * view.k);
  }
  const sx = (x) => view.w / 2 + (x - view.cx) * view.k;
  const sy = (y) => view.h / 2 - (y - view.cy) * view.k;
  const toWorld = (px, py) => ({ x: view.cx + (px - view.w / 2) / view.k, y: view.cy - (py - view.h / 2) / view.k });

  // Layers that change only with the view or the data: floor plan, heat map, grid, anchors.
  function renderStatic() {
    measure();
    const showGeo = Boolean($("toggle-geometry").checked && state.geometry);
    if ($("geometry-legend").hidden === showGeo) {
      // The legend changes size: refit so that it still covers no part of the facility.
      $("geometry-legend").hidden = !showGeo;
      if (!view.userMoved) fitView();
    }
    const fpLayer = $("layer-floorplan");
    fpLayer.replaceChildren();
    if (state.floorplan) {
      const [x0, y0, x1, y1] = state.floorplan.bounds;
      svgEl("image", {
        class: "floorplan-image", href: state.floorplan.url, x: sx(x0), y: sy(y1),
        width: (x1 - x0) * view.k, height: (y1 - y0) * view.k, preserveAspectRatio: "none",
      }, fpLayer);
    }
    const geoLayer = $("layer-geometry");
    geoLayer.replaceChildren();
    if (showGeo) {
      const g = state.geometry.grid;
      // Cell centres are at xmin + i*step: the image reaches half a step beyond them.
      const x0 = g.xmin - g.step / 2;
      const y1 = g.ymin + (g.ny - 0.5) * g.step;
      svgEl("image", {
        class: "geometry-image", href: state.geometry.url, x: sx(x0), y: sy(y1),
        width: g.nx * g.step * view.k, height: g.ny * g.step * view.k, preserveAspectRatio: "none",
      }, geoLayer);
    }
    const presLayer = $("layer-presence");
    presLayer.replaceChildren();
    const showPres = Boolean($("toggle-presence").checked && presence);
    if ($("presence-legend").hidden === showPres) {
      $("presence-legend").hidden = !showPres;
      if (!view.userMoved) fitView();
    }
    if (showPres) {
      const g = presence;
      svgEl("image", {
        class: "presence-image", href: g.url, x: sx(g.xmin), y: sy(g.ymin + g.ny * g.step),
        width: g.nx * g.step * view.k, height: g.ny * g.step * view.k, preserveAspectRatio: "none",
      }, presLayer);
    }
    renderGrid();
    if (zones) zones.render();
    renderAnchors();
    renderScaleBar();
    // The canvas is drawn in the same transform: redraw it in the next frame.
    dirty = true;
  }

  function niceStep(targetM) {
    const p = 10 ** Math.floor(Math.log10(targetM));
    for (const m of [1, 2, 5, 10]) if (m * p >= targetM) return m * p;
    return 10 * p;
  }
  function renderGrid() {
    const layer = $("layer-grid");
    layer.replaceChildren();
    const step = niceStep(80 / view.k);
    const tl = toWorld(0, 0);
    const br = toWorld(view.w, view.h);
    for (let x = Math.ceil(tl.x / step) * step; x <= br.x; x += step) {
      svgEl("line", { class: "grid-line", x1: sx(x), y1: 0, x2: sx(x), y2: view.h }, layer);
      svgEl("text", { class: "grid-label", x: sx(x) + 2, y: view.h - 4 }, layer).textContent = `${+x.toFixed(3)}`;
    }
    for (let y = Math.ceil(br.y / step) * step; y <= tl.y; y += step) {
      svgEl("line", { class: "grid-line", x1: 0, y1: sy(y), x2: view.w, y2: sy(y) }, layer);
      svgEl("text", { class: "grid-label", x: 2, y: sy(y) - 2 }, layer).textContent = `${+y.toFixed(3)}`;
    }
  }
  function renderScaleBar() {
    const layer = $("layer-scale");
    layer.replaceChildren();
    const m = niceStep(100 / view.k);
    const x0 = 16;
    const y0 = view.h - 22;
    svgEl("line", { class: "scale-bar", x1: x0, y1: y0, x2: x0 + m * view.k, y2: y0 }, layer);
    svgEl("text", { class: "scale-label", x: x0, y: y0 - 5 }, layer).textContent = `${m} m`;
  }
  function renderAnchors() {
    const layer = $("layer-anchors");
    layer.replaceChildren();
    for (const a of state.anchors.values()) {
      const h = anchorHealth(a.id);
      const x = sx(a.x);
      const y = sy(a.y);
      const r = 7;
      const m = svgEl("polygon", {
        class: `anchor-marker health-${h.health}`, "data-anchor": a.id, "data-health": h.health,
        points: `${x},${y - r} ${x + r},${y + r * 0.8} ${x - r},${y + r * 0.8}`,
      }, layer);
      svgEl("title", {}, m).textContent = anchorTitle(a, h);
      svgEl("text", { class: "anchor-label", x: x + 9, y: y - 6 }, layer).textContent = a.id;
    }
  }
  function anchorTitle(a, h) {
    const heard = h.ago === null ? "not heard yet" : `last heard ${fmt(h.ago, 0)} s ago`;
    return `${a.id} (${a.ranging}) at ${fmt(a.x)}, ${fmt(a.y)}, ${fmt(a.z)} m; ${heard}; ` +
      `replaced ${Math.round(h.nlos * 100)} %, gated ${Math.round(h.gated * 100)} % of recent ranges`;
  }

  // ---------------------------------------------------------------------------------------
  // The tag layer (map.js draws it on the canvas)

  // Whether a live record passes the filter of the map and the list.
  function passes(rec) {
    const f = state.filter;
    const info = rec.info || {};
    if (f.status && rec.status !== f.status) return false;
    if (f.kind && (info.kind || "") !== (f.kind === "-" ? "" : f.kind)) return false;
    if (f.group && (info.group || "") !== (f.group === "-" ? "" : f.group)) return false;
    return true;
  }
  function visibleLive() {
    if (filterDirty) {
      filterDirty = false;
      visible = [...state.tags.values()].filter((r) => r.to && passes(r));
      visible.sort((p, q) => (p.id < q.id ? -1 : p.id > q.id ? 1 : 0));
      listDirty = true;
    }
    return visible;
  }
  // What the map, the list and the detail show now: live records, or those of the playback.
  const shownRecs = () => (state.mode === "live" ? visibleLive() : history.recs);
  function shownRec(id) {
    if (state.mode === "live") return state.tags.get(id) || null;
    return history.recs.find((r) => r.id === id) || null;
  }

  function drawNow() {
    const t0 = performance.now();
    const recs = shownRecs();
    const allLinks = $("toggle-links").checked;
    tagMap.draw(recs, {
      selected: state.selected,
      linksFor: (rec) => allLinks || state.selected === rec.id,
      trailPoints: $("toggle-trails").checked ? TRAIL_POINTS : TRAIL_SHORT,
      anchors: state.anchors,
    });
    perf.draws += 1;
    perf.drawMs += performance.now() - t0;
    if (state.mode !== "live") return;
    // The age of each estimate when it is first drawn (the benchmark's "behind the stream").
    const wall = Date.now() / 1000;
    const mono = performance.now();
    for (const rec of recs) {
      if (rec.est && rec.drawnT !== rec.est.t) {
        rec.drawnT = rec.est.t;
        perf.lag[perf.lagN % perf.lag.length] = wall - rec.est.t;
        perf.lagN += 1;
        perf.pageLag[perf.pageN % perf.pageLag.length] = (mono - rec.receivedMs) / 1000;
        perf.pageN += 1;
      }
    }
  }

  // What the last frame drew, in CSS pixels of the page and metres (for the browser tests
  // and the console): markers by tag (`id@history` in playback), clusters, labels, links.
  function drawn() {
    const r = $("map-canvas").getBoundingClientRect();
    const out = { markers: {}, clusters: [], labels: {}, links: tagMap.last.links.slice(), frame: tagMap.last.frame, k: tagMap.last.k };
    for (const rec of tagMap.last.markers) {
      const key = rec.history ? `${rec.id}@history` : rec.id;
      const est = rec.drawnEst;
      out.markers[key] = {
        c: [r.left + rec.px, r.top + rec.py], px: rec.px, py: rec.py, x: rec.drawnX, y: rec.drawnY,
        tx: est ? est.x : rec.drawnX, ty: est ? est.y : rec.drawnY,
        t: est ? est.t : null, rowT: rec.history && est ? est.t : null,
        status: rec.drawnStatus, fill: rec.drawnFill, shape: rec.drawnShape,
        painted: tagMap.pixel(rec.px, rec.py),
        ellipse: rec.drawnEllipse ? { a: rec.drawnEllipse.a, b: rec.drawnEllipse.b, angle: rec.drawnEllipse.angle, rx: rec.ellipseRx } : null,
        trail: rec.drawnTrail || 0,
      };
      out.labels[key] = { shown: rec.labelShown, text: rec.labelText, rect: [rec.lx, rec.ly, rec.lw, rec.lh] };
    }
    for (const c of tagMap.last.clusters) {
      out.clusters.push({ c: [r.left + c.px, r.top + c.py], px: c.px, py: c.py, r: c.r, n: c.n, worst: c.worst, ids: c.ids });
    }
    return out;
  }

  // Whether the tracker believes a used range was NLOS (`nlos_probability`, reported by the
  // hypotheses method): it entered the filter less its expected excess.
  function nlosLikely(r) {
    return r.fate === "used" && typeof r.nlos_probability === "number" && r.nlos_probability >= 0.5;
  }

  // ---------------------------------------------------------------------------------------
  // Side panel

  // The tag list is virtualised: only the rows in or near the panel's visible part are in
  // the page (a few dozen of thousands), positioned in a list as tall as all of them; the
  // panel is the one scroll area. The rows are refreshed every second and when the list
  // changes (a search, a filter, new tags, the selection, playback), never per estimate.
  let listDirty = true;
  let listIds = [];
  let listTotal = 0;
  function listSource() {
    return state.mode === "live" ? visibleLive() : history.recs;
  }
  function rebuildList() {
    const q = $("tag-search").value.trim().toLowerCase();
    const src = listSource();
    listTotal = state.mode === "live" ? state.tags.size : history.recs.length;
    listIds = [];
    for (const rec of src) {
      const nm = (rec.info && rec.info.name) || "";
      if (q && !rec.id.toLowerCase().includes(q) && !nm.toLowerCase().includes(q)) continue;
      listIds.push(rec.id);
    }
    const filtered = q || (state.mode === "live" && (state.filter.status || state.filter.kind || state.filter.group));
    $("tag-count").textContent = filtered ? `${listIds.length} of ${listTotal}` : `${listTotal}`;
    $("tag-list").style.height = `${listIds.length * ROW_H}px`;
  }
  function renderTagList() {
    rebuildList();
    listDirty = false;
    renderListWindow();
    renderHistoryTags();
  }
  function renderListWindow() {
    const ul = $("tag-list");
    const panel = $("panel");
    const pr = panel.getBoundingClientRect();
    const ur = ul.getBoundingClientRect();
    // Rows from the panel's top edge to its bottom edge, plus a margin each side.
    const top = Math.max(0, pr.top - ur.top);
    const height = pr.height || window.innerHeight;
    const first = Math.max(0, Math.floor(top / ROW_H) - 5);
    const last = Math.min(listIds.length, Math.ceil((top + height) / ROW_H) + 5);
    const n = Math.max(0, last - first);
    while (ul.children.length > n) ul.lastChild.remove();
    while (ul.children.length < n) ul.appendChild(listRow());
    for (let i = 0; i < n; i++) fillRow(ul.children[i], first + i);
  }
  function listRow() {
    const li = document.createElement("li");
    const name = document.createElement("span");
    name.className = "name";
    const badge = document.createElement("span");
    const info = document.createElement("span");
    info.className = "info";
    li.append(name, badge, info);
    return li;
  }
  const setText = (el, text) => { if (el.textContent !== text) el.textContent = text; };
  function fillRow(li, i) {
    const id = listIds[i];
    const rec = shownRec(id);
    if (!rec) return;
    const est = rec.est;
    const status = (rec.history ? est && est.status : rec.status) || "ok";
    if (li.dataset.tag !== id) li.dataset.tag = id;
    li.style.top = `${i * ROW_H}px`;
    li.classList.toggle("selected", state.selected === id);
    const [name, badge, info] = li.children;
    const nm = rec.info && rec.info.name;
    setText(name, nm ? `${nm} (${id})` : id);
    name.style.borderLeft = rec.info && rec.info.colour ? `4px solid ${rec.info.colour}` : "";
    const cls = `badge status-${status}`;
    if (badge.className !== cls) badge.className = cls;
    badge.dataset.status = status;
    setText(badge, status.replace("_", " "));
    if (!est) { setText(info, rec.history ? "not yet" : ""); return; }
    const when = rec.history ? `at ${timeOfDay(est.t)}` : ago(est.t);
    const pos = rec.history ? rec.shown : est;
    setText(info, `${when} · ${fmt(pos.x, 1)}, ${fmt(pos.y, 1)} m`);
  }
  $("tag-list").addEventListener("click", (e) => {
    const li = e.target.closest && e.target.closest("li[data-tag]");
    if (li) select(li.dataset.tag, true, e.timeStamp);
  });
  let scrollPending = false;
  $("panel").addEventListener("scroll", () => {
    if (scrollPending) return;
    scrollPending = true;
    requestAnimationFrame(() => { scrollPending = false; renderListWindow(); });
  }, { passive: true });

  function ago(t) {
    const s = Math.max(0, nowS() - t);
    if (s < 90) return `${s.toFixed(0)} s ago`;
    if (s < 5400) return `${(s / 60).toFixed(0)} min ago`;
    return `${(s / 3600).toFixed(1)} h ago`;
  }

  // The status summary of the header: how many tags of each status, over every tag (live:
  // as GET /api/v1/tags and the stream say) or every played-back tag at the cursor.
  const STATUSES = ["ok", "dead_reckoning", "degraded", "lost"];
  const STATUS_SHORT = { ok: "ok", dead_reckoning: "DR", degraded: "degraded", lost: "lost" };
  function renderSummary() {
    const counts = { ok: 0, dead_reckoning: 0, degraded: 0, lost: 0 };
    let n = 0;
    if (state.mode === "live") {
      for (const rec of state.tags.values()) if (rec.est) { counts[rec.status] = (counts[rec.status] || 0) + 1; n += 1; }
    } else {
      for (const rec of history.recs) if (rec.est) { counts[rec.est.status] = (counts[rec.est.status] || 0) + 1; n += 1; }
    }
    const el = $("summary");
    el.dataset.total = n;
    setText($("summary-total"), `${n} tags`);
    for (const s of STATUSES) {
      const b = el.querySelector(`[data-status="${s}"]`);
      b.dataset.count = counts[s];
      b.hidden = counts[s] === 0 && s !== "ok" && s !== "lost";
      setText(b, `${counts[s]} ${STATUS_SHORT[s]}`);
      b.classList.toggle("active", state.filter.status === s);
    }
  }

  // The clock of the header: the time of what the map shows (now, or the playback's
  // cursor) in the browser's time zone, named.
  const clockFmt = new Intl.DateTimeFormat(undefined, { hour: "2-digit", minute: "2-digit", second: "2-digit", hourCycle: "h23", timeZoneName: "short" });
  const dayFmt = new Intl.DateTimeFormat(undefined, { hour: "2-digit", minute: "2-digit", second: "2-digit", hourCycle: "h23" });
  const timeZone = Intl.DateTimeFormat().resolvedOptions().timeZone || "";
  const timeOfDay = (t) => dayFmt.format(new Date(t * 1000));
  let clockShown = "";
  function renderClock() {
    const t = state.mode === "live" ? nowS() : history.cur;
    const text = clockFmt.format(new Date(t * 1000));
    if (`${text}|${state.mode}` === clockShown) return;
    clockShown = `${text}|${state.mode}`;
    const el = $("clock");
    el.dataset.t = String(Math.floor(t));
    el.dataset.tz = timeZone;
    el.dataset.mode = state.mode;
    el.textContent = text;
    el.title = `${state.mode === "live" ? "Now" : "Playback time"}, time zone ${timeZone}`;
  }

  // Filters: the kinds and groups of the registry (GET /api/v1/tags), "-" for none.
  function renderFilterOptions() {
    const kinds = new Set();
    const groups = new Set();
    for (const rec of state.tags.values()) {
      const info = rec.info || {};
      kinds.add(info.kind || "-");
      groups.add(info.group || "-");
    }
    renderKindsLegend(kinds);
    for (const [id, set, none] of [["filter-kind", kinds, "no kind"], ["filter-group", groups, "no group"]]) {
      const sel = $(id);
      const want = ["", ...[...set].sort()];
      const have = [...sel.options].map((o) => o.value);
      if (want.join("\n") === have.join("\n")) continue;
      const cur = sel.value;
      sel.replaceChildren();
      for (const v of want) {
        const o = document.createElement("option");
        o.value = v;
        o.textContent = v === "" ? (id === "filter-kind" ? "any kind" : "any group") : v === "-" ? none : v;
        sel.appendChild(o);
      }
      sel.value = want.includes(cur) ? cur : "";
    }
  }
  // The legend's shapes of the kinds present (map.js picks them).
  const SHAPE_POINTS = {
    square: "2,2 10,2 10,10 2,10", diamond: "6,0 12,6 6,12 0,6", triangle: "6,0 12,11 0,11",
    hexagon: "12,6 9,11.2 3,11.2 0,6 3,0.8 9,0.8",
  };
  function renderKindsLegend(kinds) {
    const el = $("kinds-legend");
    const list = [...kinds].filter((k) => k !== "-").sort();
    const key = list.join("\n");
    if (el.dataset.kinds === key) return;
    el.dataset.kinds = key;
    el.replaceChildren();
    el.hidden = !list.length;
    if (!list.length) return;
    el.append("kinds:");
    for (const k of list) {
      const shape = tagMap.shapeOf(k);
      const svg = svgEl("svg", { width: 12, height: 12, "data-kind": k, "data-shape": shape });
      if (shape === "circle") svgEl("circle", { cx: 6, cy: 6, r: 5, class: "kind-shape" }, svg);
      else svgEl("polygon", { points: SHAPE_POINTS[shape], class: "kind-shape" }, svg);
      el.append(svg, ` ${k} `);
    }
    if (!view.userMoved) fitView();
  }
  function setFilter(key, value) {
    state.filter[key] = value;
    const sel = $(`filter-${key}`);
    if (sel.value !== value) sel.value = value;
    filterDirty = true;
    dirty = true;
    renderTagList();
    renderSummary();
  }
  for (const key of ["status", "kind", "group"]) {
    $(`filter-${key}`).addEventListener("change", (e) => setFilter(key, e.target.value));
  }
  $("summary").addEventListener("click", (e) => {
    const b = e.target.closest && e.target.closest("[data-status]");
    if (b) setFilter("status", state.filter.status === b.dataset.status ? "" : b.dataset.status);
  });

  // `stamp`: the event's time (performance.now() clock), to time the answer (belfry.perf).
  function select(id, follow, stamp) {
    state.selected = id;
    state.follow = follow;
    if (follow) view.userMoved = true;
    $("tag-detail").hidden = !id;
    renderListWindow();
    renderDetail();
    dirty = true;
    if (id && $("history-tag").value !== id) $("history-tag").value = id;
    if (typeof stamp === "number") pendingClick = stamp;
  }
  let pendingClick = null;

  let detailPending = false;
  function renderDetailSoon() {
    if (detailPending) return;
    detailPending = true;
    setTimeout(() => { detailPending = false; renderDetail(); }, 250);
  }
  // The detail of the selected tag: what the map shows of it, live or played back.
  function renderDetail() {
    const sec = $("tag-detail");
    const rec = state.selected && shownRec(state.selected);
    sec.dataset.source = state.mode === "live" ? "live" : "playback";
    if (!state.selected) return;
    const dl = $("detail-fields");
    const tbody = $("detail-ranges").querySelector("tbody");
    const live = state.tags.get(state.selected);
    const info = (live && live.info) || {};
    $("detail-id").textContent = info.name ? `${info.name} (${state.selected})` : state.selected;
    if (!rec || !rec.est) {
      sec.dataset.t = "";
      dl.replaceChildren();
      tbody.replaceChildren();
      const dt = document.createElement("dt");
      dt.textContent = "shown";
      const dd = document.createElement("dd");
      dd.textContent = state.mode === "live" ? "no position yet" : rec ? "no stored position yet at this time" : "not in this playback";
      dl.append(dt, dd);
      return;
    }
    const est = rec.est;
    sec.dataset.t = String(est.t);
    // Played back: the position interpolated to the cursor (as drawn), the rest the row's.
    const pos = rec.history ? { x: rec.shown.x, y: rec.shown.y, z: est.z } : est;
    const e = ellipse95(est.cov);
    const fields = [
      ["shown", rec.history ? `playback at ${timeOfDay(history.cur)}` : "live"],
      ["status", est.status],
      ["time", new Date(est.t * 1000).toLocaleTimeString()],
      ["position", `${fmt(pos.x)}, ${fmt(pos.y)}, ${fmt(pos.z)} m`],
      ["95 % ellipse", e ? `${fmt(e.a)} × ${fmt(e.b)} m` : "–"],
      ["scale factor", est.scale_factor === undefined || est.scale_factor === null ? "–" : fmt(est.scale_factor, 3)],
    ];
    if (info.kind || info.group) fields.push(["kind, group", `${info.kind || "–"}, ${info.group || "–"}`]);
    dl.replaceChildren();
    for (const [k, v] of fields) {
      const dt = document.createElement("dt");
      dt.textContent = k;
      const dd = document.createElement("dd");
      dd.dataset.field = k;
      dd.textContent = v;
      dl.append(dt, dd);
    }
    tbody.replaceChildren();
    for (const r of est.ranges || []) {
      const tr = document.createElement("tr");
      tr.className = `fate-${r.fate}${nlosLikely(r) ? " nlos-likely" : ""}`;
      tr.dataset.anchor = r.anchor;
      const p = typeof r.nlos_probability === "number" ? r.nlos_probability.toFixed(2) : "-";
      for (const v of [r.anchor, fmt(r.measured_m), fmt(r.used_m), r.fate.replace("_", " "), p]) {
        const td = document.createElement("td");
        td.textContent = v;
        tr.appendChild(td);
      }
      tbody.appendChild(tr);
    }
  }

  let anchorsPending = false;
  function renderAnchorsSoon() {
    if (anchorsPending) return;
    anchorsPending = true;
    // The list says what the map shows.
    setTimeout(() => { anchorsPending = false; renderAnchors(); renderAnchorList(); }, 500);
  }
  function renderAnchorList() {
    const ul = $("anchor-list");
    ul.replaceChildren();
    for (const a of [...state.anchors.values()].sort((p, q) => p.id.localeCompare(q.id))) {
      const h = anchorHealth(a.id);
      const li = document.createElement("li");
      li.dataset.anchor = a.id;
      li.dataset.health = h.health;
      const name = document.createElement("span");
      name.className = "name";
      name.textContent = a.id;
      const badge = document.createElement("span");
      badge.className = `badge health-${h.health}`;
      badge.textContent = h.health;
      const info = document.createElement("span");
      info.className = "info";
      info.textContent = h.ago === null ? a.ranging :
        `${fmt(h.ago, 0)} s ago · NLOS ${Math.round(h.nlos * 100)} % · gated ${Math.round(h.gated * 100)} %`;
      li.append(name, badge, info);
      li.title = anchorTitle(a, h);
      ul.appendChild(li);
    }
  }

  function renderGatewayList() {
    const ul = $("gateway-list");
    ul.replaceChildren();
    for (const g of state.gateways) {
      let health = "never";
      if (g.last_seen_t !== null && g.last_seen_t !== undefined) {
        health = nowS() - g.last_seen_t > GATEWAY_STALE_S ? "stale" : "ok";
      }
      const li = document.createElement("li");
      li.dataset.gateway = g.id;
      li.dataset.health = health;
      const name = document.createElement("span");
      name.className = "name";
      name.textContent = g.id;
      const badge = document.createElement("span");
      badge.className = `badge health-${health}`;
      badge.textContent = health === "never" ? "not heard" : health;
      const info = document.createElement("span");
      info.className = "info";
      info.textContent = `${g.last_seen_t ? ago(g.last_seen_t) : "–"} · ${g.frames} frames · ` +
        `${g.refused} refused · ${g.duplicates} dup`;
      li.append(name, badge, info);
      ul.appendChild(li);
    }
  }

  // ---------------------------------------------------------------------------------------
  // History

  function toLocalInput(t) {
    const d = new Date(t * 1000);
    const p = (n) => String(n).padStart(2, "0");
    return `${d.getFullYear()}-${p(d.getMonth() + 1)}-${p(d.getDate())}T${p(d.getHours())}:${p(d.getMinutes())}:${p(d.getSeconds())}`;
  }
  const fromLocalInput = (s) => new Date(s).getTime() / 1000;

  // The playback's tag choice: all tags, the tags the list shows, or one tag.
  function renderHistoryTags() {
    const sel = $("history-tag");
    const ids = [...state.tags.keys()].sort();
    const want = ["*", "=", ...ids];
    const have = [...sel.options].map((o) => o.value);
    if (have.join("\n") === want.join("\n")) return;
    const cur = sel.value;
    sel.replaceChildren();
    for (const id of want) {
      const o = document.createElement("option");
      o.value = id;
      const rec = state.tags.get(id);
      o.textContent = id === "*" ? "all tags" : id === "=" ? "the tags listed" : rec && rec.info && rec.info.name ? `${rec.info.name} (${id})` : id;
      sel.appendChild(o);
    }
    sel.value = want.includes(cur) ? cur : ids[0] || "*";
  }
  // The ids picked in the form.
  function pickedTags() {
    const v = $("history-tag").value;
    if (v === "*") return [...state.tags.keys()].sort();
    if (v === "=") return state.mode === "live" ? listIds.slice() : history.tags.slice();
    return v ? [v] : [];
  }

  // Every page of the track (the `X-Belfry-Next` cursor), as JSON rows or CSV text.
  async function fetchTrack(tag, from, to, format) {
    const rows = [];
    let csv = "";
    let after = null;
    for (let page = 0; page < 1000; page++) {
      let url = `/api/v1/tags/${encodeURIComponent(tag)}/track?from=${from}&to=${to}&limit=5000&format=${format}`;
      if (after !== null) url += `&after=${after}`;
      const resp = await api(url);
      if (!resp.ok) throw new Error(`track: ${resp.status} ${await errorText(resp)}`);
      if (format === "csv") {
        const text = await resp.text();
        // Every page starts with the header line; keep the first one only.
        csv += page === 0 ? text : text.slice(text.indexOf("\n") + 1);
      } else {
        rows.push(...(await resp.json()).rows);
      }
      const next = resp.headers.get("x-belfry-next");
      if (next === null) break;
      after = next;
    }
    return format === "csv" ? csv : rows;
  }

  // The tracks of several tags, at most 4 requests at a time; `each(tag, result)` as they come.
  async function fetchTracks(tags, from, to, format, each) {
    const out = new Map();
    let next = 0;
    let done = 0;
    async function worker() {
      while (next < tags.length) {
        const tag = tags[next++];
        out.set(tag, await fetchTrack(tag, from, to, format));
        done += 1;
        if (each) each(done, tags.length);
      }
    }
    await Promise.all([0, 1, 2, 3].map(worker));
    return out;
  }

  // `tags`: one id or a list. Returns the first tag's rows (one-tag playback as before).
  async function loadHistory(tags, from, to) {
    const list = (Array.isArray(tags) ? tags : [tags]).filter(Boolean);
    if (!list.length) throw new Error("pick a tag");
    if (!(from < to)) throw new Error("the range must start before it ends");
    showStatus("loading…");
    const tracks = await fetchTracks(list, from, to, "json",
      (n, all) => { if (all > 1) showStatus(`loading… ${n} of ${all} tags`); });
    const withRows = list.filter((t) => tracks.get(t).length);
    Object.assign(history, { tag: list[0], tags: withRows, tracks, rows: tracks.get(list[0]) || [], from, to, playing: false });
    const rows = history.rows;
    if (!withRows.length) {
      showStatus(`no stored positions of ${list.length > 1 ? `${list.length} tags` : list[0]} in that range`);
      return rows;
    }
    // The slider covers the whole range of what was loaded: first row to last of any tag.
    history.t0 = Math.min(...withRows.map((t) => tracks.get(t)[0].t));
    history.t1 = Math.max(...withRows.map((t) => { const r = tracks.get(t); return r[r.length - 1].t; }));
    history.cur = history.t0;
    history.recs = withRows.map((id) => ({
      id, history: true, rows: tracks.get(id), idx: -1, est: null, ellipse: null, shown: null, trail: [],
      info: (state.tags.get(id) || {}).info, px: 0, py: 0, drawnAs: null, labelShown: false,
    }));
    const sc = $("history-scrubber");
    sc.min = 0;
    sc.max = Math.max(history.t1 - history.t0, 1e-3);
    sc.value = 0;
    $("history-controls").hidden = false;
    setMode("history");
    const n = withRows.reduce((k, t) => k + tracks.get(t).length, 0);
    showStatus(withRows.length > 1 ? `${n} positions of ${withRows.length} tags` : `${n} positions of ${withRows[0]}`);
    seek(history.t0);
    return rows;
  }

  function setMode(mode) {
    state.mode = mode;
    const el = $("mode-label");
    el.dataset.mode = mode;
    el.textContent = mode === "history" ? `playback: ${history.tags.length > 3 ? `${history.tags.length} tags` : history.tags.join(", ")}` : "";
    el.hidden = mode !== "history";
    document.body.dataset.mode = mode;
    if (mode === "live") {
      history.playing = false;
      history.recs = [];
      $("history-controls").hidden = true;
      $("history-play").textContent = "play";
    }
    // The badge, the list, the detail, the summary and the clock say what the map shows.
    updateBadge();
    renderTagList();
    renderDetail();
    renderSummary();
    renderClock();
    dirty = true;
  }

  // The row at or before t (binary search) and the position interpolated to t.
  function historyAt(rows, t) {
    let lo = 0;
    let hi = rows.length - 1;
    if (t <= rows[0].t) return { row: rows[0], idx: 0, x: rows[0].x, y: rows[0].y };
    if (t >= rows[hi].t) return { row: rows[hi], idx: hi, x: rows[hi].x, y: rows[hi].y };
    while (hi - lo > 1) {
      const mid = (lo + hi) >> 1;
      if (rows[mid].t <= t) lo = mid; else hi = mid;
    }
    const a = rows[lo];
    const b = rows[hi];
    const f = (t - a.t) / (b.t - a.t);
    return { row: a, idx: lo, x: a.x + (b.x - a.x) * f, y: a.y + (b.y - a.y) * f };
  }

  // The played-back records at the cursor: a tag is shown from its first stored row on.
  function updateHistoryRecs() {
    const t = history.cur;
    for (const rec of history.recs) {
      const rows = rec.rows;
      if (t < rows[0].t) { rec.shown = null; rec.est = null; rec.idx = -1; continue; }
      const at = historyAt(rows, t);
      if (at.idx !== rec.idx) {
        rec.idx = at.idx;
        rec.est = Object.assign({ tag: rec.id }, at.row);
        rec.ellipse = ellipse95(at.row.cov);
      }
      rec.shown = { x: at.x, y: at.y };
      // The last 20 s of stored positions behind the marker.
      let i = at.idx;
      while (i > 0 && rows[i - 1].t >= t - 20) i -= 1;
      rec.trail = rows.slice(i, at.idx + 1);
    }
    dirty = true;
  }

  function seek(t) {
    history.cur = Math.min(history.t1, Math.max(history.t0, t));
    $("history-scrubber").value = history.cur - history.t0;
    updateHistoryRecs();
    updateHistoryTime();
    renderClock();
    if (state.follow && state.selected) {
      const rec = shownRec(state.selected);
      if (rec && rec.shown) { view.cx = rec.shown.x; view.cy = rec.shown.y; renderStatic(); }
    }
  }
  // The panel follows the cursor, a few times a second (not every frame).
  let historyPanelMs = 0;
  function updateHistoryTime() {
    if (!history.rows.length && !history.recs.length) return;
    const first = history.recs.find((r) => r.id === history.tag) || history.recs[0];
    const at = first && first.est ? historyAt(first.rows, history.cur) : null;
    $("history-time").textContent = `${new Date(history.cur * 1000).toLocaleString()}` +
      (at && history.recs.length === 1 ? ` · ${fmt(at.x)}, ${fmt(at.y)} m · ${at.row.status} · ${at.idx + 1}/${first.rows.length}` : "") +
      (history.recs.length > 1 ? ` · ${history.recs.filter((r) => r.est).length} of ${history.recs.length} tags shown` : "");
    const now = performance.now();
    if (!history.playing || now - historyPanelMs > 250) {
      historyPanelMs = now;
      renderDetail();
      renderListWindow();
      renderSummary();
    }
  }

  // The stored positions of the period as CSV: of the played-back tags when there is a
  // playback, else of those picked in the form. One tag: the track endpoint's CSV as it is;
  // several: its lines, each prefixed with the tag's id, under one header `tag,t,x,...`.
  async function exportCsv(download = true) {
    const tags = history.tags.length ? history.tags : pickedTags();
    const from = history.tags.length ? history.from : fromLocalInput($("history-from").value);
    const to = history.tags.length ? history.to : fromLocalInput($("history-to").value);
    if (!tags.length) throw new Error("pick a tag");
    const texts = await fetchTracks(tags, from, to, "csv");
    let text;
    if (tags.length === 1) {
      text = texts.get(tags[0]);
    } else {
      const parts = [];
      for (const tag of tags) {
        const lines = texts.get(tag).split("\n");
        if (!parts.length) parts.push(`tag,${lines[0]}`);
        for (const l of lines.slice(1)) if (l) parts.push(`${tag},${l}`);
      }
      text = `${parts.join("\n")}\n`;
    }
    if (download) {
      const a = document.createElement("a");
      a.href = URL.createObjectURL(new Blob([text], { type: "text/csv" }));
      a.download = `${tags.length === 1 ? tags[0] : "tags"}-${Math.floor(from)}-${Math.floor(to)}.csv`;
      document.body.appendChild(a);
      a.click();
      setTimeout(() => { URL.revokeObjectURL(a.href); a.remove(); }, 1000);
    }
    return text;
  }

  $("history-form").addEventListener("submit", (e) => {
    e.preventDefault();
    run("history", loadHistory(pickedTags(), fromLocalInput($("history-from").value), fromLocalInput($("history-to").value)));
  });
  $("history-play").addEventListener("click", () => {
    if (!history.recs.length) return;
    if (history.cur >= history.t1) seek(history.t0);
    history.playing = !history.playing;
    $("history-play").textContent = history.playing ? "pause" : "play";
  });
  $("history-speed").addEventListener("change", (e) => { history.speed = Number(e.target.value) || 1; });
  $("history-scrubber").addEventListener("input", (e) => { seek(history.t0 + Number(e.target.value)); });
  $("history-export").addEventListener("click", () => run("export", exportCsv(true)));
  $("history-live").addEventListener("click", () => setMode("live"));

  // ---------------------------------------------------------------------------------------
  // Interaction: zoom with the wheel, pan by dragging, select (and follow) a tag by clicking
  // or tapping it (within map.js's HIT_R: a 32 px target), zoom into a cluster by tapping it.

  const map = $("map");
  const mapPoint = (e) => {
    const r = map.getBoundingClientRect();
    return { px: e.clientX - r.left, py: e.clientY - r.top };
  };
  function zoomAt(px, py, factor) {
    const before = toWorld(px, py);
    view.k *= factor;
    const after = toWorld(px, py);
    if (!state.follow) { view.cx += before.x - after.x; view.cy += before.y - after.y; }
    view.userMoved = true;
    renderStatic();
  }
  map.addEventListener("wheel", (e) => {
    e.preventDefault();
    const p = mapPoint(e);
    zoomAt(p.px, p.py, Math.exp(-e.deltaY * 0.0015));
  }, { passive: false });
  let drag = null;
  let press = null;
  map.addEventListener("pointerdown", (e) => {
    if (e.button !== 0) return;
    const p = mapPoint(e);
    if (!document.body.classList.contains("zone-drawing")) {
      const h = tagMap.hit(p.px, p.py);
      if (h) {
        // Not a zone click (zones.js looks for this) and not the start of a drag.
        e.belfryHit = true;
        press = { h, x: e.clientX, y: e.clientY };
        map.setPointerCapture(e.pointerId);
        return;
      }
    }
    drag = { x: e.clientX, y: e.clientY, cx: view.cx, cy: view.cy };
    map.setPointerCapture(e.pointerId);
  });
  let hoverPending = false;
  map.addEventListener("pointermove", (e) => {
    if (!drag) {
      // The tooltip of what is under the pointer (the canvas has no elements to carry one).
      if (hoverPending || e.pointerType === "touch") return;
      hoverPending = true;
      const p = mapPoint(e);
      requestAnimationFrame(() => { hoverPending = false; hover(p.px, p.py); });
      return;
    }
    view.cx = drag.cx - (e.clientX - drag.x) / view.k;
    view.cy = drag.cy + (e.clientY - drag.y) / view.k;
    view.userMoved = true;
    state.follow = false;
    renderStatic();
  });
  map.addEventListener("pointerup", (e) => {
    drag = null;
    const was = press;
    press = null;
    if (!was) return;
    e.belfryHit = true;
    if (Math.hypot(e.clientX - was.x, e.clientY - was.y) > 6) return;
    if (was.h.tag) { select(was.h.tag, true, e.timeStamp); return; }
    const p = mapPoint(e);
    state.follow = false;
    zoomAt(p.px, p.py, 2);
  });
  function hover(px, py) {
    const h = tagMap.hit(px, py);
    let text = "";
    if (h && h.tag) {
      const rec = shownRec(h.tag);
      const info = (rec && rec.info) || {};
      const status = rec && (rec.history ? rec.est && rec.est.status : rec.status);
      text = `${info.name ? `${info.name} (${h.tag})` : h.tag}${info.kind ? `, ${info.kind}` : ""}${info.group ? `, ${info.group}` : ""}` +
        (rec && rec.shown ? `: ${status}, ${fmt(rec.shown.x)}, ${fmt(rec.shown.y)} m` : "");
    } else if (h && h.cluster) {
      text = `${h.cluster.n} tags (tap to zoom in)`;
    }
    const wrap = $("map-wrap");
    if (wrap.title !== text) wrap.title = text;
  }
  $("fit-view").addEventListener("click", () => { state.follow = false; view.userMoved = false; fitView(); renderStatic(); });
  $("unfollow").addEventListener("click", () => { state.follow = false; select(null, false); });
  $("tag-search").addEventListener("input", renderTagList);
  $("toggle-geometry").addEventListener("change", (e) => {
    if (e.target.checked) run("geometry", loadGeometry());
    else renderStatic();
  });
  $("toggle-links").addEventListener("change", () => { dirty = true; });
  $("toggle-trails").addEventListener("change", () => { dirty = true; });

  // The side panel: collapsed by default on narrow screens.
  const narrow = window.matchMedia("(max-width: 900px)");
  function setPanel(open) {
    document.body.classList.toggle("panel-collapsed", !open);
    $("panel-toggle").setAttribute("aria-expanded", String(open));
    requestAnimationFrame(() => { if (!view.userMoved) fitView(); renderStatic(); renderListWindow(); });
  }
  $("panel-toggle").addEventListener("click", () => setPanel(document.body.classList.contains("panel-collapsed")));
  narrow.addEventListener("change", (e) => setPanel(!e.matches));

  new ResizeObserver(() => { if (!view.userMoved) fitView(); renderStatic(); }).observe($("map-wrap"));

  // ---------------------------------------------------------------------------------------
  // The loop and the start

  // Per frame: the gliding markers step on, and the canvas is drawn if anything changed.
  // A frame where nothing moved costs nothing; one where a few tags moved steps only those
  // (the drawing itself is batched: one path per colour and shape, map.js).
  let lastFrame = performance.now();
  function frame(now) {
    const dt = (now - lastFrame) / 1000;
    lastFrame = now;
    perf.frameStamps[perf.frameN % perf.frameStamps.length] = now;
    perf.frameN += 1;
    if (state.mode === "history" && history.playing) {
      seek(history.cur + dt * history.speed);
      if (history.cur >= history.t1) { history.playing = false; $("history-play").textContent = "play"; }
    }
    if (state.mode === "live") {
      for (const rec of animating) {
        const f = rec.animDur > 0 ? Math.min(1, (now - rec.animStart) / rec.animDur) : 1;
        rec.shown.x = rec.from.x + (rec.to.x - rec.from.x) * f;
        rec.shown.y = rec.from.y + (rec.to.y - rec.from.y) * f;
        if (f >= 1) animating.delete(rec);
        dirty = true;
      }
      if (state.follow && state.selected && state.tags.get(state.selected)) {
        const s = state.tags.get(state.selected).shown;
        if (s && (Math.abs(s.x - view.cx) > 1e-6 || Math.abs(s.y - view.cy) > 1e-6)) {
          view.cx = s.x; view.cy = s.y;
          renderStatic();
        }
      }
    }
    if (listDirty) renderTagList();
    if (dirty) {
      dirty = false;
      drawNow();
    }
    if (pendingClick !== null) {
      // Answered: the detail and the list were updated at the click, the map just now.
      perf.clicks.push(performance.now() - pendingClick);
      if (perf.clicks.length > 1000) perf.clicks.shift();
      pendingClick = null;
    }
    requestAnimationFrame(frame);
  }

  // Long tasks (> 50 ms on the main thread), for the benchmark.
  try {
    new PerformanceObserver((list) => { for (const e of list.getEntries()) perf.longTaskMs += e.duration; })
      .observe({ type: "longtask", buffered: false });
  } catch (_) { /* not supported: the figure stays 0 */ }

  function quantile(sorted, q) {
    if (!sorted.length) return null;
    return sorted[Math.min(sorted.length - 1, Math.floor(q * (sorted.length - 1)))];
  }
  // The benchmark's figures since the last reset (frames per second over the last `windowS`).
  function perfSummary(windowS = 5) {
    const now = performance.now();
    const stamps = [];
    const n = Math.min(perf.frameN, perf.frameStamps.length);
    for (let i = 0; i < n; i++) stamps.push(perf.frameStamps[i]);
    const recent = stamps.filter((s) => s >= now - windowS * 1000 && s >= perf.since);
    const sorted = (arr, n) => Array.from(arr.subarray(0, Math.min(n, arr.length))).sort((a, b) => a - b);
    const lagN = Math.min(perf.lagN, perf.lag.length);
    const lags = sorted(perf.lag, perf.lagN);
    const recv = sorted(perf.recvAge, perf.recvN);
    const page = sorted(perf.pageLag, perf.pageN);
    const clicks = perf.clicks.slice().sort((a, b) => a - b);
    const span = Math.min(windowS, (now - perf.since) / 1000);
    return {
      fps: span > 0 ? recent.length / span : 0,
      msgs: perf.msgs, estimates: perf.estimates, older: perf.older, dropped: state.lagged,
      draws: perf.draws, draw_ms_mean: perf.draws ? perf.drawMs / perf.draws : 0,
      lag_p50_s: quantile(lags, 0.5), lag_p95_s: quantile(lags, 0.95), lag_n: lagN,
      recv_age_p50_s: quantile(recv, 0.5), recv_age_p95_s: quantile(recv, 0.95),
      page_lag_p50_s: quantile(page, 0.5), page_lag_p95_s: quantile(page, 0.95),
      click_ms: clicks, click_p50_ms: quantile(clicks, 0.5), click_max_ms: clicks.length ? clicks[clicks.length - 1] : null,
      long_task_share: perf.longTaskMs / Math.max(1, now - perf.since),
      tags: state.tags.size, badge: $("conn-status").dataset.state, behind_s: state.behindS,
    };
  }
  function perfReset() {
    Object.assign(perf, {
      msgs: 0, estimates: 0, older: 0, draws: 0, drawMs: 0, lagN: 0, recvN: 0, pageN: 0, clicks: [], longTaskMs: 0,
      since: performance.now(),
    });
  }

  let timers = [];
  function start() {
    for (const t of timers) clearInterval(t);
    timers = [];
    run("anchors", loadAnchors().then(() => {
      if ($("toggle-geometry").checked) return loadGeometry();
      return undefined;
    }));
    run("floor plan", loadFloorplan());
    const tagsLoaded = run("tags", loadTags());
    run("zones", zones.start(tagsLoaded));
    run("gateways", loadGateways());
    connectStream();
    timers.push(setInterval(() => { if (!asking) run("gateways", loadGateways()); }, 5000));
    timers.push(setInterval(() => { if (!asking) run("floor plan", loadFloorplan()); }, 15000));
    // Zones changed elsewhere (another dashboard, the CLI, curl) show up within 15 s.
    timers.push(setInterval(() => { if (!asking) run("zones", zones.loadZones()); }, 15000));
    // The server's view of who is lost (by its clock) and tags the stream has not named.
    timers.push(setInterval(() => { if (!asking) run("tags", loadTags()); }, 10000));
    timers.push(setInterval(() => { renderAnchors(); renderAnchorList(); }, 2000));
    // The list's rows ("3 s ago"), the header's summary and clock, the badge.
    timers.push(setInterval(() => {
      if (state.mode === "live") filterDirty = filterDirty || Boolean(state.filter.status);
      listDirty = true;
      renderSummary();
      renderClock();
      updateBadge();
    }, 1000));
  }

  function init() {
    takeTokenFromUrl();
    const now = nowS();
    $("history-from").value = toLocalInput(now - 600);
    $("history-to").value = toLocalInput(now + 60);
    setPanel(!narrow.matches);
    fitView();
    renderStatic();
    renderSummary();
    renderClock();
    requestAnimationFrame(frame);
    start();
  }

  zones = window.belfryZones({
    $, svgEl, api, apiJson, errorText, run, showStatus, state, sx, sy, toWorld, nowS, AuthError,
    tagName: (id) => { const rec = state.tags.get(id); return (rec && rec.info && rec.info.name) || id; },
  });
  const tagMap = window.belfryMap({ sx, sy, view });

  window.belfry = {
    state, view, history, world: () => world, toScreen: (x, y) => [sx(x), sy(y)], toWorld,
    ellipse95, anchorHealth, loadHistory, seek, exportCsv, toLocalInput, select, zones, drawn,
    // The stream's message handler, for the tests (an older message must not move a marker).
    onMessage: handleMessage,
    redraw: () => { dirty = true; },
    setFilter, presenceAt,
    perf: { summary: perfSummary, reset: perfReset, raw: perf },
  };

  init();
}

if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", main);
else main();
