// skylane's operator dashboard: one page, no dependencies, no build step.
//
// Data: /api/events (server-sent events). The first event is a `snapshot` (routes, flights,
// trails, alerts, the report's totals); then one `delta` per tick with what changed. A
// page that falls behind gets a fresh snapshot. Finished flights are replayed from
// /api/flights/DRONE/FLIGHT, camera thumbnails come from /api/thumbnails/DRONE.
//
// Drawing: one canvas per route. The route, the world's outline, the scale bar and the
// overview are drawn into an offscreen layer when the view changes; trails into another
// layer, incrementally as points arrive; each animation frame draws the two layers and
// the drones (interpolated between ticks). Tables are refreshed twice a second.
"use strict";

(() => {
  const STATES = ["flying", "failsafe", "landing", "landed_failsafe", "crashed", "done", "lost"];
  const COLORS = {
    flying: "#2196f3", failsafe: "#ff9800", landing: "#ffb74d", landed_failsafe: "#8d6e63",
    crashed: "#e53935", done: "#43a047", lost: "#9e9e9e",
  };
  const ROUTE_COLOR = "#d32f2f";
  const REPLAY_COLOR = "#7b1fa2";
  const TABLE_MS = 500;          // tables refresh at most this often
  const MAX_ROWS = 200;          // drone rows shown (alerting first); the filter narrows
  const MAX_CAMERAS = 8;         // camera tiles
  const MAX_FINISHED = 30;       // finished flights listed
  const MAX_ALERTS = 100;        // alerts listed
  const MAX_HISTORY_ROWS = 60;   // history panel: trend rows shown (newest day first)
  const HISTORY_POLL_MS = 10000; // history panel: how often the database's figures are read
  const LABELS_UP_TO = 30;       // drone ids drawn on a map with at most this many drones
  const REPLAY_SPEED = 8;        // replay: flight seconds per wall-clock second
  const STALE_MS = 2000;         // no message for this long: the connection is stale

  const $ = (id) => document.getElementById(id);
  const el = (tag, cls, text) => {
    const e = document.createElement(tag);
    if (cls) e.className = cls;
    if (text !== undefined) e.textContent = text;
    return e;
  };
  const fmt = (v, d = 2) => (v === null || v === undefined || !isFinite(v) ? "–" : v.toFixed(d));
  const key = (d, f) => d + "/" + f;

  const S = {
    settings: { alerts: { cross_track_m: 2, gap_s: 2 }, tick_ms: 100 },
    offset: 0,            // server clock − this clock, ms
    tick: 0,
    routes: new Map(),    // name → card
    flights: new Map(),   // key → { f, from, to, t0, t1 }
    trails: new Map(),    // key → [[x, y, t, state], …]
    alerts: new Map(),    // id → alert
    totals: null,
    thumbs: new Map(),    // drone → version
    lastMsg: 0,
    tablesDue: true,
    pendingLatency: null,
    stats: { frames: 0, fps: 0, fpsWindow: [], latency: [], deltas: 0, snapshots: 0, drawMs: [] },
  };

  // ---- maps ------------------------------------------------------------------------------

  function niceLength(m) {
    const p = Math.pow(10, Math.floor(Math.log10(m)));
    for (const k of [5, 2, 1]) if (k * p <= m) return k * p;
    return p;
  }

  function makeCard(shape) {
    const card = el("div", "route-card");
    card.dataset.route = shape.name;
    const h = el("h3");
    h.append(el("span", "name", "route " + shape.name));
    h.append(el("span", "world", shape.known
      ? `${shape.world} world, seed ${shape.seed} · ${shape.length_m.toFixed(1)} m · ${shape.waypoints.length} waypoints`
      : "route file not found on the ground: flights only"));
    const canvas = el("canvas");
    canvas.setAttribute("aria-label", "map of route " + shape.name);
    const figs = el("div", "route-figs");
    const replay = el("div", "replay");
    const play = el("button", null, "pause");
    const slider = el("input");
    slider.type = "range"; slider.min = "0"; slider.max = "1000"; slider.value = "0";
    const info = el("span", "replay-info");
    const close = el("button", null, "close replay");
    replay.append(play, slider, info, close);
    card.append(h, canvas, figs, replay);
    $("maps").append(card);
    const c = {
      shape, card, canvas, figs, replayBox: replay, replayInfo: info, slider,
      view: null, staticLayer: document.createElement("canvas"),
      trailLayer: document.createElement("canvas"), w: 0, h: 0, dpr: 1, replay: null,
    };
    play.addEventListener("click", () => {
      if (!c.replay) return;
      c.replay.playing = !c.replay.playing;
      c.replay.wall0 = performance.now(); c.replay.t0 = c.replay.t;
      play.textContent = c.replay.playing ? "pause" : "play";
    });
    slider.addEventListener("input", () => {
      if (!c.replay) return;
      c.replay.t = c.replay.tEnd * slider.value / 1000;
      c.replay.wall0 = performance.now(); c.replay.t0 = c.replay.t;
    });
    close.addEventListener("click", () => { c.replay = null; replay.classList.remove("on"); });
    c.playButton = play;
    return c;
  }

  function routeCard(name) {
    let c = S.routes.get(name);
    if (!c) {
      c = makeCard({ name, known: false, waypoints: [], world: "", seed: 0, length_m: 0, world_bounds: [[0, 0], [0, 0]] });
      S.routes.set(name, c);
    }
    return c;
  }

  function flightsOn(route) {
    const out = [];
    for (const [k, v] of S.flights) if (v.f.route === route) out.push([k, v]);
    return out;
  }

  // The view: the route, every trail and drone on it, with a margin; equal scale on x and y.
  function wantedBounds(c) {
    let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
    const add = (x, y) => { if (isFinite(x) && isFinite(y)) { x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y); } };
    for (const w of c.shape.waypoints) add(w[0], w[1]);
    for (const [k, v] of flightsOn(c.shape.name)) {
      if (v.f.pose) add(v.f.pose[0], v.f.pose[1]);
      for (const p of S.trails.get(k) || []) add(p[0], p[1]);
    }
    if (c.replay) for (const p of c.replay.path) add(p[0], p[1]);
    if (!isFinite(x0)) { x0 = -10; x1 = 10; y0 = -10; y1 = 10; }
    return [x0, y0, x1, y1];
  }

  function fitView(c) {
    const [x0, y0, x1, y1] = wantedBounds(c);
    const span = Math.max(x1 - x0, y1 - y0, 10);
    const m = Math.max(span * 0.12, 4);
    c.view = { x0: x0 - m, y0: y0 - m, x1: x1 + m, y1: y1 + m };
  }

  function inView(c, x, y) {
    const v = c.view;
    return v && x >= v.x0 && x <= v.x1 && y >= v.y0 && y <= v.y1;
  }

  function transform(c) {
    const v = c.view;
    const pad = 18;
    const s = Math.min((c.w - 2 * pad) / (v.x1 - v.x0), (c.h - 2 * pad) / (v.y1 - v.y0));
    const cx = (v.x0 + v.x1) / 2, cy = (v.y0 + v.y1) / 2;
    return { s, X: (x) => c.w / 2 + (x - cx) * s, Y: (y) => c.h / 2 - (y - cy) * s };
  }

  function sizeLayers(c) {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(200, Math.round(c.canvas.clientWidth));
    const h = Math.max(200, Math.round(c.canvas.clientHeight));
    if (w === c.w && h === c.h && dpr === c.dpr) return false;
    c.w = w; c.h = h; c.dpr = dpr;
    for (const cv of [c.canvas, c.staticLayer, c.trailLayer]) {
      cv.width = Math.round(w * dpr); cv.height = Math.round(h * dpr);
    }
    return true;
  }

  function drawStatic(c) {
    const g = c.staticLayer.getContext("2d");
    g.setTransform(c.dpr, 0, 0, c.dpr, 0, 0);
    g.clearRect(0, 0, c.w, c.h);
    const T = transform(c);
    // Grid every "nice" distance.
    const step = niceLength((c.view.x1 - c.view.x0) / 8);
    g.strokeStyle = "#eef1f4"; g.lineWidth = 1;
    g.beginPath();
    for (let x = Math.ceil(c.view.x0 / step) * step; x <= c.view.x1; x += step) { g.moveTo(T.X(x), 0); g.lineTo(T.X(x), c.h); }
    for (let y = Math.ceil(c.view.y0 / step) * step; y <= c.view.y1; y += step) { g.moveTo(0, T.Y(y)); g.lineTo(c.w, T.Y(y)); }
    g.stroke();
    const sh = c.shape;
    if (sh.known) {
      // The world's outline (where it is in view).
      const [[wx0, wy0], [wx1, wy1]] = sh.world_bounds;
      g.strokeStyle = "#90a4ae"; g.setLineDash([6, 4]); g.lineWidth = 1.5;
      g.strokeRect(T.X(wx0), T.Y(wy1), (wx1 - wx0) * T.s, (wy1 - wy0) * T.s);
      g.setLineDash([]);
      // The planned polyline and its waypoints.
      g.strokeStyle = ROUTE_COLOR; g.lineWidth = 2; g.globalAlpha = 0.75;
      g.beginPath();
      sh.waypoints.forEach((w, i) => (i ? g.lineTo(T.X(w[0]), T.Y(w[1])) : g.moveTo(T.X(w[0]), T.Y(w[1]))));
      g.stroke(); g.globalAlpha = 1;
      g.font = "11px system-ui, sans-serif"; g.textBaseline = "bottom";
      sh.waypoints.forEach((w, i) => {
        g.fillStyle = ROUTE_COLOR;
        g.beginPath(); g.arc(T.X(w[0]), T.Y(w[1]), 4.5, 0, 2 * Math.PI); g.fill();
        g.fillStyle = "#7f1d1d";
        g.fillText(i === 0 ? "start" : i === sh.waypoints.length - 1 ? "goal" : "wp " + i, T.X(w[0]) + 6, T.Y(w[1]) - 3);
      });
    }
    // Scale bar and north arrow.
    const len = niceLength(80 / T.s);
    const px = len * T.s, bx = 14, by = c.h - 14;
    g.strokeStyle = "#37474f"; g.lineWidth = 2;
    g.beginPath(); g.moveTo(bx, by); g.lineTo(bx + px, by); g.moveTo(bx, by - 4); g.lineTo(bx, by + 1); g.moveTo(bx + px, by - 4); g.lineTo(bx + px, by + 1); g.stroke();
    g.fillStyle = "#37474f"; g.font = "11px system-ui, sans-serif"; g.textBaseline = "bottom";
    g.fillText(len + " m", bx + px + 6, by + 5);
    g.fillText("N ↑", c.w - 34, 16);
    // Overview: the world's outline, the route and this view.
    if (sh.known) {
      const [[wx0, wy0], [wx1, wy1]] = sh.world_bounds;
      const ow = 90, oh = 90, ox = c.w - ow - 10, oy = c.h - oh - 10;
      const os = Math.min(ow / (wx1 - wx0), oh / (wy1 - wy0));
      const OX = (x) => ox + (x - wx0) * os, OY = (y) => oy + oh - (y - wy0) * os;
      g.fillStyle = "rgba(255,255,255,0.9)"; g.fillRect(ox - 4, oy - 4, ow + 8, oh + 8);
      g.strokeStyle = "#90a4ae"; g.lineWidth = 1; g.strokeRect(OX(wx0), OY(wy1), (wx1 - wx0) * os, (wy1 - wy0) * os);
      g.strokeStyle = ROUTE_COLOR; g.beginPath();
      sh.waypoints.forEach((w, i) => (i ? g.lineTo(OX(w[0]), OY(w[1])) : g.moveTo(OX(w[0]), OY(w[1]))));
      g.stroke();
      const v = c.view;
      g.strokeStyle = "#37474f"; g.strokeRect(OX(v.x0), OY(v.y1), Math.max(2, (v.x1 - v.x0) * os), Math.max(2, (v.y1 - v.y0) * os));
    }
  }

  function strokeTrail(g, T, pts, from) {
    // Consecutive segments of one colour go into one path.
    let color = null;
    for (let i = Math.max(1, from); i < pts.length; i++) {
      const a = pts[i - 1], b = pts[i];
      const col = COLORS[STATES[b[3]]] || COLORS.lost;
      if (col !== color) {
        if (color) g.stroke();
        color = col; g.strokeStyle = col; g.beginPath(); g.moveTo(T.X(a[0]), T.Y(a[1]));
      }
      g.lineTo(T.X(b[0]), T.Y(b[1]));
    }
    if (color) g.stroke();
  }

  function drawTrails(c) {
    const g = c.trailLayer.getContext("2d");
    g.setTransform(c.dpr, 0, 0, c.dpr, 0, 0);
    g.clearRect(0, 0, c.w, c.h);
    g.lineWidth = 1.6; g.lineJoin = "round"; g.globalAlpha = 0.8;
    const T = transform(c);
    for (const [k] of flightsOn(c.shape.name)) strokeTrail(g, T, S.trails.get(k) || [], 1);
  }

  function rebuild(c) {
    sizeLayers(c);
    fitView(c);
    drawStatic(c);
    drawTrails(c);
    c.dirty = true;
  }

  function appendTrail(c, pts, from) {
    if (!c.view) return;
    const g = c.trailLayer.getContext("2d");
    g.setTransform(c.dpr, 0, 0, c.dpr, 0, 0);
    g.lineWidth = 1.6; g.lineJoin = "round"; g.globalAlpha = 0.8;
    strokeTrail(g, transform(c), pts, from);
  }

  function interpolated(v, now) {
    const p = v.f.pose;
    if (!p) return null;
    if (!v.from || v.t1 <= v.t0) return p;
    const a = Math.min(1, Math.max(0, (now - v.t0) / (v.t1 - v.t0)));
    return [v.from[0] + (p[0] - v.from[0]) * a, v.from[1] + (p[1] - v.from[1]) * a, p[2], p[3]];
  }

  function drawCard(c, now) {
    if (sizeLayers(c) || !c.view) rebuild(c);
    const g = c.canvas.getContext("2d");
    g.setTransform(c.dpr, 0, 0, c.dpr, 0, 0);
    g.clearRect(0, 0, c.w, c.h);
    g.drawImage(c.staticLayer, 0, 0, c.w, c.h);
    g.drawImage(c.trailLayer, 0, 0, c.w, c.h);
    const T = transform(c);
    const on = flightsOn(c.shape.name);
    const byColor = new Map();
    const labels = [];
    let moving = false;
    for (const [, v] of on) {
      const p = interpolated(v, now);
      if (!p) continue;
      if (v.t1 > now) moving = true;
      const x = T.X(p[0]), y = T.Y(p[1]);
      const col = COLORS[v.f.state] || COLORS.lost;
      if (!byColor.has(col)) byColor.set(col, new Path2D());
      const path = byColor.get(col);
      if (v.f.ended || !isFinite(p[3]) || (p[3] === 0 && p[2] === 0)) {
        path.moveTo(x + 4, y); path.arc(x, y, 4, 0, 2 * Math.PI);
      } else {
        // An arrow along the heading (yaw from north, clockwise).
        const sx = Math.sin(p[3]), sy = -Math.cos(p[3]);
        const r = 8;
        path.moveTo(x + sx * r, y + sy * r);
        path.lineTo(x - sx * r * 0.6 - sy * r * 0.55, y - sy * r * 0.6 + sx * r * 0.55);
        path.lineTo(x - sx * r * 0.25, y - sy * r * 0.25);
        path.lineTo(x - sx * r * 0.6 + sy * r * 0.55, y - sy * r * 0.6 - sx * r * 0.55);
        path.closePath();
      }
      if (on.length <= LABELS_UP_TO) labels.push([x, y, v.f.drone_id]);
    }
    g.lineWidth = 1; g.strokeStyle = "#ffffff";
    for (const [col, path] of byColor) { g.fillStyle = col; g.fill(path); g.stroke(path); }
    g.fillStyle = "#263238"; g.font = "11px system-ui, sans-serif"; g.textBaseline = "middle";
    for (const [x, y, id] of labels) g.fillText(id, x + 10, y - 8);
    if (c.replay) moving = drawReplay(c, g, T, now) || moving;
    return moving;
  }

  function drawReplay(c, g, T, now) {
    const r = c.replay;
    if (r.playing) {
      r.t = Math.min(r.tEnd, r.t0 + (now - r.wall0) / 1000 * REPLAY_SPEED);
      if (r.t >= r.tEnd) { r.playing = false; c.playButton.textContent = "play"; }
      c.slider.value = String(Math.round(1000 * r.t / Math.max(r.tEnd, 1e-9)));
    }
    g.strokeStyle = REPLAY_COLOR; g.lineWidth = 2.5; g.globalAlpha = 0.9;
    g.beginPath();
    let last = null;
    for (const p of r.path) {
      if (p[2] > r.t) break;
      if (last) g.lineTo(T.X(p[0]), T.Y(p[1])); else g.moveTo(T.X(p[0]), T.Y(p[1]));
      last = p;
    }
    g.stroke(); g.globalAlpha = 1;
    if (last) {
      g.fillStyle = REPLAY_COLOR;
      g.beginPath(); g.arc(T.X(last[0]), T.Y(last[1]), 6, 0, 2 * Math.PI); g.fill();
    }
    c.replayInfo.textContent = `replay ${r.drone} ${r.flight}: ${r.t.toFixed(1)} / ${r.tEnd.toFixed(1)} s, ${r.outcome}`;
    return r.playing;
  }

  async function startReplay(drone, flight) {
    const res = await fetch(`/api/flights/${encodeURIComponent(drone)}/${encodeURIComponent(flight)}`);
    if (!res.ok) return;
    const f = await res.json();
    const c = routeCard(f.route);
    // Arrival order is not time order after a gap was filled late.
    const path = f.path.filter((p) => p.every(isFinite)).sort((a, b) => a[2] - b[2]);
    c.replay = {
      drone, flight, path, t: 0, t0: 0, wall0: performance.now(), playing: true,
      tEnd: path.length ? path[path.length - 1][2] : 0,
      outcome: f.outcome_text || f.outcome || f.state,
    };
    c.playButton.textContent = "pause";
    c.replayBox.classList.add("on");
    rebuild(c);
    c.card.scrollIntoView({ block: "nearest" });
  }

  // ---- data ------------------------------------------------------------------------------

  function setFlight(f, now) {
    const k = key(f.drone_id, f.flight_id);
    const v = S.flights.get(k);
    if (!v) {
      S.flights.set(k, { f, from: null, t0: now, t1: now });
    } else {
      const p = interpolated(v, now);
      v.from = p; v.t0 = now; v.t1 = now + S.settings.tick_ms; v.f = f;
    }
    const c = routeCard(f.route);
    if (f.pose && !inView(c, f.pose[0], f.pose[1])) c.needsFit = true;
    c.dirty = true;
  }

  function addTrail(part) {
    const k = key(part.drone_id, part.flight_id);
    let t = S.trails.get(k);
    if (!t) { t = []; S.trails.set(k, t); }
    const from = t.length;
    for (const p of part.points) t.push(p);
    const v = S.flights.get(k);
    const c = v && S.routes.get(v.f.route);
    if (!c) return;
    for (const p of part.points) if (!inView(c, p[0], p[1])) c.needsFit = true;
    if (!c.needsFit) appendTrail(c, t, Math.max(1, from));
    c.dirty = true;
  }

  function setRoute(shape) {
    const c = S.routes.get(shape.name);
    if (c) {
      c.shape = shape;
      c.card.querySelector("h3 .world").textContent = shape.known
        ? `${shape.world} world, seed ${shape.seed} · ${shape.length_m.toFixed(1)} m · ${shape.waypoints.length} waypoints` : "";
      c.needsFit = true;
    } else {
      S.routes.set(shape.name, makeCard(shape));
    }
  }

  function onSnapshot(m) {
    S.stats.snapshots++;
    S.offset = m.now_ms - Date.now();
    S.settings = m.settings;
    S.tick = m.tick;
    S.flights.clear(); S.trails.clear(); S.alerts.clear(); S.thumbs.clear();
    const now = performance.now();
    for (const r of m.routes) setRoute(r);
    for (const f of m.flights) setFlight(f, now);
    for (const t of m.trails) S.trails.set(key(t.drone_id, t.flight_id), t.points.slice());
    for (const a of m.alerts) S.alerts.set(a.id, a);
    for (const [d, v] of Object.entries(m.thumbnails)) S.thumbs.set(d, v);
    S.totals = m.totals;
    for (const c of S.routes.values()) c.needsFit = true;
    S.tablesDue = true;
  }

  function onDelta(m) {
    S.stats.deltas++;
    S.offset = m.now_ms - Date.now();
    S.tick = m.tick;
    const now = performance.now();
    for (const r of m.routes) setRoute(r);
    for (const f of m.flights) setFlight(f, now);
    for (const t of m.trails) addTrail(t);
    for (const a of m.alerts) S.alerts.set(a.id, a);
    for (const [d, v] of Object.entries(m.thumbnails)) S.thumbs.set(d, v);
    if (m.totals) S.totals = m.totals;
    if (m.flights.length || m.alerts.length || m.totals || Object.keys(m.thumbnails).length) S.tablesDue = true;
    if (m.newest_sample_ms) S.pendingLatency = m.newest_sample_ms;
    // Keep at most the active and the newest cleared alerts.
    if (S.alerts.size > 2 * MAX_ALERTS) {
      const cleared = [...S.alerts.values()].filter((a) => a.cleared_ms).sort((a, b) => a.cleared_ms - b.cleared_ms);
      for (const a of cleared.slice(0, S.alerts.size - MAX_ALERTS)) S.alerts.delete(a.id);
    }
  }

  // ---- tables ----------------------------------------------------------------------------

  function serverNow() { return Date.now() + S.offset; }

  function age(ms) {
    if (!ms) return "–";
    const s = Math.max(0, (serverNow() - ms) / 1000);
    return s < 60 ? s.toFixed(1) + " s" : Math.round(s / 60) + " min";
  }

  function alertingDrones() {
    const set = new Set();
    for (const a of S.alerts.values()) if (!a.cleared_ms) set.add(key(a.drone_id, a.flight_id));
    return set;
  }

  function figure(label, value) {
    const d = el("div", "fig");
    d.append(el("b", null, value), el("span", null, label));
    return d;
  }

  function aggText(t) {
    const crashes = (t.outcomes && t.outcomes.crashed) || 0;
    return {
      flights: String(t.flights),
      completed: `${t.completed} / ${t.ended}`,
      rate: t.completion_rate === null ? "–" : (100 * t.completion_rate).toFixed(0) + " %",
      all: `${fmt(t.mean_mwmd_m)} / ${fmt(t.mean_mctd_m)} m`,
      done: `${fmt(t.mean_mwmd_completed_m)} / ${fmt(t.mean_mctd_completed_m)} m`,
      crashes: String(crashes),
    };
  }

  function renderFleet() {
    const box = $("fleet");
    box.textContent = "";
    if (!S.totals) return;
    const t = aggText(S.totals.fleet);
    let flying = 0;
    for (const v of S.flights.values()) if (!v.f.ended) flying++;
    box.append(
      figure("flights", t.flights), figure("in flight", String(flying)),
      figure("completed / ended", t.completed), figure("completion rate", t.rate),
      figure("MWMD / MCTD, all flights", t.all), figure("MWMD / MCTD, completed", t.done),
      figure("crashes", t.crashes),
      figure("drones alive", `${S.totals.drones_alive} / ${S.totals.drones}`),
      figure("samples missing / refused", `${S.totals.fleet.missing} / ${S.totals.rejected_samples}`),
    );
    for (const r of S.totals.routes) {
      const c = S.routes.get(r.route);
      if (!c) continue;
      const a = aggText(r.totals);
      const other = Object.entries(r.totals.outcomes).filter(([k, n]) => n > 0 && k !== "completed" && k !== "in_progress").map(([k, n]) => `${k} ${n}`).join(", ");
      c.figs.textContent = "";
      const item = (l, v) => { const s = el("span"); s.append(l + " ", el("b", null, v)); c.figs.append(s); };
      item("flights", a.flights); item("completed", a.completed); item("rate", a.rate);
      item("MWMD/MCTD all", a.all); item("completed", a.done); item("crashes", a.crashes);
      if (other) item("other outcomes", other);
    }
  }

  function cell(tr, i, text, cls) {
    const td = tr.children[i];
    if (td.textContent !== text) td.textContent = text;
    if (cls !== undefined && td.className !== cls) td.className = cls;
  }

  function renderDrones() {
    const body = $("drones").tBodies[0];
    const q = $("filter").value.trim().toLowerCase();
    const alerting = alertingDrones();
    const all = [...S.flights.entries()];
    let rows = all.filter(([, v]) => !q || `${v.f.drone_id} ${v.f.route} ${v.f.state} ${v.f.flight_id}`.toLowerCase().includes(q));
    rows.sort(([ka, a], [kb, b]) =>
      (alerting.has(kb) - alerting.has(ka)) || (a.f.ended - b.f.ended) ||
      a.f.drone_id.localeCompare(b.f.drone_id) || a.f.flight_id.localeCompare(b.f.flight_id));
    const shown = rows.slice(0, MAX_ROWS);
    $("drone-count").textContent = String(all.length);
    $("more").textContent = rows.length > shown.length ? `showing ${shown.length} of ${rows.length}: the filter narrows the list` : "";
    const existing = new Map([...body.rows].map((r) => [r.dataset.key, r]));
    let prev = null;
    for (const [k, v] of shown) {
      const f = v.f;
      let tr = existing.get(k);
      if (!tr) {
        tr = el("tr");
        tr.dataset.key = k;
        tr.dataset.drone = f.drone_id;
        tr.dataset.flight = f.flight_id;
        for (let i = 0; i < 12; i++) tr.append(el("td"));
        tr.children[3].append(el("span", "state"));
      }
      existing.delete(k);
      const p = f.pose;
      tr.className = alerting.has(k) ? "alerting" : "";
      tr.dataset.state = f.state;
      tr.dataset.route = f.route;
      if (p) { tr.dataset.x = p[0].toFixed(2); tr.dataset.y = p[1].toFixed(2); }
      cell(tr, 0, f.drone_id, "drone");
      cell(tr, 1, f.route, "route");
      cell(tr, 2, f.flight_id, "flight");
      const st = tr.children[3].firstChild;
      if (st.textContent !== f.state) { st.textContent = f.state; st.className = "state " + f.state; }
      tr.children[3].className = "state-cell";
      cell(tr, 4, p ? `${p[0].toFixed(1)}, ${p[1].toFixed(1)}` : "–", "pos num");
      const over = f.cross_track_m !== null && f.cross_track_m > S.settings.alerts.cross_track_m;
      cell(tr, 5, f.cross_track_m === null ? "–" : fmt(f.cross_track_m) + " m", over ? "xtd num over" : "xtd num");
      cell(tr, 6, fmt(f.mwmd_m), "mwmd num");
      cell(tr, 7, fmt(f.mctd_m), "mctd num");
      cell(tr, 8, f.waypoints === null ? "–" : `${f.waypoints_passed ?? 0} / ${f.waypoints}`, "wp num");
      const model = f.model_sha256 ? `v${f.model_version ?? "?"} ${f.model_sha256.slice(0, 8)}` + (f.model_stale ? " (stale)" : "") : "–";
      cell(tr, 9, model, "model");
      cell(tr, 10, f.ended ? (f.outcome_text || f.outcome || "ended") : age(f.last_sample_ms), "age");
      cell(tr, 11, String(f.missing), "missing num");
      if (tr.previousSibling !== prev || tr.parentNode !== body) {
        if (prev) prev.after(tr); else body.prepend(tr);
      }
      prev = tr;
    }
    for (const tr of existing.values()) tr.remove();
  }

  function renderAlerts() {
    const ul = $("alerts");
    const all = [...S.alerts.values()].sort((a, b) => (!!a.cleared_ms - !!b.cleared_ms) || b.id - a.id).slice(0, MAX_ALERTS);
    const active = all.filter((a) => !a.cleared_ms).length;
    $("alert-count").textContent = String(active);
    ul.textContent = "";
    if (!all.length) { ul.append(el("li", "none", "no alerts")); return; }
    for (const a of all) {
      const li = el("li", a.severity + (a.cleared_ms ? " cleared" : ""));
      li.dataset.kind = a.kind; li.dataset.drone = a.drone_id; li.dataset.active = a.cleared_ms ? "false" : "true";
      li.append(el("span", "what", `${a.drone_id}: ${a.kind.replace(/_/g, " ")}`));
      li.append(el("span", "when", a.cleared_ms ? "cleared " + age(a.cleared_ms) + " ago" : age(a.raised_ms) + " ago"));
      li.append(el("span", "msg", `${a.message} (route ${a.route}, flight ${a.flight_id})`));
      ul.append(li);
    }
  }

  function renderCameras() {
    const box = $("cameras");
    const alerting = alertingDrones();
    const drones = [...S.thumbs.keys()].sort((a, b) => {
      const al = (d) => [...alerting].some((k) => k.startsWith(d + "/"));
      return (al(b) - al(a)) || a.localeCompare(b);
    }).slice(0, MAX_CAMERAS);
    const have = new Map([...box.querySelectorAll("figure")].map((f) => [f.dataset.drone, f]));
    if (!drones.length && !box.querySelector(".none")) { box.textContent = ""; box.append(el("p", "none", "no camera thumbnails yet")); }
    if (drones.length) box.querySelector(".none")?.remove();
    for (const d of drones) {
      let fig = have.get(d);
      if (!fig) {
        fig = el("figure"); fig.dataset.drone = d;
        const img = el("img"); img.alt = "camera of " + d;
        fig.append(img, el("figcaption", null, d));
        box.append(fig);
      }
      have.delete(d);
      const v = String(S.thumbs.get(d));
      const img = fig.firstChild;
      if (img.dataset.v !== v) { img.dataset.v = v; img.src = `/api/thumbnails/${encodeURIComponent(d)}?v=${v}`; }
    }
    for (const f of have.values()) f.remove();
  }

  function renderFinished() {
    const ul = $("finished");
    const ended = [...S.flights.values()].filter((v) => v.f.ended).sort((a, b) => (b.f.last_sample_ms || 0) - (a.f.last_sample_ms || 0)).slice(0, MAX_FINISHED);
    const sig = ended.map((v) => key(v.f.drone_id, v.f.flight_id) + v.f.state).join(",");
    if (ul.dataset.sig === sig) return;
    ul.dataset.sig = sig;
    ul.textContent = "";
    if (!ended.length) { ul.append(el("li", "o", "none yet")); return; }
    for (const v of ended) {
      const li = el("li");
      const t = el("span");
      t.append(el("b", null, v.f.drone_id + " "), el("span", "o", `${v.f.route} · ${v.f.outcome || v.f.state} · MCTD ${fmt(v.f.mctd_m)} m`));
      const b = el("button", "replay-button", "replay");
      b.dataset.drone = v.f.drone_id; b.dataset.flight = v.f.flight_id;
      b.addEventListener("click", () => startReplay(v.f.drone_id, v.f.flight_id));
      li.append(t, b);
      ul.append(li);
    }
  }

  // Rollouts: polled from /api/rollouts (they change a few times a day, not every tick).
  async function pollRollouts() {
    try {
      const res = await fetch("/api/rollouts");
      if (res.ok) renderRollouts(await res.json());
    } catch (_) { /* the connection indicator says so */ }
  }

  function renderRollouts(r) {
    const ul = $("rollouts");
    const sig = JSON.stringify(r);
    if (ul.dataset.sig === sig) return;
    ul.dataset.sig = sig;
    ul.textContent = "";
    const figs = new Map((r.versions || []).map((v) => [v.route + "/" + v.version, v]));
    const shown = (r.rollouts || []).filter((x) => x.candidate || (x.decisions || []).length);
    if (!shown.length) { ul.append(el("li", "o", "none")); return; }
    for (const x of shown) {
      const li = el("li");
      li.dataset.route = x.route;
      li.append(el("b", null, `${x.route} `), el("span", "o", `stable v${x.stable_version ?? "–"}`));
      if (x.candidate) {
        const c = x.candidate, f = figs.get(x.route + "/" + c.version);
        const d = el("div", "candidate");
        d.dataset.version = c.version;
        d.textContent = `candidate v${c.version} on ${c.drones.join(", ")}: ${f ? `${f.completed}/${f.ended} completed, MCTD ${fmt(f.mean_mctd_m)} m` : "no flight yet"}${c.waiting_for ? " · " + c.waiting_for : ""}`;
        li.append(d);
      }
      for (const dcs of (x.decisions || []).slice(-3).reverse()) {
        const d = el("div", "decision");
        d.dataset.decision = dcs.decision;
        d.textContent = `v${dcs.candidate_version} ${dcs.decision.replace("_", " ")} by the ${dcs.by}${dcs.applied_version ? ` → v${dcs.applied_version}` : ""}: ${dcs.reason}`;
        li.append(d);
      }
      ul.append(li);
    }
  }

  // History: polled from /api/history (the flight history database: the daily trend per
  // route and model version, as `skylane fleet report --trend day`, and recent flights).
  async function pollHistory() {
    try {
      const res = await fetch("/api/history");
      if (res.ok) renderHistory(await res.json());
      else $("history-note").textContent = res.status === 404 ? "memory only: no flight history database" : "the flight history database is away";
    } catch (_) { /* the connection indicator says so */ }
  }

  function renderHistory(h) {
    const body = $("history-trend").querySelector("tbody");
    const sig = JSON.stringify(h);
    if (body.dataset.sig === sig) return;
    body.dataset.sig = sig;
    body.textContent = "";
    $("history-note").textContent = `${h.flights} ended flights in the last 30 days${h.truncated ? " (cut: skylane fleet report --trend day has them all)" : ""}`;
    const rows = (h.trend || []).slice().reverse().slice(0, MAX_HISTORY_ROWS);
    if (!rows.length) {
      const tr = el("tr");
      tr.append(el("td", "o", "no ended flight yet"));
      body.append(tr);
    }
    for (const r of rows) {
      const tr = el("tr");
      tr.dataset.route = r.route;
      const cells = [r.route, r.model_version != null ? "v" + r.model_version : "–", r.period, String(r.flights),
        `${r.completed} (${(100 * r.completion_rate).toFixed(0)} %)`, fmt(r.mean_mwmd_m), fmt(r.mctd_p50_m), fmt(r.mctd_p90_m)];
      for (const c of cells) tr.append(el("td", null, c));
      body.append(tr);
    }
    const ul = $("history-recent");
    ul.textContent = "";
    if (!(h.recent || []).length) ul.append(el("li", "o", "none yet"));
    for (const f of h.recent || []) {
      const li = el("li");
      const at = f.ended_unix_ms ? new Date(f.ended_unix_ms).toISOString().replace("T", " ").slice(0, 19) + " UTC" : "–";
      li.append(el("b", null, f.drone_id + " "), el("span", "o", `${f.route} · ${f.flight_id} · ${f.outcome || "–"} · MCTD ${fmt(f.mctd_m)} m · ${at}`));
      ul.append(li);
    }
  }

  function renderConn() {
    const c = $("conn");
    const since = Date.now() - S.lastMsg;
    if (c.dataset.state === "reconnecting" && since > STALE_MS) return;
    const state = !S.lastMsg ? "connecting" : since > STALE_MS ? "stale" : "live";
    c.dataset.state = state;
    c.textContent = state === "live" ? `live · tick ${S.tick}` : state === "stale" ? `no update for ${(since / 1000).toFixed(0)} s` : "connecting…";
  }

  function renderPerf() {
    const l = S.stats.latency;
    const sorted = [...l].sort((a, b) => a - b);
    const p95 = sorted.length ? sorted[Math.min(sorted.length - 1, Math.floor(sorted.length * 0.95))] : NaN;
    $("perf").textContent = `${S.flights.size} flights · ${S.stats.fps} fps · sample → page ${fmt(l[l.length - 1], 0)} ms (p95 ${fmt(p95, 0)} ms)`;
  }

  function renderTables() {
    renderFleet(); renderDrones(); renderAlerts(); renderCameras(); renderFinished(); renderPerf();
  }

  function legend() {
    const box = $("legend");
    for (const s of STATES) {
      const k = el("span", "key");
      const dot = el("span", "dot");
      dot.style.background = COLORS[s];
      k.append(dot, s.replace(/_/g, " "));
      box.append(k);
    }
    const k = el("span", "key");
    const dot = el("span", "dot");
    dot.style.background = REPLAY_COLOR;
    k.append(dot, "replay");
    box.append(k);
  }

  // ---- loop ------------------------------------------------------------------------------

  let lastTables = 0;
  function frame(now) {
    const t0 = performance.now();
    let drew = false;
    for (const c of S.routes.values()) {
      if (c.needsFit) { c.needsFit = false; rebuild(c); }
      if (c.dirty || c.animating) {
        c.dirty = false;
        c.animating = drawCard(c, now);
        drew = true;
      }
    }
    if (drew) {
      S.stats.frames++;
      S.stats.fpsWindow.push(now);
      S.stats.drawMs.push(performance.now() - t0);
      if (S.stats.drawMs.length > 120) S.stats.drawMs.shift();
      if (S.pendingLatency) {
        // Same machine: the clocks agree; elsewhere, correct by the server's clock.
        const here = Math.abs(S.offset) < 1000 ? Date.now() : serverNow();
        S.stats.latency.push(here - S.pendingLatency);
        if (S.stats.latency.length > 200) S.stats.latency.shift();
        S.pendingLatency = null;
      }
    }
    while (S.stats.fpsWindow.length && S.stats.fpsWindow[0] < now - 1000) S.stats.fpsWindow.shift();
    S.stats.fps = S.stats.fpsWindow.length;
    if (now - lastTables > TABLE_MS) {
      lastTables = now;
      if (S.tablesDue || S.flights.size) { S.tablesDue = false; renderTables(); }
      renderConn();
    }
    requestAnimationFrame(frame);
  }

  function connect() {
    const es = new EventSource("/api/events");
    es.addEventListener("snapshot", (e) => { S.lastMsg = Date.now(); onSnapshot(JSON.parse(e.data)); });
    es.addEventListener("delta", (e) => { S.lastMsg = Date.now(); onDelta(JSON.parse(e.data)); });
    es.onerror = () => {
      const c = $("conn");
      c.dataset.state = "reconnecting";
      c.textContent = "reconnecting…";
    };
  }

  window.addEventListener("resize", () => { for (const c of S.routes.values()) c.needsFit = true; });
  $("filter").addEventListener("input", () => renderDrones());

  // For tests, benchmarks and the curious: the page's own figures.
  window.skylane = {
    state: S,
    stats() {
      const l = S.stats.latency, sorted = [...l].sort((a, b) => a - b);
      const d = S.stats.drawMs;
      return {
        fps: S.stats.fps, frames: S.stats.frames, deltas: S.stats.deltas, snapshots: S.stats.snapshots,
        tick: S.tick, flights: S.flights.size,
        latency_ms_last: l.length ? l[l.length - 1] : null,
        latency_ms_p95: sorted.length ? sorted[Math.min(sorted.length - 1, Math.floor(sorted.length * 0.95))] : null,
        latency_ms_max: sorted.length ? sorted[sorted.length - 1] : null,
        latency_samples: l.length,
        draw_ms_mean: d.length ? d.reduce((a, b) => a + b, 0) / d.length : null,
      };
    },
    resetStats() { S.stats.latency = []; S.stats.drawMs = []; },
    replay: startReplay,
  };

  // `?bench`: the page logs its figures every second (`skylane fleet bench dashboard` reads
  // them from the browser's console).
  if (new URLSearchParams(location.search).has("bench")) {
    setInterval(() => console.log("skylane-bench " + JSON.stringify(window.skylane.stats())), 1000);
  }

  legend();
  connect();
  pollRollouts();
  setInterval(pollRollouts, 2000);
  pollHistory();
  setInterval(pollHistory, HISTORY_POLL_MS);
  requestAnimationFrame(frame);
})();
