// Canvas drawing of the plan viewer in our map frame (x east, y north, metres; y up on screen).
// Map layers are built once per map as Path2D objects in world coordinates; a frame sets one transform
// and strokes / fills them, so panning a whole town stays cheap.

import { agentFuture, boxCorners, candidateStatus, currentState, stepOf } from "./scene.js";

export class View {
  constructor() { this.cx = 0; this.cy = 0; this.scale = 4; this.w = 1; this.h = 1; this.dpr = 1; }
  toScreen(x, y) { return [this.w / 2 + (x - this.cx) * this.scale, this.h / 2 - (y - this.cy) * this.scale]; }
  toWorld(sx, sy) { return [this.cx + (sx - this.w / 2) / this.scale, this.cy - (sy - this.h / 2) / this.scale]; }
  fit(x, y, halfM) { this.cx = x; this.cy = y; this.scale = Math.min(this.w, this.h) / (2 * halfM); }
  zoomAt(sx, sy, factor) {
    const [wx, wy] = this.toWorld(sx, sy);
    this.scale = Math.max(0.05, Math.min(200, this.scale * factor));
    this.cx = wx - (sx - this.w / 2) / this.scale;
    this.cy = wy + (sy - this.h / 2) / this.scale;
  }
  world(ctx) {       // world coordinates in, device pixels out
    const k = this.dpr * this.scale;
    ctx.setTransform(k, 0, 0, -k, this.dpr * (this.w / 2 - this.cx * this.scale), this.dpr * (this.h / 2 + this.cy * this.scale));
  }
  screen(ctx) { ctx.setTransform(this.dpr, 0, 0, this.dpr, 0, 0); }
}

function pathOf(points, close) {
  const p = new Path2D();
  points.forEach(([x, y], i) => (i ? p.lineTo(x, y) : p.moveTo(x, y)));
  if (close) p.closePath();
  return p;
}

// GeoJSON of GET /maps/{map_id}?geometry=both -> layers and lookups.
export function buildMap(body) {
  const road = new Path2D(), junction = new Path2D(), centerlines = new Path2D();
  const outlines = [], lanes = new Map(), stopLines = [];
  for (const f of body.geojson.features) {
    const p = f.properties, g = f.geometry;
    if (p.kind === "outline") {
      (p.is_intersection ? junction : road).addPath(pathOf(g.coordinates[0], true));
      outlines.push({ laneId: p.lane_id, ring: g.coordinates[0], isIntersection: p.is_intersection });
    } else if (p.kind === "centerline") {
      centerlines.addPath(pathOf(g.coordinates, false));
      lanes.set(p.lane_id, g.coordinates);
    } else if (g.type === "Point") {
      stopLines.push({ id: p.stop_line_id, kind: p.kind, x: g.coordinates[0], y: g.coordinates[1],
                       heading: p.heading, widthM: p.width_m ?? 3.5 });
    }
  }
  return { mapId: body.map_id, numLanes: body.num_lanes, road, junction, centerlines, outlines, lanes, stopLines };
}

function strokeWorld(ctx, view, path, color, px, dash) {
  ctx.strokeStyle = color;
  ctx.lineWidth = px / view.scale;
  ctx.setLineDash(dash ? dash.map((d) => d / view.scale) : []);
  ctx.stroke(path);
}

function polyline(xs, ys, from = 0) {
  const p = new Path2D();
  for (let i = from; i < xs.length; i++) (i > from ? p.lineTo(xs[i], ys[i]) : p.moveTo(xs[i], ys[i]));
  return p;
}

function drawBox(ctx, view, x, y, l, w, h, face, edge, edgePx) {
  const c = boxCorners(x, y, l, w, h);
  const p = pathOf(c, true);
  ctx.fillStyle = face;
  ctx.fill(p);
  strokeWorld(ctx, view, p, edge, edgePx);
  const tip = new Path2D();
  tip.moveTo(x, y);
  tip.lineTo(x + 0.5 * l * Math.cos(h), y + 0.5 * l * Math.sin(h));
  strokeWorld(ctx, view, tip, edge, 1.5);
}

function label(ctx, view, x, y, text, color, dy = -10, bold = false) {
  const [sx, sy] = view.toScreen(x, y);
  view.screen(ctx);
  ctx.font = `${bold ? "bold " : ""}11px system-ui, sans-serif`;
  ctx.textAlign = "center";
  ctx.lineWidth = 3;
  ctx.strokeStyle = "rgba(255,255,255,0.85)";
  ctx.setLineDash([]);
  ctx.strokeText(text, sx, sy + dy);
  ctx.fillStyle = color;
  ctx.fillText(text, sx, sy + dy);
  view.world(ctx);
}

function cross(ctx, view, x, y, color, px = 5) {
  const r = px / view.scale;
  const p = new Path2D();
  p.moveTo(x - r, y - r); p.lineTo(x + r, y + r); p.moveTo(x - r, y + r); p.lineTo(x + r, y - r);
  strokeWorld(ctx, view, p, color, 2);
}

// The candidate the time slider plays and the AV box follows: the inspected one, else the selected one.
export function shownCandidate(s) {
  const cands = s.response?.candidates;
  if (!cands) return null;
  const i = s.inspected ?? s.selectedIndex;
  return i === null || i === undefined ? null : cands[i];
}

function drawMap(ctx, view, s, C) {
  const m = s.map;
  ctx.fillStyle = C.map.intersection_face;
  ctx.fill(m.junction);
  ctx.fillStyle = C.map.lane_face;
  ctx.fill(m.road);
  strokeWorld(ctx, view, m.road, C.map.lane_edge, 0.8);
  strokeWorld(ctx, view, m.centerlines, C.map.centerline, 0.7);
  const lights = s.request?.traffic_lights ?? {};
  for (const sl of m.stopLines) {
    const ax = -Math.sin(sl.heading) * sl.widthM / 2, ay = Math.cos(sl.heading) * sl.widthM / 2;
    const p = new Path2D();
    p.moveTo(sl.x - ax, sl.y - ay); p.lineTo(sl.x + ax, sl.y + ay);
    const state = sl.kind === "traffic_light" ? lights[String(sl.id)] : undefined;
    strokeWorld(ctx, view, p, state ? C.lights[state] : (C.stop_lines[sl.kind] ?? "#000"), state ? 5 : 2.5);
  }
  if (s.goal?.lane_id !== undefined && m.lanes.has(s.goal.lane_id)) {
    strokeWorld(ctx, view, pathOf(m.lanes.get(s.goal.lane_id), false), C.goal, 4, [6, 4]);
  }
}

function drawPlan(ctx, view, s, C) {
  const r = s.response;
  r.alternatives.forEach((alt, i) => {
    ctx.globalAlpha = 0.35;
    strokeWorld(ctx, view, pathOf(alt.polyline, false), C.alternatives[i % C.alternatives.length], 8);
  });
  ctx.globalAlpha = 0.3;
  strokeWorld(ctx, view, pathOf(r.route.polyline, false), C.route, 14);
  ctx.globalAlpha = 1;
  const shown = shownCandidate(s);
  r.candidates.forEach((c, i) => {
    if (c.fallback || i === s.selectedIndex || c === shown) return;
    const st = candidateStatus(c);
    if (s.hidden.has(st)) return;
    ctx.globalAlpha = shown && shown !== r.candidates[s.selectedIndex] && i !== s.hovered ? 0.3 : 1;
    strokeWorld(ctx, view, polyline(c.trajectory.x, c.trajectory.y), C.status[st], i === s.hovered ? 4 : 2);
  });
  ctx.globalAlpha = 1;
  const sel = s.selectedIndex === null ? null : r.candidates[s.selectedIndex];
  if (sel) {
    const p = polyline(sel.trajectory.x, sel.trajectory.y);
    const color = sel.fallback ? C.fallback : C.status[candidateStatus(sel)];
    strokeWorld(ctx, view, p, C.selected_edge, 8);
    strokeWorld(ctx, view, p, color, 5, sel.fallback ? [10, 5] : null);
    const n = sel.trajectory.x.length - 1;
    if (sel.fallback) label(ctx, view, sel.trajectory.x[n], sel.trajectory.y[n], "FALLBACK", C.fallback, -12, true);
  }
  if (shown && shown !== sel) {
    // the inspected one: a white halo (the selected plan has the dark edge)
    const p = polyline(shown.trajectory.x, shown.trajectory.y);
    strokeWorld(ctx, view, p, "#ffffff", 7);
    strokeWorld(ctx, view, p, C.status[candidateStatus(shown)], 3.5);
  }
}

// First failure of each failed check of the candidate on its trajectory; the agent it hits, at that time.
function drawFailures(ctx, view, s, C, c) {
  const tr = c.trajectory, n = tr.x.length;
  for (const kind of ["collision", "offroad", "route", "kinematics"]) {
    const check = c.checks[kind];
    if (check.ok || check.first_failure_s === null) continue;
    const k = stepOf(check.first_failure_s, n);
    cross(ctx, view, tr.x[k], tr.y[k], C.failure_mark, 6);
    label(ctx, view, tr.x[k], tr.y[k], `${C.status_labels[kind]} @ ${check.first_failure_s.toFixed(2)} s`,
          C.failure_mark, 18);
  }
  const hit = c.checks.collision.agent_id;
  const agent = hit === null || hit === undefined ? null : (s.request.agents ?? []).find((a) => a.id === hit);
  if (agent) {
    const k = stepOf(c.checks.collision.first_failure_s, n);
    const st = k === 0 ? currentState(agent.history) : agentFuture(agent, k)[k - 1];
    const p = pathOf(boxCorners(st.x, st.y, agent.length_m, agent.width_m, st.h), true);
    strokeWorld(ctx, view, p, C.agent_hit, 3, [4, 3]);
    label(ctx, view, st.x, st.y, `hit ${hit}`, C.agent_hit, -12, true);
  }
}

function drawScene(ctx, view, s, C) {
  const req = s.request, k = s.timeStep;
  const steps = Math.max(k, s.horizonSteps);
  for (const a of req.agents ?? []) {
    const color = C.agents[a.type ?? "vehicle"] ?? C.agents.vehicle;
    const h = a.history;
    ctx.globalAlpha = 0.5;
    strokeWorld(ctx, view, polyline(h.x, h.y), color, 2);
    ctx.globalAlpha = 1;
    const fut = agentFuture(a, steps).filter((st) => st.ok);
    const cur = currentState(h);
    if (fut.length) strokeWorld(ctx, view, polyline([cur.x, ...fut.map((f) => f.x)], [cur.y, ...fut.map((f) => f.y)]),
                                color, 1.5, [5, 4]);
    const st = k === 0 ? cur : agentFuture(a, k)[k - 1];
    if (!st.ok && k > 0) continue;
    drawBox(ctx, view, st.x, st.y, a.length_m, a.width_m, st.h, color, C.agent_edge, 1.2);
    label(ctx, view, st.x, st.y, String(a.id), C.agent_edge);
  }
  const eh = req.ego.history;
  ctx.globalAlpha = 0.6;
  strokeWorld(ctx, view, polyline(eh.x, eh.y), C.av, 3);
  ctx.globalAlpha = 1;
  const shown = shownCandidate(s);
  let av = currentState(eh);
  if (shown) {
    const i = Math.min(k, shown.trajectory.x.length - 1);
    av = { x: shown.trajectory.x[i], y: shown.trajectory.y[i], h: shown.trajectory.heading[i] };
  }
  drawBox(ctx, view, av.x, av.y, req.ego.length_m ?? 4.5, req.ego.width_m ?? 2.0, av.h, C.av, C.av_edge, 1.5);
  label(ctx, view, av.x, av.y, "AV", C.av_edge, -10, true);
  if (shown) drawFailures(ctx, view, s, C, shown);
  const g = s.goal;
  let gxy = null;
  if (g?.x !== undefined) gxy = [g.x, g.y];
  else if (g?.lane_id !== undefined && s.map.lanes.has(g.lane_id)) gxy = s.map.lanes.get(g.lane_id).at(-1);
  if (gxy) star(ctx, view, gxy[0], gxy[1], C.goal);
}

function star(ctx, view, x, y, color) {
  const [sx, sy] = view.toScreen(x, y);
  view.screen(ctx);
  ctx.beginPath();
  for (let i = 0; i < 10; i++) {
    const r = i % 2 ? 5 : 12, a = -Math.PI / 2 + (i * Math.PI) / 5;
    ctx.lineTo(sx + r * Math.cos(a), sy + r * Math.sin(a));
  }
  ctx.closePath();
  ctx.fillStyle = color;
  ctx.fill();
  ctx.strokeStyle = "#fff";
  ctx.lineWidth = 1.5;
  ctx.stroke();
  view.world(ctx);
}

// One frame: background, map, plan, scene.
export function drawFrame(ctx, view, s, C) {
  view.screen(ctx);
  ctx.fillStyle = C.map.background;
  ctx.fillRect(0, 0, view.w, view.h);
  if (!s.map) return;
  view.world(ctx);
  ctx.lineJoin = "round";
  ctx.lineCap = "round";
  drawMap(ctx, view, s, C);
  if (s.response) drawPlan(ctx, view, s, C);
  if (s.request) drawScene(ctx, view, s, C);
  view.screen(ctx);
}
