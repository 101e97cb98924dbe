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
  const TRAIL_POINTS = 40;
  const MAX_BACKOFF_MS = 15000;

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
    mode: "live",
    // What the token may do, from the API's `X-Belfry-Access` header: "read", "admin",
    // "open" (no tokens configured), or null before the first answer.
    access: null,
  };
  // The zones layer and the events panel (zones.js), created before the first render.
  let zones = null;
  const view = { cx: 0, cy: 0, k: 40, w: 0, h: 0, userMoved: false };
  const history = {
    tag: null, rows: [], t0: 0, t1: 0, cur: 0, playing: false, speed: 5, from: 0, to: 0,
  };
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
        moveTag(rec, s.x, s.y, false);
      }
      if (newer || s.t === rec.est.t || s.status === "lost") rec.status = s.status;
    }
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
    sock.onmessage = (m) => {
      let msg;
      try { msg = JSON.parse(m.data); } catch (_) { return; }
      if (msg.type) {
        if (msg.type === "event") zones.onEvent(msg);
        if (msg.type === "lagged") { state.lagged += msg.dropped || 0; zones.lagged(); }
        return; // notices of other types: ignored, as the API asks
      }
      onEstimate(msg, true);
    };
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
  function stopStream() {
    if (reconnectTimer) { clearTimeout(reconnectTimer); reconnectTimer = null; }
    if (ws) { const s = ws; ws = null; s.close(); }
  }
  function setConn(c) {
    state.conn = c;
    const el = $("conn-status");
    el.dataset.state = c;
    el.textContent = state.lagged ? `${c} (${state.lagged} dropped)` : c;
  }

  function tagRecord(id) {
    let rec = state.tags.get(id);
    if (!rec) {
      rec = {
        id, est: null, status: "ok", receivedMs: 0, interval: 500,
        from: null, to: null, animStart: 0, animDur: 0, shown: null, trail: [], el: null,
      };
      state.tags.set(id, rec);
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
    if (rec.est && rec.est.cov && msg.t < rec.est.t) return; // older than what we show
    const now = performance.now();
    if (rec.receivedMs) rec.interval = now - rec.receivedMs;
    rec.receivedMs = now;
    rec.est = msg;
    rec.status = msg.status;
    moveTag(rec, msg.x, msg.y, true);
    // Live: heard now. A first picture (the REST position at load): heard at the estimate's
    // time, on the browser's clock as far as the two clocks agree.
    const heardMs = live ? Date.now() : Math.min(Date.now(), msg.t * 1000);
    for (const r of msg.ranges || []) noteRange(r, heardMs);
    renderTagListSoon();
    if (state.selected === msg.tag) renderDetailSoon();
  }

  // Moving from where the marker is now to the new estimate over about the time between
  // estimates (so it keeps moving at the tag's pace), at most 1 s.
  function moveTag(rec, x, y, animate) {
    const now = performance.now();
    if (!rec.shown || !animate) {
      rec.shown = { x, y };
      rec.from = { x, y };
      rec.animDur = 0;
    } else {
      rec.from = { x: rec.shown.x, y: rec.shown.y };
      rec.animDur = Math.min(1000, Math.max(100, rec.interval));
    }
    rec.to = { x, y };
    rec.animStart = now;
    rec.trail.push({ x, y });
    if (rec.trail.length > TRAIL_POINTS) rec.trail.shift();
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
    renderGrid();
    if (zones) zones.render();
    renderAnchors();
    renderScaleBar();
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
    // The list says what the map shows.
    renderAnchorList();
  }
  function anchorTitle(a, h) {
    const heard = h.ago === null ? "not heard yet" : `last heard ${fmt(h.ago, 0)} s ago`;
    return `${a.id} (${a.ranging}) at ${fmt(a.x)}, ${fmt(a.y)}, ${fmt(a.z)} m; ${heard}; ` +
      `replaced ${Math.round(h.nlos * 100)} %, gated ${Math.round(h.gated * 100)} % of recent ranges`;
  }

  // Per frame: tag markers (interpolated), ellipses, trails and links.
  function renderDynamic(now) {
    const tagsLayer = $("layer-tags");
    const trailsLayer = $("layer-trails");
    const linksLayer = $("layer-links");
    linksLayer.replaceChildren();
    const live = state.mode === "live";
    const allLinks = $("toggle-links").checked;
    if (live) {
      for (const rec of state.tags.values()) {
        if (!rec.to) continue;
        const f = rec.animDur > 0 ? Math.min(1, (now - rec.animStart) / rec.animDur) : 1;
        rec.shown = { x: rec.from.x + (rec.to.x - rec.from.x) * f, y: rec.from.y + (rec.to.y - rec.from.y) * f };
        drawTag(rec, rec.est, rec.shown, rec.trail, tagsLayer, trailsLayer);
        if (allLinks || state.selected === rec.id) drawLinks(rec.id, rec.est, rec.shown, linksLayer);
      }
      if (state.follow && state.selected && state.tags.get(state.selected)) {
        const s = state.tags.get(state.selected).shown;
        if (s && (Math.abs(s.x - view.cx) > 1e-6 || Math.abs(s.y - view.cy) > 1e-6)) {
          view.cx = s.x; view.cy = s.y;
          renderStatic();
        }
      }
    } else {
      drawHistory(tagsLayer, trailsLayer, linksLayer);
    }
  }

  function tagElements(rec, tagsLayer, trailsLayer) {
    if (rec.el) return rec.el;
    const g = svgEl("g", { class: "tag", "data-tag": rec.id }, tagsLayer);
    const ellipse = svgEl("ellipse", { class: "tag-ellipse", "data-tag": rec.id }, g);
    const marker = svgEl("circle", { class: "tag-marker", "data-tag": rec.id, r: 7 }, g);
    const title = svgEl("title", {}, marker);
    const label = svgEl("text", { class: "tag-label" }, g);
    label.textContent = rec.id;
    const trail = svgEl("polyline", { class: "tag-trail", "data-tag": rec.id }, trailsLayer);
    marker.addEventListener("click", () => select(rec.id, true));
    rec.el = { g, ellipse, marker, title, label, trail };
    return rec.el;
  }

  function drawTag(rec, est, shown, trail, tagsLayer, trailsLayer) {
    const el = tagElements(rec, tagsLayer, trailsLayer);
    const x = sx(shown.x);
    const y = sy(shown.y);
    // The history marker shows the stored row's status; a live one the latest word, which
    // may be the server's "lost" for a tag that fell silent.
    const status = rec === histRec ? est.status : rec.status;
    el.marker.setAttribute("cx", x);
    el.marker.setAttribute("cy", y);
    el.marker.setAttribute("class", `tag-marker status-${status}${state.selected === rec.id ? " selected" : ""}`);
    // Metres, for people in the console and for the tests: where the marker is drawn now,
    // and the estimate it is moving to.
    el.marker.dataset.xM = shown.x;
    el.marker.dataset.yM = shown.y;
    el.marker.dataset.targetXM = est ? est.x : shown.x;
    el.marker.dataset.targetYM = est ? est.y : shown.y;
    el.marker.dataset.t = est ? est.t : "";
    el.marker.dataset.status = status;
    // The registry's name and colour when the tag has them (GET /api/v1/tags), else the id.
    const info = rec.info || {};
    const label = info.name || rec.id;
    if (el.label.textContent !== label) el.label.textContent = label;
    // The fill stays the status's (a lost tag must look lost); a registry colour rings it.
    el.marker.style.stroke = info.colour || "";
    el.marker.style.strokeWidth = info.colour ? "3" : "";
    el.title.textContent = `${info.name ? `${info.name} (${rec.id})` : rec.id}${info.kind ? `, ${info.kind}` : ""}: ${status}, ${fmt(shown.x)}, ${fmt(shown.y)} m`;
    el.label.setAttribute("x", x + 10);
    el.label.setAttribute("y", y + 4);
    const e = ellipse95(est && est.cov);
    if (e) {
      showSvg(el.ellipse, true);
      el.ellipse.setAttribute("cx", x);
      el.ellipse.setAttribute("cy", y);
      el.ellipse.setAttribute("rx", Math.max(e.a * view.k, 0.5));
      el.ellipse.setAttribute("ry", Math.max(e.b * view.k, 0.5));
      // Screen y points down: a counter-clockwise angle in metres is clockwise on screen.
      el.ellipse.setAttribute("transform", `rotate(${(-e.angle * 180) / Math.PI} ${x} ${y})`);
      el.ellipse.dataset.aM = e.a;
      el.ellipse.dataset.bM = e.b;
      el.ellipse.dataset.angleRad = e.angle;
    } else {
      showSvg(el.ellipse, false);
    }
    const pts = trail.map((p) => `${sx(p.x)},${sy(p.y)}`);
    pts.push(`${x},${y}`);
    el.trail.setAttribute("points", pts.join(" "));
  }

  // Whether the tracker believes a used range was NLOS (`nlos_probability`, reported by the
  // hypotheses method): it entered the filter less its expected excess.
  function nlosLikely(r) {
    return r.fate === "used" && typeof r.nlos_probability === "number" && r.nlos_probability >= 0.5;
  }

  function drawLinks(tagId, est, shown, layer) {
    if (!est || !est.ranges) return;
    for (const r of est.ranges) {
      const a = state.anchors.get(r.anchor);
      if (!a) continue;
      const likely = nlosLikely(r);
      const attrs = {
        class: `link fate-${r.fate}${likely ? " nlos-likely" : ""}`, "data-tag": tagId, "data-anchor": r.anchor, "data-fate": r.fate,
        x1: sx(a.x), y1: sy(a.y), x2: sx(shown.x), y2: sy(shown.y),
      };
      if (typeof r.nlos_probability === "number") attrs["data-nlos-probability"] = String(r.nlos_probability);
      const line = svgEl("line", attrs, layer);
      let what = { used: "used", replaced_nlos: "replaced (NLOS suspected, ETOA)", gated: "rejected by the gate" }[r.fate] || r.fate;
      if (likely) what = "used as NLOS (its expected excess taken off)";
      const p = typeof r.nlos_probability === "number" ? `, NLOS probability ${r.nlos_probability.toFixed(2)}` : "";
      svgEl("title", {}, line).textContent =
        `${tagId} - ${r.anchor}: measured ${fmt(r.measured_m)} m, used ${fmt(r.used_m)} m, ${what}${p}`;
    }
  }

  // ---------------------------------------------------------------------------------------
  // Side panel

  let tagListPending = false;
  function renderTagListSoon() {
    if (tagListPending) return;
    tagListPending = true;
    setTimeout(() => { tagListPending = false; renderTagList(); }, 250);
  }
  function renderTagList() {
    const q = $("tag-search").value.trim().toLowerCase();
    const ul = $("tag-list");
    ul.replaceChildren();
    const ids = [...state.tags.keys()].sort();
    let shown = 0;
    for (const id of ids) {
      const rec = state.tags.get(id);
      const nm = (rec.info && rec.info.name) || "";
      if (q && !id.toLowerCase().includes(q) && !nm.toLowerCase().includes(q)) continue;
      const li = document.createElement("li");
      li.dataset.tag = id;
      if (state.selected === id) li.classList.add("selected");
      const name = document.createElement("span");
      name.className = "name";
      name.textContent = nm ? `${nm} (${id})` : id;
      if (rec.info && rec.info.colour) name.style.borderLeft = `4px solid ${rec.info.colour}`;
      const badge = document.createElement("span");
      badge.className = `badge status-${rec.status}`;
      badge.dataset.status = rec.status;
      badge.textContent = rec.status.replace("_", " ");
      const info = document.createElement("span");
      info.className = "info";
      info.textContent = rec.est ? `${ago(rec.est.t)} · ${fmt(rec.est.x, 1)}, ${fmt(rec.est.y, 1)} m` : "";
      li.append(name, badge, info);
      li.addEventListener("click", () => select(id, true));
      ul.appendChild(li);
      shown += 1;
    }
    $("tag-count").textContent = q ? `${shown} of ${ids.length}` : `${ids.length}`;
    renderHistoryTags();
  }
  function ago(t) {
    const s = Math.max(0, nowS() - t);
    if (s < 90) return `${s.toFixed(0)} s ago`;
    if (s < 5400) return `${(s / 60).toFixed(0)} min ago`;
    return `${(s / 3600).toFixed(1)} h ago`;
  }

  function select(id, follow) {
    state.selected = id;
    state.follow = follow;
    if (follow) view.userMoved = true;
    $("tag-detail").hidden = !id;
    renderTagList();
    renderDetail();
    if (id && $("history-tag").value !== id) $("history-tag").value = id;
  }

  let detailPending = false;
  function renderDetailSoon() {
    if (detailPending) return;
    detailPending = true;
    setTimeout(() => { detailPending = false; renderDetail(); }, 250);
  }
  function renderDetail() {
    const rec = state.selected && state.tags.get(state.selected);
    if (!rec || !rec.est) return;
    const est = rec.est;
    $("detail-id").textContent = rec.info && rec.info.name ? `${rec.info.name} (${rec.id})` : rec.id;
    const e = ellipse95(est.cov);
    const fields = [
      ["status", est.status],
      ["time", new Date(est.t * 1000).toLocaleTimeString()],
      ["position", `${fmt(est.x)}, ${fmt(est.y)}, ${fmt(est.z)} m`],
      ["95 % ellipse", e ? `${fmt(e.a)} × ${fmt(e.b)} m` : "–"],
      ["scale factor", est.scale_factor === undefined ? "–" : fmt(est.scale_factor, 3)],
    ];
    const dl = $("detail-fields");
    dl.replaceChildren();
    for (const [k, v] of fields) {
      const dt = document.createElement("dt");
      dt.textContent = k;
      const dd = document.createElement("dd");
      dd.textContent = v;
      dl.append(dt, dd);
    }
    const tbody = $("detail-ranges").querySelector("tbody");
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
    setTimeout(() => { anchorsPending = false; renderAnchors(); }, 500);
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

  function renderHistoryTags() {
    const sel = $("history-tag");
    const have = [...sel.options].map((o) => o.value);
    const ids = [...state.tags.keys()].sort();
    if (have.join(",") === ids.join(",")) return;
    const cur = sel.value;
    sel.replaceChildren();
    for (const id of ids) {
      const o = document.createElement("option");
      o.value = id;
      o.textContent = id;
      sel.appendChild(o);
    }
    if (ids.includes(cur)) sel.value = cur;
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

  async function loadHistory(tag, from, to) {
    if (!tag) throw new Error("pick a tag");
    if (!(from < to)) throw new Error("the range must start before it ends");
    showStatus("loading…");
    const rows = await fetchTrack(tag, from, to, "json");
    Object.assign(history, { tag, rows, from, to, playing: false });
    if (!rows.length) {
      showStatus(`no stored positions of ${tag} in that range`);
      return rows;
    }
    history.t0 = rows[0].t;
    history.t1 = rows[rows.length - 1].t;
    history.cur = history.t0;
    const sc = $("history-scrubber");
    sc.min = 0;
    sc.max = Math.max(history.t1 - history.t0, 1e-3);
    sc.value = 0;
    $("history-controls").hidden = false;
    setMode("history");
    showStatus(`${rows.length} positions of ${tag}`);
    updateHistoryTime();
    return rows;
  }

  function setMode(mode) {
    state.mode = mode;
    const el = $("mode-label");
    el.dataset.mode = mode;
    el.textContent = mode === "history" ? `history: ${history.tag}` : "";
    el.hidden = mode !== "history";
    // Live markers are hidden while playing back, the played-back one while live.
    for (const rec of state.tags.values()) if (rec.el) { showSvg(rec.el.g, mode === "live"); showSvg(rec.el.trail, mode === "live"); }
    if (histEl) { showSvg(histEl.g, mode !== "live"); showSvg(histEl.trail, mode !== "live"); }
    if (mode === "live") { history.playing = false; $("history-controls").hidden = true; $("history-play").textContent = "play"; }
  }

  // The row at or before t (binary search) and the position interpolated to t.
  function historyAt(t) {
    const rows = history.rows;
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

  const histRec = { id: "", el: null, status: "ok" };
  let histEl = null;
  function drawHistory(tagsLayer, trailsLayer, linksLayer) {
    if (!history.rows.length) return;
    if (!histEl || histRec.id !== history.tag) {
      if (histEl) { histEl.g.remove(); histEl.trail.remove(); }
      histRec.id = history.tag;
      histRec.el = null;
      histEl = tagElements(histRec, tagsLayer, trailsLayer);
      histEl.g.classList.add("history-tag");
      histEl.trail.classList.add("history-trail");
      histEl.g.dataset.history = "true";
    }
    const at = historyAt(history.cur);
    const trail = [];
    // The last 20 s of stored positions behind the marker.
    for (let i = at.idx; i >= 0 && history.rows[i].t >= history.cur - 20; i--) trail.unshift(history.rows[i]);
    const est = Object.assign({ tag: history.tag }, at.row);
    drawTag(histRec, est, { x: at.x, y: at.y }, trail, tagsLayer, trailsLayer);
    histEl.marker.dataset.rowT = at.row.t;
    drawLinks(history.tag, est, { x: at.x, y: at.y }, linksLayer);
    if (state.follow) {
      view.cx = at.x; view.cy = at.y;
      renderStatic();
    }
  }

  function seek(t) {
    history.cur = Math.min(history.t1, Math.max(history.t0, t));
    $("history-scrubber").value = history.cur - history.t0;
    updateHistoryTime();
  }
  function updateHistoryTime() {
    if (!history.rows.length) return;
    const at = historyAt(history.cur);
    $("history-time").textContent = `${new Date(history.cur * 1000).toLocaleString()} · ` +
      `${fmt(at.x)}, ${fmt(at.y)} m · ${at.row.status} · ${at.idx + 1}/${history.rows.length}`;
  }

  async function exportCsv(download = true) {
    const tag = history.tag || $("history-tag").value;
    const from = history.rows.length ? history.from : fromLocalInput($("history-from").value);
    const to = history.rows.length ? history.to : fromLocalInput($("history-to").value);
    const text = await fetchTrack(tag, from, to, "csv");
    if (download) {
      const a = document.createElement("a");
      a.href = URL.createObjectURL(new Blob([text], { type: "text/csv" }));
      a.download = `${tag}-${Math.floor(from)}-${Math.floor(to)}.csv`;
      document.body.appendChild(a);
      a.click();
      setTimeout(() => { URL.revokeObjectURL(a.href); a.remove(); }, 1000);
    }
    return text;
  }

  $("history-form").addEventListener("submit", (e) => {
    e.preventDefault();
    const tag = $("history-tag").value;
    run("history", loadHistory(tag, fromLocalInput($("history-from").value), fromLocalInput($("history-to").value)));
  });
  $("history-play").addEventListener("click", () => {
    if (!history.rows.length) return;
    if (history.cur >= history.t1) seek(history.t0);
    history.playing = !history.playing;
    $("history-play").textContent = history.playing ? "pause" : "play";
  });
  $("history-speed").addEventListener("change", (e) => { history.speed = Number(e.target.value) || 1; });
  $("history-scrubber").addEventListener("input", (e) => { seek(history.t0 + Number(e.target.value)); });
  $("history-export").addEventListener("click", () => run("export", exportCsv(true)));
  $("history-live").addEventListener("click", () => setMode("live"));

  // ---------------------------------------------------------------------------------------
  // Interaction: zoom with the wheel, pan by dragging, follow by clicking a tag.

  const map = $("map");
  map.addEventListener("wheel", (e) => {
    e.preventDefault();
    const r = map.getBoundingClientRect();
    const before = toWorld(e.clientX - r.left, e.clientY - r.top);
    view.k *= Math.exp(-e.deltaY * 0.0015);
    const after = toWorld(e.clientX - r.left, e.clientY - r.top);
    if (!state.follow) { view.cx += before.x - after.x; view.cy += before.y - after.y; }
    view.userMoved = true;
    renderStatic();
  }, { passive: false });
  let drag = null;
  map.addEventListener("pointerdown", (e) => {
    if (e.target.classList && e.target.classList.contains("tag-marker")) return;
    drag = { x: e.clientX, y: e.clientY, cx: view.cx, cy: view.cy };
    map.setPointerCapture(e.pointerId);
  });
  map.addEventListener("pointermove", (e) => {
    if (!drag) return;
    view.cx = drag.cx - (e.clientX - drag.x) / view.k;
    view.cy = drag.cy + (e.clientY - drag.y) / view.k;
    view.userMoved = true;
    state.follow = false;
    renderStatic();
  });
  map.addEventListener("pointerup", () => { drag = null; });
  $("fit-view").addEventListener("click", () => { state.follow = false; view.userMoved = false; fitView(); renderStatic(); });
  $("unfollow").addEventListener("click", () => { state.follow = false; select(null, false); });
  $("tag-search").addEventListener("input", renderTagList);
  $("toggle-geometry").addEventListener("change", (e) => {
    if (e.target.checked) run("geometry", loadGeometry());
    else renderStatic();
  });

  // The side panel: collapsed by default on narrow screens.
  const narrow = window.matchMedia("(max-width: 900px)");
  function setPanel(open) {
    document.body.classList.toggle("panel-collapsed", !open);
    $("panel-toggle").setAttribute("aria-expanded", String(open));
    requestAnimationFrame(() => { if (!view.userMoved) fitView(); renderStatic(); });
  }
  $("panel-toggle").addEventListener("click", () => setPanel(document.body.classList.contains("panel-collapsed")));
  narrow.addEventListener("change", (e) => setPanel(!e.matches));

  new ResizeObserver(() => { if (!view.userMoved) fitView(); renderStatic(); }).observe($("map-wrap"));

  // ---------------------------------------------------------------------------------------
  // The loop and the start

  let lastFrame = performance.now();
  function frame(now) {
    const dt = (now - lastFrame) / 1000;
    lastFrame = now;
    if (state.mode === "history" && history.playing) {
      seek(history.cur + dt * history.speed);
      if (history.cur >= history.t1) { history.playing = false; $("history-play").textContent = "play"; }
    }
    renderDynamic(now);
    requestAnimationFrame(frame);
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
    timers.push(setInterval(() => { renderAnchors(); renderTagList(); }, 2000));
  }

  function init() {
    takeTokenFromUrl();
    const now = nowS();
    $("history-from").value = toLocalInput(now - 600);
    $("history-to").value = toLocalInput(now + 60);
    setPanel(!narrow.matches);
    fitView();
    renderStatic();
    requestAnimationFrame(frame);
    start();
  }

  zones = window.belfryZones({
    $, svgEl, api, apiJson, errorText, run, showStatus, state, sx, sy, toWorld, nowS, AuthError,
    tagName: (id) => { const rec = state.tags.get(id); return (rec && rec.info && rec.info.name) || id; },
  });

  window.belfry = {
    state, view, history, world: () => world, toScreen: (x, y) => [sx(x), sy(y)], toWorld,
    ellipse95, anchorHealth, loadHistory, seek, exportCsv, toLocalInput, select, zones,
  };

  init();
}

if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", main);
else main();
