// dmdl live view: plain JavaScript, canvas drawing, no framework, nothing fetched but this
// page's own stream (dmdl/view/server.py).  Exposes, for tests and for the curious:
//   window.dmdlModeLog  every change of the mode label: {t, mode, t0, t1, seq, live, wall}
//                       (t: the run time of the change, [t0, t1]: the data span of the frame
//                       that carried it; live false for changes replayed from before the page)
//   window.dmdlStats    frames received, the page's frame rate, the server's drop counters
"use strict";
(function () {
  const WINDOW_S = 10;          // the traces show this much of the run's time
  const CAP = 24000;            // trace points kept (a 1 kHz run sends at most ~64 a frame)
  const MAX_TRANSITIONS = 8;    // shown in the list

  const $ = (id) => document.getElementById(id);
  const modeEl = $("mode"), timeEl = $("time"), statusEl = $("status"), countersEl = $("counters");
  const plantCv = $("plant"), graphCv = $("graph"), traceCv = $("traces");

  const S = {
    info: null, nx: 0, nu: 0, mode: null, t: 0, x: null, u: null, j: 0,
    // traces: a ring of rows [t, x..., u...]
    rows: [], head: 0,
    transitions: [], graph: null, cur: -1, lastEdge: null,
    ranges: {}, trail: [], ended: null,
  };
  const log = [];
  window.dmdlModeLog = log;
  const stats = { frames: 0, fps: null, fpsAvg: null, framesDropped: 0, samplesDropped: 0,
                  samplesPublished: 0, lastSeq: -1, seqGaps: 0, ended: false, hello: 0 };
  window.dmdlStats = stats;
  const arrivals = [];

  function fmt(v, d) { return (v === null || v === undefined || !isFinite(v)) ? "-" : v.toFixed(d); }

  // -- the mode label ----------------------------------------------------------------------------

  function setMode(mode, t, frame, live) {
    if (mode === null || mode === undefined) return;
    S.mode = mode;
    modeEl.textContent = mode;
    log.push({ t: t, mode: mode, t0: frame ? frame.t0 : null, t1: frame ? frame.t1 : null,
               seq: frame ? frame.seq : null, live: live, wall: performance.now() });
    moveGraph(mode);
  }

  // -- the stream ---------------------------------------------------------------------------------

  function onHello(h) {
    stats.hello += 1;
    S.info = h.info;
    S.nx = h.info.state_names.length;
    S.nu = h.info.input_names.length;
    S.rows = []; S.head = 0; S.transitions = []; S.trail = []; S.ranges = {};
    S.cur = -1; S.lastEdge = null; S.mode = null;
    log.length = 0;
    buildGraph(h.info.graph);
    $("script").textContent = h.info.script + "  (" + h.info.plant + ", " + fmt(h.info.rate_hz, 0) + " Hz" +
      (h.info.kind === "repl" ? ", REPL" : "") + ")";
    $("plant-title").textContent = "plant: " + h.info.plant;
    // the run before this page opened: replayed (live: false)
    if (h.first) setMode(h.first[1], h.first[0], null, false);
    for (const tr of h.transitions) { addTransition(tr); setMode(tr.to, tr.t, null, false); }
    // the trace so far follows in "history" events
    statusEl.textContent = "live"; statusEl.className = "status live";
    if (h.end) onEnd(h.end);
    drawAll();
  }

  function onFrame(f) {
    stats.frames += 1;
    if (stats.lastSeq >= 0 && f.seq !== stats.lastSeq + (f.merged || 1)) stats.seqGaps += 1;
    stats.lastSeq = f.seq;
    const now = performance.now();
    arrivals.push(now);
    while (arrivals.length && arrivals[0] < now - 1000) arrivals.shift();
    stats.fps = arrivals.length;
    if (stats.firstWall === undefined) stats.firstWall = now;
    if (stats.frames > 1) stats.fpsAvg = (stats.frames - 1) / ((now - stats.firstWall) / 1000);
    if (f.stats) {
      stats.framesDropped = f.stats.frames_dropped;
      stats.samplesDropped = f.stats.samples_dropped;
      stats.samplesPublished = f.stats.samples_published;
      stats.serverFps = f.stats.fps;
    }
    if (f.first && S.mode === null) setMode(f.first[1], f.first[0], f, true);
    for (const r of f.samples) pushRow(r);
    if (f.samples.length) takeRow(f.samples[f.samples.length - 1]);
    if (S.mode === null && f.mode) setMode(f.mode, f.t0, f, true);
    for (const tr of f.transitions) { addTransition(tr); setMode(tr.to, tr.t, f, true); }
    S.j = f.j;
    if (f.end) onEnd(f.end);
    drawAll();
  }

  function onEnd(summary) {
    if (summary && summary.summary) summary = summary.summary;
    S.ended = summary || {};
    stats.ended = true;
    statusEl.textContent = "ended: " + (S.ended.status || "closed");
    statusEl.className = "status ended";
  }

  function pushRow(r) {
    if (S.rows.length < CAP) S.rows.push(r); else { S.rows[S.head] = r; S.head = (S.head + 1) % CAP; }
    for (let k = 1; k < r.length; k++) {
      const g = S.ranges[k] || (S.ranges[k] = { lo: r[k], hi: r[k] });
      if (r[k] < g.lo) g.lo = r[k];
      if (r[k] > g.hi) g.hi = r[k];
    }
  }

  function takeRow(r) {
    S.t = r[0];
    S.x = r.slice(1, 1 + S.nx);
    S.u = r.slice(1 + S.nx, 1 + S.nx + S.nu);
  }

  function addTransition(tr) {
    S.transitions.push(tr);
    if (S.transitions.length > 200) S.transitions.splice(0, S.transitions.length - 200);
  }

  // -- the automaton graph ------------------------------------------------------------------------

  function baseName(n) { return n.replace(/#\d+/, ""); }

  function buildGraph(g) {
    const nodes = g.modes.map((m, i) => ({ name: m.name, base: baseName(m.name), kind: m.kind,
                                           controller: m.controller, layer: 0, row: 0, i: i }));
    const index = new Map(nodes.map((n) => [n.name, n.i]));
    const edges = [];
    for (const e of g.edges) {
      if (!index.has(e.src)) continue;
      if (e.dst === "end" && !index.has("end")) {
        index.set("end", nodes.length);
        nodes.push({ name: "end", base: "end", kind: "", controller: "", layer: 0, row: 0, i: nodes.length });
      }
      if (!index.has(e.dst)) continue;
      edges.push({ src: index.get(e.src), dst: index.get(e.dst), guard: e.guard });
    }
    S.graph = { nodes: nodes, edges: edges, index: index };
    layout();
  }

  function layout() {
    // layered: a node's layer is the longest forward path to it (the string's order)
    const G = S.graph;
    for (const n of G.nodes) n.layer = 0;
    for (const e of G.edges.slice().sort((a, b) => a.src - b.src)) {
      if (e.dst > e.src) G.nodes[e.dst].layer = Math.max(G.nodes[e.dst].layer, G.nodes[e.src].layer + 1);
    }
    const count = {};
    for (const n of G.nodes) { n.row = count[n.layer] || 0; count[n.layer] = n.row + 1; }
    G.layers = 1 + Math.max(0, ...G.nodes.map((n) => n.layer));
    G.rows = Math.max(1, ...Object.values(count));
  }

  function findNode(mode) {
    const G = S.graph;
    const nodes = G.nodes;
    for (let k = S.cur + 1; k < nodes.length; k++) if (nodes[k].name === mode || nodes[k].base === mode) return k;
    for (let k = 0; k < nodes.length; k++) if (nodes[k].name === mode || nodes[k].base === mode) return k;
    return -1;
  }

  function moveGraph(mode) {
    if (!S.graph) return;
    // the REPL's idle hold ("balance (holding)") is its hold's node
    const held = / \(holding\)$/.test(mode) ? mode.replace(/ \(holding\)$/, "") : null;
    let k = held !== null && S.cur >= 0 && S.graph.nodes[S.cur].base === held ? S.cur : findNode(mode);
    if (k < 0 && held !== null) k = findNode(held);
    if (k < 0) {
      // the REPL's graph grows: a mode the plan did not have when the page opened
      const prev = S.cur >= 0 ? S.graph.nodes[S.cur] : null;
      k = S.graph.nodes.length;
      S.graph.nodes.push({ name: mode, base: mode, kind: "", controller: "", layer: prev ? prev.layer + 1 : 0,
                           row: 0, i: k });
      if (prev) S.graph.edges.push({ src: prev.i, dst: k, guard: "" });
      layout();
    }
    S.lastEdge = S.cur >= 0 ? [S.cur, k] : null;
    S.cur = k;
  }

  function drawGraph() {
    const cv = graphCv, c = cv.getContext("2d");
    c.clearRect(0, 0, cv.width, cv.height);
    const G = S.graph;
    if (!G || !G.nodes.length) return;
    // the layers left to right, wrapped into bands top to bottom; a long string shows the
    // window of layers around the current mode
    const W = 112, H = 38, GX = 24, GY = 10, BAND_GAP = 22;
    const fit = Math.max(1, Math.floor((cv.width - 16) / (W + GX)));
    const rows = Math.max(1, Math.min(G.rows, Math.floor((cv.height - 20) / (H + GY))));
    const bandH = rows * (H + GY) + BAND_GAP;
    const bands = Math.max(1, Math.floor((cv.height - 14) / bandH));
    const span = fit * bands;
    const curLayer = S.cur >= 0 ? G.nodes[S.cur].layer : 0;
    const first = Math.max(0, Math.min(curLayer - Math.floor(span / 3), G.layers - span));
    const pos = (n) => {
      const k = n.layer - first;
      return [8 + (k % fit) * (W + GX), 8 + Math.floor(k / fit) * bandH + n.row * (H + GY)];
    };
    const visible = (n) => n.layer >= first && n.layer < first + span && n.row < rows;
    for (const e of G.edges) {
      const a = G.nodes[e.src], b = G.nodes[e.dst];
      if (!visible(a) || !visible(b)) continue;
      const [ax, ay] = pos(a), [bx, by] = pos(b);
      const hot = S.lastEdge && S.lastEdge[0] === e.src && S.lastEdge[1] === e.dst;
      c.strokeStyle = hot ? "#d9480f" : "#9aa3b5";
      c.fillStyle = c.strokeStyle;
      c.lineWidth = hot ? 2.5 : 1.2;
      const x0 = ax + W, y0 = ay + H / 2, x1 = bx, y1 = by + H / 2;
      c.beginPath();
      if (b.layer > a.layer && by === ay) {
        c.moveTo(x0, y0); c.lineTo(x1, y1);
      } else if (b.layer > a.layer && bx > ax) {
        c.moveTo(x0, y0); c.bezierCurveTo(x0 + GX / 2, y0, x1 - GX / 2, y1, x1, y1);
      } else if (b.layer > a.layer) {
        // to the next band: down, back to the left, into the node
        const yb = ay + rows * (H + GY) + BAND_GAP / 2 - 4;
        c.moveTo(x0, y0); c.lineTo(x0 + GX / 2, y0); c.lineTo(x0 + GX / 2, yb); c.lineTo(x1 - GX / 2, yb);
        c.lineTo(x1 - GX / 2, y1); c.lineTo(x1, y1);
      } else {
        c.moveTo(ax + W / 2, ay + H); c.quadraticCurveTo((ax + bx) / 2 + W / 2, ay + H + 20, bx + W / 2, by + H);
      }
      c.stroke();
      if (b.layer > a.layer) {
        c.beginPath(); c.moveTo(x1, y1); c.lineTo(x1 - 7, y1 - 4); c.lineTo(x1 - 7, y1 + 4); c.fill();
      }
    }
    for (const n of G.nodes) {
      if (!visible(n)) continue;
      const [x, y] = pos(n);
      const on = n.i === S.cur;
      c.fillStyle = on ? "#1c7ed6" : (n.name === "end" ? "#eceff4" : "#f8f9fb");
      c.strokeStyle = on ? "#0b4f8a" : "#9aa3b5";
      c.lineWidth = on ? 2.5 : 1;
      roundRect(c, x, y, W, H, 7); c.fill(); c.stroke();
      c.fillStyle = on ? "#ffffff" : "#1d2330";
      c.font = "bold 12px ui-monospace, monospace";
      c.fillText(clip(c, n.name, W - 10), x + 6, y + 15);
      c.font = "11px system-ui, sans-serif";
      c.fillStyle = on ? "#dbeeff" : "#6b7385";
      c.fillText(clip(c, n.kind ? n.kind + ": " + n.controller : "", W - 10), x + 6, y + 30);
    }
    if (first > 0 || first + span < G.layers) {
      c.fillStyle = "#6b7385"; c.font = "11px system-ui, sans-serif";
      c.fillText("layers " + (first + 1) + "-" + Math.min(G.layers, first + span) + " of " + G.layers,
                 8, cv.height - 4);
    }
  }

  function roundRect(c, x, y, w, h, r) {
    c.beginPath(); c.moveTo(x + r, y); c.arcTo(x + w, y, x + w, y + h, r); c.arcTo(x + w, y + h, x, y + h, r);
    c.arcTo(x, y + h, x, y, r); c.arcTo(x, y, x + w, y, r); c.closePath();
  }

  function clip(c, s, w) {
    if (c.measureText(s).width <= w) return s;
    while (s.length > 1 && c.measureText(s + "...").width > w) s = s.slice(0, -1);
    return s + "...";
  }

  // -- the plant ------------------------------------------------------------------------------------

  function st(name) {
    const i = S.info.state_names.indexOf(name);
    return i >= 0 && S.x ? S.x[i] : 0;
  }

  function drawPlant() {
    const cv = plantCv, c = cv.getContext("2d");
    c.clearRect(0, 0, cv.width, cv.height);
    if (!S.info || !S.x) return;
    const fam = S.info.family;
    if (fam === "rotary" || fam === "rotary2") drawRotary(c, cv, fam === "rotary2");
    else if (fam === "cart" || fam === "cart2") drawCart(c, cv, fam === "cart2");
    else if (fam === "pendulum") drawPendulum(c, cv);
    else if (fam === "torus") drawTorus(c, cv);
    else drawBars(c, cv);
    // u as a bar under the drawing, against its bound
    const um = S.info.u_max;
    for (let k = 0; k < S.nu; k++) {
      const y = cv.height - 14 - 14 * (S.nu - 1 - k), w = cv.width - 120, x0 = 80;
      c.fillStyle = "#eceff4"; c.fillRect(x0, y - 8, w, 9);
      const f = Math.max(-1, Math.min(1, (S.u[k] || 0) / (um[k] || um[0] || 1)));
      c.fillStyle = Math.abs(f) > 0.999 ? "#e03131" : "#f08c00";
      c.fillRect(x0 + w / 2, y - 8, f * w / 2, 9);
      c.fillStyle = "#1d2330"; c.font = "12px ui-monospace, monospace";
      c.fillText(S.info.input_names[k] + " " + fmt(S.u[k], 2), 6, y);
    }
  }

  // rotary pendulum: the arm turns in the horizontal plane (theta1), the link swings in the
  // plane normal to the arm (theta2, 0 up); drawn in perspective from above and in front
  function drawRotary(c, cv, two) {
    const p = S.info.params, L1 = p.L1 || 0.4, L2 = two ? (p.L2 || 0.3) : 0.9 * L1, L3 = 0.85 * L2;
    const th1 = st("theta1"), th2 = st("theta2"), th3 = two ? st("theta3") : 0;
    const scale = 0.36 * cv.height / Math.max(L1, L2 + (two ? L3 : 0)), el = 0.42, f = 3.2 * L1;
    const cx = cv.width / 2, cy = cv.height * 0.55;
    const proj = (X, Y, Z) => {
      const depth = Y * Math.cos(el) - Z * Math.sin(el);
      const k = f / (f + depth);
      return [cx + scale * k * X, cy - scale * k * (Z * Math.cos(el) + Y * Math.sin(el))];
    };
    // the arm's circle and the base
    c.strokeStyle = "#c5cbd6"; c.setLineDash([4, 4]); c.lineWidth = 1; c.beginPath();
    for (let a = 0; a <= 64; a++) {
      const q = proj(L1 * Math.cos(a / 32 * Math.PI), L1 * Math.sin(a / 32 * Math.PI), 0);
      a ? c.lineTo(q[0], q[1]) : c.moveTo(q[0], q[1]);
    }
    c.stroke(); c.setLineDash([]);
    const base = proj(0, 0, -0.35 * L1), hub = proj(0, 0, 0);
    c.fillStyle = "#495057"; c.fillRect(base[0] - 18, base[1], 36, 26);
    line(c, base, hub, "#495057", 8);
    const P = [L1 * Math.cos(th1), L1 * Math.sin(th1), 0], T = [-Math.sin(th1), Math.cos(th1), 0];
    const Q = [P[0] + L2 * Math.sin(th2) * T[0], P[1] + L2 * Math.sin(th2) * T[1], L2 * Math.cos(th2)];
    const sP = proj(...P), sQ = proj(...Q);
    line(c, hub, sP, "#1c7ed6", 9);
    line(c, sP, sQ, "#d9480f", 7);
    dot(c, sP, 6, "#0b4f8a");
    if (two) {
      const R = [Q[0] + L3 * Math.sin(th3) * T[0], Q[1] + L3 * Math.sin(th3) * T[1], Q[2] + L3 * Math.cos(th3)];
      const sR = proj(...R);
      line(c, sQ, sR, "#2f9e44", 6);
      dot(c, sQ, 5, "#862e0b"); dot(c, sR, 6, "#2f9e44");
    } else dot(c, sQ, 7, "#862e0b");
    dot(c, hub, 5, "#1d2330");
    label(c, "theta1 " + fmt(th1, 3) + "   theta2 " + fmt(th2, 3) + (two ? "   theta3 " + fmt(th3, 3) : ""));
  }

  function drawCart(c, cv, two) {
    const x = st("theta1"), th2 = st("theta2"), th3 = two ? st("theta3") : 0;
    const i1 = S.info.state_names.indexOf("theta1") + 1;
    const g = S.ranges[i1] || { lo: -1, hi: 1 };
    const half = Math.max(1, Math.abs(g.lo), Math.abs(g.hi)) * 1.15;
    const W = cv.width - 80, cx = cv.width / 2, ground = cv.height * 0.66;
    const sx = cx + (x / half) * W / 2;
    const Lp = cv.height * (two ? 0.26 : 0.42);
    c.strokeStyle = "#868e96"; c.lineWidth = 2; c.beginPath(); c.moveTo(40, ground + 16); c.lineTo(cv.width - 40, ground + 16); c.stroke();
    c.fillStyle = "#1c7ed6"; roundRect(c, sx - 34, ground - 12, 68, 26, 4); c.fill();
    dot(c, [sx - 20, ground + 16], 6, "#343a40"); dot(c, [sx + 20, ground + 16], 6, "#343a40");
    const P = [sx, ground - 4], Q = [P[0] + Lp * Math.sin(th2), P[1] - Lp * Math.cos(th2)];
    line(c, P, Q, "#d9480f", 7);
    if (two) {
      const R = [Q[0] + 0.8 * Lp * Math.sin(th3), Q[1] - 0.8 * Lp * Math.cos(th3)];
      line(c, Q, R, "#2f9e44", 6); dot(c, R, 6, "#2f9e44");
    }
    dot(c, Q, 7, "#862e0b"); dot(c, P, 5, "#1d2330");
    label(c, "position " + fmt(x, 3) + "   theta2 " + fmt(th2, 3) + (two ? "   theta3 " + fmt(th3, 3) : ""));
  }

  function drawPendulum(c, cv) {
    const xs = st(S.info.state_names[0]);  // (2.5): measured from the bottom
    const P = [cv.width / 2, cv.height * 0.45], L = cv.height * 0.32;
    const Q = [P[0] + L * Math.sin(xs), P[1] + L * Math.cos(xs)];
    c.strokeStyle = "#dee2e6"; c.lineWidth = 1; c.beginPath(); c.arc(P[0], P[1], L, 0, 2 * Math.PI); c.stroke();
    line(c, P, Q, "#d9480f", 7); dot(c, Q, 11, "#862e0b"); dot(c, P, 5, "#1d2330");
    label(c, S.info.state_names[0] + " " + fmt(xs, 3) + "  (" + fmt(xs / (2 * Math.PI), 2) + " turns)");
  }

  function drawTorus(c, cv) {
    const a = st("theta1"), b = st("theta2"), R = 1, r = 0.42, el = 1.0;
    const cx = cv.width / 2, cy = cv.height * 0.45;
    const s = Math.min(0.85 * (cv.width / 2) / (R + r),
                       0.85 * (cv.height / 2 - 30) / ((R + r) * Math.sin(el) + r * Math.cos(el)));
    const proj = (u, v) => {
      const X = (R + r * Math.cos(v)) * Math.cos(u), Y = (R + r * Math.cos(v)) * Math.sin(u), Z = r * Math.sin(v);
      return [cx + s * X, cy - s * (Z * Math.cos(el) + Y * Math.sin(el))];
    };
    c.strokeStyle = "#c5cbd6"; c.lineWidth = 1;
    for (let k = 0; k < 12; k++) ring(c, (t) => proj(k / 6 * Math.PI, t));
    for (let k = 0; k < 6; k++) ring(c, (t) => proj(t, k / 3 * Math.PI));
    S.trail.push(proj(a, b)); if (S.trail.length > 400) S.trail.shift();
    c.strokeStyle = "#f08c00"; c.lineWidth = 2; c.beginPath();
    S.trail.forEach((q, i) => (i ? c.lineTo(q[0], q[1]) : c.moveTo(q[0], q[1]))); c.stroke();
    dot(c, proj(a, b), 8, "#d9480f");
    label(c, "theta1 " + fmt(a, 3) + "   theta2 " + fmt(b, 3));
  }

  function ring(c, at) {
    c.beginPath();
    for (let k = 0; k <= 48; k++) { const q = at(k / 24 * Math.PI); k ? c.lineTo(q[0], q[1]) : c.moveTo(q[0], q[1]); }
    c.stroke();
  }

  // any other plant: one bar a state, scaled by the largest magnitude it has had
  function drawBars(c, cv) {
    const n = S.nx, h = Math.min(34, (cv.height - 70) / Math.max(1, n)), x0 = 110, w = cv.width - 150;
    for (let k = 0; k < n; k++) {
      const y = 20 + k * h, g = S.ranges[k + 1] || { lo: -1, hi: 1 };
      const m = Math.max(1e-9, Math.abs(g.lo), Math.abs(g.hi)), f = S.x[k] / m;
      c.fillStyle = "#eceff4"; c.fillRect(x0, y, w, h * 0.6);
      c.fillStyle = "#1c7ed6"; c.fillRect(x0 + w / 2, y, f * w / 2, h * 0.6);
      c.fillStyle = "#1d2330"; c.font = "12px ui-monospace, monospace";
      c.fillText(S.info.state_names[k] + " " + fmt(S.x[k], 3), 6, y + h * 0.5);
    }
  }

  function line(c, a, b, colour, width) {
    c.strokeStyle = colour; c.lineWidth = width; c.lineCap = "round";
    c.beginPath(); c.moveTo(a[0], a[1]); c.lineTo(b[0], b[1]); c.stroke();
  }

  function dot(c, p, r, colour) { c.fillStyle = colour; c.beginPath(); c.arc(p[0], p[1], r, 0, 2 * Math.PI); c.fill(); }

  function label(c, text) { c.fillStyle = "#495057"; c.font = "12px ui-monospace, monospace"; c.fillText(text, 8, 16); }

  // -- the traces -----------------------------------------------------------------------------------

  const COLOURS = ["#d9480f", "#1c7ed6", "#2f9e44", "#ae3ec9", "#f08c00", "#0c8599", "#e64980", "#5c940d"];

  function ordered() {
    return S.rows.length < CAP ? S.rows : S.rows.slice(S.head).concat(S.rows.slice(0, S.head));
  }

  function drawTraces() {
    const cv = traceCv, c = cv.getContext("2d");
    if (!S.info) return;
    const lanes = [];
    for (let k = 0; k < S.nu; k++) lanes.push({ col: 1 + S.nx + k, name: S.info.input_names[k], bound: S.info.u_max[k] });
    for (let k = 0; k < S.nx; k++) lanes.push({ col: 1 + k, name: S.info.state_names[k] });
    const laneH = 44, top = 4;
    const want = top + lanes.length * laneH + 16;
    if (cv.height !== want) cv.height = want;
    c.clearRect(0, 0, cv.width, cv.height);
    const rows = ordered();
    const t1 = S.t, t0 = t1 - WINDOW_S, x0 = 130, w = cv.width - x0 - 10;
    let first = rows.length;
    for (let i = rows.length - 1; i >= 0; i--) { if (rows[i][0] < t0) break; first = i; }
    const vis = rows.slice(Math.max(0, first - 1));
    // the transitions in the window, as vertical lines
    c.strokeStyle = "#e9ecef"; c.lineWidth = 1;
    for (const tr of S.transitions) {
      if (tr.t < t0 || tr.t > t1) continue;
      const X = x0 + (tr.t - t0) / WINDOW_S * w;
      c.beginPath(); c.moveTo(X, top); c.lineTo(X, top + lanes.length * laneH); c.stroke();
    }
    lanes.forEach((ln, k) => {
      const y = top + k * laneH, h = laneH - 8;
      let lo = Infinity, hi = -Infinity;
      for (const r of vis) { const v = r[ln.col]; if (v < lo) lo = v; if (v > hi) hi = v; }
      if (ln.bound !== undefined) { lo = Math.min(lo, -ln.bound); hi = Math.max(hi, ln.bound); }
      if (!isFinite(lo)) { lo = -1; hi = 1; }
      if (hi - lo < 1e-9) { lo -= 0.5; hi += 0.5; }
      c.strokeStyle = "#f1f3f5"; c.strokeRect(x0, y, w, h);
      c.fillStyle = "#1d2330"; c.font = "12px ui-monospace, monospace";
      const last = vis.length ? vis[vis.length - 1][ln.col] : NaN;
      c.fillText(ln.name, 6, y + 14);
      c.fillStyle = "#6b7385"; c.fillText(fmt(last, 3), 6, y + 30);
      c.font = "10px ui-monospace, monospace"; c.fillText(fmt(hi, 2), x0 + 2, y + 10); c.fillText(fmt(lo, 2), x0 + 2, y + h - 2);
      c.strokeStyle = COLOURS[k % COLOURS.length]; c.lineWidth = 1.4; c.beginPath();
      let started = false;
      for (const r of vis) {
        const X = x0 + (r[0] - t0) / WINDOW_S * w, Y = y + h - (r[ln.col] - lo) / (hi - lo) * h;
        if (X < x0) continue;
        started ? c.lineTo(X, Y) : c.moveTo(X, Y); started = true;
      }
      c.stroke();
    });
    c.fillStyle = "#6b7385"; c.font = "11px ui-monospace, monospace";
    c.fillText("t = " + fmt(Math.abs(t0) < 0.05 ? 0 : t0, 1) + " s", x0, cv.height - 3);
    c.fillText(fmt(t1, 1) + " s", x0 + w - 40, cv.height - 3);
  }

  // -- the rest ------------------------------------------------------------------------------------

  function drawList() {
    const ol = $("transitions");
    const last = S.transitions.slice(-MAX_TRANSITIONS).reverse();
    ol.textContent = "";
    last.forEach((tr, i) => {
      const li = document.createElement("li");
      li.textContent = "t = " + fmt(tr.t, 3) + " s  " + tr.from + " -> " + tr.to + "  [" + tr.guard + "]";
      if (i === 0) li.className = "new";
      ol.appendChild(li);
    });
  }

  function drawAll() {
    const d = S.info ? S.info.duration_s : null;
    timeEl.textContent = fmt(S.t, 2) + (d ? " / " + fmt(d, 1) : "") + " s   j = " + S.j;
    countersEl.textContent = "frames " + stats.frames + "   " + (stats.fps === null ? "-" : stats.fps) + " frames/s" +
      "   dropped frames " + stats.framesDropped + "   dropped samples " + stats.samplesDropped +
      " of " + stats.samplesPublished;
    drawPlant(); drawGraph(); drawTraces(); drawList();
  }

  const es = new EventSource("stream");
  es.addEventListener("hello", (e) => onHello(JSON.parse(e.data)));
  es.addEventListener("history", (e) => {
    const rows = JSON.parse(e.data);
    for (const r of rows) pushRow(r);
    if (rows.length) takeRow(rows[rows.length - 1]);
    drawAll();
  });
  es.addEventListener("frame", (e) => onFrame(JSON.parse(e.data)));
  es.addEventListener("end", (e) => { onEnd(JSON.parse(e.data)); es.close(); drawAll(); });
  es.onerror = () => {
    if (S.ended) { es.close(); return; }
    statusEl.textContent = "disconnected"; statusEl.className = "status lost";
  };
})();
