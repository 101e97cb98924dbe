// Belfry dashboard: the tag layer of the map, drawn on a canvas. Hand-written, no
// dependencies, no build step.
//
// `app.js` owns the tags, the view and the loop; it creates this part once with
// `belfryMap(page)` and calls `draw(recs, opts)` in a frame where something changed (a tag
// moved, the view, the selection, a filter): nothing is drawn in a frame where nothing did.
// Everything that moves is on this canvas (markers, labels, trails, ellipses, links,
// clusters); the SVG under it keeps what changes with the view only (floor plan, heat maps,
// grid, zones, anchors, scale). One SVG element per tag, updated every frame, was what made
// the page fall behind at a few hundred tags (docs/dashboard.md, "Scale").
//
// Level of detail, all in screen pixels so that it follows the zoom:
// - clusters: with CLUSTER_FROM or more tags on screen, a cell of CLUSTER_CELL px that
//   holds CLUSTER_MIN or more of them is drawn as one disc with their number (the selected
//   tag stays a marker);
// - labels: placed in priority order (the selected tag, then by id), each only where it
//   overlaps no label already placed; the others are not drawn (the tooltip, the list and
//   a click still name them). Zoomed out, fewer fit: thinning by zoom without a threshold.
// What was drawn is kept on the records (`px`, `py`, `drawnAs`, `labelShown`, ...) and in
// `last`: for hit-testing a click, and for `belfry.drawn()` (the browser tests).
"use strict";

window.belfryMap = function belfryMap(page) {
  const { sx, sy, view } = page;
  const canvas = document.getElementById("map-canvas");
  const ctx = canvas.getContext("2d");

  const STATUS_FILL = { ok: "#1f6feb", dead_reckoning: "#e08a00", degraded: "#d35400", lost: "#c62828" };
  const HISTORY_FILL = "#7b1fa2";
  const SEVERITY = { ok: 0, dead_reckoning: 1, degraded: 2, lost: 3 };
  const MARKER_R = 7;
  // A tap within this many pixels of a marker's centre hits it: a 32 px target.
  const HIT_R = 16;
  const CLUSTER_CELL = 44;
  const CLUSTER_MIN = 6;
  const CLUSTER_FROM = 150;
  const LABEL_DX = 10;
  const LABEL_H = 14;
  const LABEL_FONT = "600 12px system-ui, -apple-system, 'Segoe UI', Roboto, sans-serif";
  const LABEL_CELL = 64;
  // Marker shapes by registry kind; kinds not listed get one by a hash of the name (so a
  // kind keeps its shape), tags without a kind a circle.
  const SHAPES = ["square", "diamond", "triangle", "hexagon"];
  const KIND_SHAPE = {
    person: "circle", worker: "circle", visitor: "circle", staff: "circle",
    forklift: "square", vehicle: "square", cart: "square", truck: "square",
    robot: "diamond", agv: "diamond", amr: "diamond", drone: "diamond",
    asset: "triangle", pallet: "triangle", tool: "triangle", container: "triangle",
  };
  const LINK_STYLE = {
    used: { stroke: "#1a9850", width: 1.6, dash: [] },
    replaced_nlos: { stroke: "#e08a00", width: 2, dash: [7, 4] },
    gated: { stroke: "#c62828", width: 2, dash: [2, 3] },
    nlos: { stroke: "rgba(224,138,0,0.8)", width: 1.5, dash: [4, 3] },
  };

  const last = { markers: [], clusters: [], links: [], labelsShown: 0, labelsHidden: 0, frame: 0 };
  let dpr = 1;

  const clusterR = (n) => Math.min(24, 11 + 2.5 * Math.log2(n));

  function shapeOf(kind) {
    if (!kind) return "circle";
    const k = String(kind).toLowerCase();
    if (KIND_SHAPE[k]) return KIND_SHAPE[k];
    let h = 0;
    for (const c of k) h = (h * 31 + c.charCodeAt(0)) >>> 0;
    return SHAPES[h % SHAPES.length];
  }

  function pathShape(shape, x, y, r) {
    switch (shape) {
      case "square":
        ctx.rect(x - r * 0.85, y - r * 0.85, r * 1.7, r * 1.7);
        break;
      case "diamond":
        ctx.moveTo(x, y - r * 1.15); ctx.lineTo(x + r * 1.15, y); ctx.lineTo(x, y + r * 1.15); ctx.lineTo(x - r * 1.15, y); ctx.closePath();
        break;
      case "triangle":
        ctx.moveTo(x, y - r * 1.15); ctx.lineTo(x + r, y + r * 0.8); ctx.lineTo(x - r, y + r * 0.8); ctx.closePath();
        break;
      case "hexagon":
        for (let i = 0; i < 6; i++) {
          const a = (Math.PI / 3) * i;
          if (i === 0) ctx.moveTo(x + r * Math.cos(a), y + r * Math.sin(a)); else ctx.lineTo(x + r * Math.cos(a), y + r * Math.sin(a));
        }
        ctx.closePath();
        break;
      default:
        ctx.moveTo(x + r, y);
        ctx.arc(x, y, r, 0, 2 * Math.PI);
    }
  }

  // The canvas covers the map at the device's pixel ratio (sharp on a tablet).
  function fit() {
    const w = Math.max(1, Math.round(view.w));
    const h = Math.max(1, Math.round(view.h));
    dpr = window.devicePixelRatio || 1;
    const bw = Math.round(w * dpr);
    const bh = Math.round(h * dpr);
    if (canvas.width !== bw || canvas.height !== bh) {
      canvas.width = bw;
      canvas.height = bh;
      canvas.style.width = `${w}px`;
      canvas.style.height = `${h}px`;
    }
  }

  function labelWidth(rec, text) {
    if (rec.labelText !== text) {
      rec.labelText = text;
      rec.labelW = Math.ceil(ctx.measureText(text).width) + 2;
    }
    return rec.labelW;
  }

  // recs: the records to draw (filtered), each {id, shown: {x, y}, est, status, info,
  // trail, history?}. opts: {selected, linksFor(rec) -> bool, trailPoints, anchors (Map)}.
  function draw(recs, opts) {
    fit();
    last.frame += 1;
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, view.w, view.h);
    const w = view.w;
    const h = view.h;
    const pad = 40;
    // Project and cull.
    const on = [];
    let selRec = null;
    for (const rec of recs) {
      rec.drawnAs = null;
      rec.labelShown = false;
      if (!rec.shown) continue;
      const px = sx(rec.shown.x);
      const py = sy(rec.shown.y);
      rec.px = px;
      rec.py = py;
      if (px < -pad || py < -pad || px > w + pad || py > h + pad) continue;
      if (rec.id === opts.selected) selRec = rec;
      on.push(rec);
    }
    // Clusters.
    const singles = [];
    const clusters = [];
    if (on.length >= CLUSTER_FROM) {
      const cells = new Map();
      for (const rec of on) {
        if (rec === selRec) continue;
        const key = Math.floor(rec.px / CLUSTER_CELL) * 65536 + Math.floor(rec.py / CLUSTER_CELL) + 32768;
        let c = cells.get(key);
        if (!c) { c = []; cells.set(key, c); }
        c.push(rec);
      }
      const made = [];
      for (const [key, c] of cells) {
        if (c.length < CLUSTER_MIN) { for (const r of c) singles.push(r); continue; }
        let x = 0;
        let y = 0;
        let worst = "ok";
        for (const r of c) {
          x += r.px; y += r.py;
          r.drawnAs = "cluster";
          const st = r.history ? r.est && r.est.status : r.status;
          if ((SEVERITY[st] || 0) > SEVERITY[worst]) worst = st;
        }
        made.push({ key, px: x / c.length, py: y / c.length, n: c.length, worst, ids: c.map((r) => r.id) });
      }
      // A crowd across a cell's edge makes two clusters whose discs overlap: the smaller is
      // merged into a larger neighbour it overlaps (one pass, largest first).
      made.sort((p, q) => q.n - p.n);
      const kept = new Map();
      for (const c of made) {
        let into = null;
        for (let di = -1; di <= 1 && !into; di++) {
          for (let dj = -1; dj <= 1 && !into; dj++) {
            const o = kept.get(c.key + di * 65536 + dj);
            if (o && Math.hypot(o.px - c.px, o.py - c.py) < clusterR(o.n) + clusterR(c.n)) into = o;
          }
        }
        if (!into) { kept.set(c.key, c); clusters.push(c); continue; }
        const n = into.n + c.n;
        into.px = (into.px * into.n + c.px * c.n) / n;
        into.py = (into.py * into.n + c.py * c.n) / n;
        into.n = n;
        for (const id of c.ids) into.ids.push(id);
        if (SEVERITY[c.worst] > SEVERITY[into.worst]) into.worst = c.worst;
      }
      if (selRec) singles.push(selRec);
      singles.sort((p, q) => (p.id < q.id ? -1 : p.id > q.id ? 1 : 0));
    } else {
      for (const rec of on) singles.push(rec);
    }

    // Ellipses (95 %), under everything else of the tag.
    ctx.beginPath();
    for (const rec of singles) {
      const e = rec.ellipse;
      rec.ellipseRx = null;
      rec.drawnEllipse = null;
      if (!e) continue;
      const rx = Math.max(e.a * view.k, 0.5);
      const ry = Math.max(e.b * view.k, 0.5);
      rec.ellipseRx = rx;
      rec.drawnEllipse = e;
      if (rx < 1.5 && ry < 1.5) continue;
      // Screen y points down: a counter-clockwise angle in metres is clockwise on screen.
      const rot = -e.angle;
      ctx.moveTo(rec.px + rx * Math.cos(rot), rec.py + rx * Math.sin(rot));
      ctx.ellipse(rec.px, rec.py, rx, ry, rot, 0, 2 * Math.PI);
    }
    ctx.fillStyle = "rgba(31,111,235,0.12)";
    ctx.fill();
    ctx.strokeStyle = "rgba(31,111,235,0.7)";
    ctx.lineWidth = 1;
    ctx.stroke();

    // Trails: the last opts.trailPoints estimates, then the marker.
    for (const hist of [false, true]) {
      ctx.beginPath();
      let any = false;
      for (const rec of singles) {
        if (Boolean(rec.history) !== hist) continue;
        const tr = rec.trail;
        rec.drawnTrail = 0;
        if (!tr || !tr.length) continue;
        const n = hist ? tr.length : Math.min(tr.length, opts.trailPoints);
        const from = tr.length - n;
        ctx.moveTo(sx(tr[from].x), sy(tr[from].y));
        for (let i = from + 1; i < tr.length; i++) ctx.lineTo(sx(tr[i].x), sy(tr[i].y));
        ctx.lineTo(rec.px, rec.py);
        rec.drawnTrail = n + 1;
        any = true;
      }
      if (!any) continue;
      ctx.strokeStyle = hist ? "rgba(123,31,162,0.5)" : "rgba(31,111,235,0.45)";
      ctx.lineWidth = 2;
      ctx.lineJoin = "round";
      ctx.setLineDash([]);
      ctx.stroke();
    }

    // Links, by fate (docs/dashboard.md, "Links").
    last.links.length = 0;
    const byStyle = { used: [], replaced_nlos: [], gated: [], nlos: [] };
    for (const rec of singles) {
      if (!opts.linksFor(rec) || !rec.est || !rec.est.ranges) continue;
      for (const r of rec.est.ranges) {
        const a = opts.anchors.get(r.anchor);
        if (!a) continue;
        const likely = r.fate === "used" && typeof r.nlos_probability === "number" && r.nlos_probability >= 0.5;
        const style = likely ? "nlos" : byStyle[r.fate] ? r.fate : "gated";
        byStyle[style].push([sx(a.x), sy(a.y), rec.px, rec.py]);
        const st = LINK_STYLE[style];
        last.links.push({
          tag: rec.id, anchor: r.anchor, fate: r.fate, history: Boolean(rec.history),
          nlos: typeof r.nlos_probability === "number" ? String(r.nlos_probability) : undefined,
          dash: st.dash.length ? st.dash.join(",") : "none", stroke: st.stroke,
          measured_m: r.measured_m, used_m: r.used_m,
        });
      }
    }
    for (const [style, lines] of Object.entries(byStyle)) {
      if (!lines.length) continue;
      const st = LINK_STYLE[style];
      ctx.beginPath();
      for (const [x1, y1, x2, y2] of lines) { ctx.moveTo(x1, y1); ctx.lineTo(x2, y2); }
      ctx.strokeStyle = st.stroke;
      ctx.lineWidth = st.width;
      ctx.setLineDash(st.dash);
      ctx.stroke();
    }
    ctx.setLineDash([]);

    // Markers: one path per (fill, shape), then the rings.
    const groups = new Map();
    const rings = new Map();
    for (const rec of singles) {
      const status = rec.history ? (rec.est && rec.est.status) || "ok" : rec.status;
      const fill = rec.history ? HISTORY_FILL : STATUS_FILL[status] || STATUS_FILL.ok;
      const info = rec.info || {};
      const shape = shapeOf(info.kind);
      rec.drawnAs = "marker";
      // As drawn in this frame (the record moves on before the next one).
      rec.drawnX = rec.shown.x;
      rec.drawnY = rec.shown.y;
      rec.drawnEst = rec.est;
      rec.drawnFill = fill;
      rec.drawnShape = shape;
      rec.drawnStatus = status;
      const key = `${fill}|${shape}`;
      let g = groups.get(key);
      if (!g) { g = { fill, shape, recs: [] }; groups.set(key, g); }
      g.recs.push(rec);
      const ring = rec.id === opts.selected ? "#111111" : info.colour || "";
      if (ring) {
        let rg = rings.get(ring);
        if (!rg) { rg = []; rings.set(ring, rg); }
        rg.push(rec);
      }
    }
    for (const g of groups.values()) {
      ctx.beginPath();
      for (const rec of g.recs) pathShape(g.shape, rec.px, rec.py, MARKER_R);
      ctx.fillStyle = g.fill;
      ctx.fill();
      ctx.strokeStyle = "#ffffff";
      ctx.lineWidth = 2;
      ctx.stroke();
    }
    for (const [colour, list] of rings) {
      ctx.beginPath();
      for (const rec of list) pathShape(rec.drawnShape, rec.px, rec.py, MARKER_R + 1);
      ctx.strokeStyle = colour;
      ctx.lineWidth = 3;
      ctx.stroke();
    }

    // Clusters: a disc with the number of tags, in the colour of the worst status inside.
    ctx.font = "600 12px system-ui, sans-serif";
    ctx.textAlign = "center";
    ctx.textBaseline = "middle";
    for (const c of clusters) {
      c.r = clusterR(c.n);
      ctx.beginPath();
      ctx.arc(c.px, c.py, c.r, 0, 2 * Math.PI);
      ctx.fillStyle = c.worst === "ok" ? "rgba(31,111,235,0.85)" : STATUS_FILL[c.worst];
      ctx.fill();
      ctx.strokeStyle = "#ffffff";
      ctx.lineWidth = 2;
      ctx.stroke();
      ctx.fillStyle = "#ffffff";
      ctx.fillText(String(c.n), c.px, c.py + 0.5);
    }

    // Labels: the selected tag's first, then by id; none over another.
    ctx.font = LABEL_FONT;
    ctx.textAlign = "left";
    ctx.textBaseline = "alphabetic";
    const grid = new Map();
    // The selected tag's label first; then the clusters' discs, which no label covers; then
    // the other labels by id.
    const order = selRec && selRec.drawnAs === "marker" ? [selRec] : [];
    for (const c of clusters) order.push({ cluster: c });
    for (const rec of singles) if (rec !== selRec) order.push(rec);
    let shownN = 0;
    let hiddenN = 0;
    ctx.lineWidth = 3;
    ctx.strokeStyle = "#ffffff";
    ctx.lineJoin = "round";
    for (const rec of order) {
      if (rec.cluster) {
        const c = rec.cluster;
        const box = { lx: c.px - c.r, ly: c.py - c.r, lw: 2 * c.r, lh: 2 * c.r };
        for (let i = Math.floor(box.lx / LABEL_CELL); i <= Math.floor((box.lx + box.lw) / LABEL_CELL); i++) {
          for (let j = Math.floor(box.ly / LABEL_CELL); j <= Math.floor((box.ly + box.lh) / LABEL_CELL); j++) {
            const k = i * 65536 + j;
            let cell = grid.get(k);
            if (!cell) { cell = []; grid.set(k, cell); }
            cell.push(box);
          }
        }
        continue;
      }
      const text = (rec.info && rec.info.name) || rec.id;
      const lw = labelWidth(rec, text);
      const x0 = rec.px + LABEL_DX;
      const y0 = rec.py - 8;
      rec.lx = x0; rec.ly = y0; rec.lw = lw; rec.lh = LABEL_H;
      if (x0 > w || y0 > h || x0 + lw < 0 || y0 + LABEL_H < 0) continue;
      const i0 = Math.floor(x0 / LABEL_CELL);
      const i1 = Math.floor((x0 + lw) / LABEL_CELL);
      const j0 = Math.floor(y0 / LABEL_CELL);
      const j1 = Math.floor((y0 + LABEL_H) / LABEL_CELL);
      let clash = false;
      for (let i = i0; i <= i1 && !clash; i++) {
        for (let j = j0; j <= j1 && !clash; j++) {
          const cell = grid.get(i * 65536 + j);
          if (!cell) continue;
          for (const o of cell) {
            if (x0 < o.lx + o.lw && o.lx < x0 + lw && y0 < o.ly + o.lh && o.ly < y0 + LABEL_H) { clash = true; break; }
          }
        }
      }
      if (clash) { hiddenN += 1; continue; }
      for (let i = i0; i <= i1; i++) {
        for (let j = j0; j <= j1; j++) {
          const k = i * 65536 + j;
          let cell = grid.get(k);
          if (!cell) { cell = []; grid.set(k, cell); }
          cell.push(rec);
        }
      }
      rec.labelShown = true;
      shownN += 1;
      ctx.strokeText(text, x0 + 1, y0 + 12);
      ctx.fillStyle = rec.history ? "#4a1566" : "#0d3a80";
      ctx.fillText(text, x0 + 1, y0 + 12);
    }
    last.markers = singles;
    last.clusters = clusters;
    last.labelsShown = shownN;
    last.labelsHidden = hiddenN;
    last.k = view.k;
  }

  // What a press at (px, py) hits: the nearest marker within HIT_R, else a cluster.
  function hit(px, py) {
    let best = null;
    let bestD = HIT_R;
    for (const rec of last.markers) {
      const d = Math.hypot(rec.px - px, rec.py - py);
      if (d <= bestD) { best = rec; bestD = d; }
    }
    if (best) return { tag: best.id };
    for (const c of last.clusters) {
      if (Math.hypot(c.px - px, c.py - py) <= Math.max(c.r, HIT_R)) return { cluster: c };
    }
    return null;
  }

  // The colour of the canvas at a CSS pixel (for the tests: what is painted there).
  function pixel(px, py) {
    const d = ctx.getImageData(Math.round(px * dpr), Math.round(py * dpr), 1, 1).data;
    return [d[0], d[1], d[2], d[3]];
  }

  return { draw, hit, last, pixel, shapeOf, STATUS_FILL, HISTORY_FILL, CLUSTER_MIN, CLUSTER_FROM, CLUSTER_CELL, HIT_R };
};
