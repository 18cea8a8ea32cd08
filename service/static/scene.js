// Pure helpers of the plan viewer: a candidate's status, agents' futures, box corners, hit tests.
// The rules match core/render_plan.py (candidate_status, agent_future), which draws the same picture as a PNG.

export const DT_S = 1 / 15;
export const CHECK_KINDS = ["collision", "offroad", "route", "kinematics"];   // ties in first failure: this order

// "valid", or the check that failed first (earliest first_failure_s; ties in CHECK_KINDS order).
export function candidateStatus(c) {
  if (c.valid) return "valid";
  let best = null;
  for (const kind of CHECK_KINDS) {
    const check = c.checks[kind];
    if (check.ok) continue;
    const t = check.first_failure_s ?? Infinity;
    if (best === null || t < best.t) best = { kind, t };
  }
  if (best === null) throw new Error("an invalid candidate without a failed check");
  return best.kind;
}

// Sampled candidates (the fallback left out) per status, every status in `order` present.
export function statusCounts(candidates, order) {
  const counts = Object.fromEntries(order.map((s) => [s, 0]));
  for (const c of candidates) if (!c.fallback) counts[candidateStatus(c)] += 1;
  return counts;
}

function track(t) {
  const n = t.x.length;
  return { x: t.x, y: t.y, h: t.heading, v: t.speed_mps, valid: t.valid ?? new Array(n).fill(true), n };
}

function lastValid(t) {
  for (let i = t.n - 1; i >= 0; i--) if (t.valid[i]) return i;
  return -1;
}

// The current state of a history: {x, y, h, v} of its last valid step.
export function currentState(history) {
  const t = track(history);
  const i = lastValid(t);
  return { x: t.x[i], y: t.y[i], h: t.h[i], v: t.v[i] };
}

// An agent's states over the next `steps` (1/15 s apart from one step after now): the given future where
// valid, after its end constant velocity from the last valid state (the service's rule). [{x, y, h, ok}]
export function agentFuture(agent, steps) {
  let last = currentState(agent.history);
  let lastStep = 0;
  let given = 0;
  const out = [];
  if (agent.future) {
    const f = track(agent.future);
    given = Math.min(f.n, steps);
    for (let k = 0; k < given; k++) {
      out.push({ x: f.x[k], y: f.y[k], h: f.h[k], ok: f.valid[k] });
      if (f.valid[k]) { last = { x: f.x[k], y: f.y[k], h: f.h[k], v: f.v[k] }; lastStep = k + 1; }
    }
  }
  for (let k = given; k < steps; k++) {
    const dt = (k + 1 - lastStep) * DT_S;
    out.push({ x: last.x + last.v * Math.cos(last.h) * dt, y: last.y + last.v * Math.sin(last.h) * dt,
               h: last.h, ok: true });
  }
  return out;
}

// Corners [[x, y] x 4] of a box centred at (x, y), length along heading h.
export function boxCorners(x, y, length, width, h) {
  const c = Math.cos(h), s = Math.sin(h);
  return [[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]].map(([a, b]) => {
    const lx = a * length, ly = b * width;
    return [x + lx * c - ly * s, y + lx * s + ly * c];
  });
}

// Distance from (px, py) to the polyline given as a list of [x, y] points.
export function distanceToPolyline(px, py, pts) {
  let best = Infinity;
  for (let i = 0; i + 1 < pts.length; i++) {
    const [ax, ay] = pts[i], [bx, by] = pts[i + 1];
    const dx = bx - ax, dy = by - ay;
    const len2 = dx * dx + dy * dy;
    const u = len2 > 0 ? Math.max(0, Math.min(1, ((px - ax) * dx + (py - ay) * dy) / len2)) : 0;
    const ex = ax + u * dx - px, ey = ay + u * dy - py;
    best = Math.min(best, Math.hypot(ex, ey));
  }
  return best;
}

// Even-odd point-in-polygon test; ring: [[x, y], ...].
export function pointInRing(x, y, ring) {
  let inside = false;
  for (let i = 0, j = ring.length - 1; i < ring.length; j = i++) {
    const [xi, yi] = ring[i], [xj, yj] = ring[j];
    if ((yi > y) !== (yj > y) && x < ((xj - xi) * (y - yi)) / (yj - yi) + xi) inside = !inside;
  }
  return inside;
}

// The trajectory step of a time after now (clamped to the trajectory).
export function stepOf(tS, numPoses) {
  return Math.max(0, Math.min(numPoses - 1, Math.round(tS / DT_S)));
}
