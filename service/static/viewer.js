// The plan viewer: load a scene (the bundled example, a file, a drop or a paste), set a goal, Plan, inspect.
// Talks to the public HTTP API only: GET /readyz, /openapi.json, /maps/{map_id}; POST /plan. The colour
// table is /viewer/colors.json, the one `planner render-plan` reads too.
// window.viewerState is a small, JSON-serialisable summary of what the page shows (tests read it).

import { DT_S, candidateStatus, currentState, distanceToPolyline, pointInRing, statusCounts } from "./scene.js";
import { View, buildMap, drawFrame } from "./draw.js";
import { el, renderDetails as detailsOf, renderPanels as panelsOf } from "./panels.js";

const $ = (id) => document.getElementById(id);
const canvas = $("map");
const ctx = canvas.getContext("2d");
const view = new View();

// What the page shows (internal; big things such as the map and the response live here).
const s = {
  colors: null, map: null, request: null, response: null, goal: null, selectedIndex: null,
  inspected: null, hovered: null, hidden: new Set(), timeStep: 0, horizonSteps: 90, goalMode: false,
};
const pub = {
  ready: false, status: "starting", mapId: null, lanesDrawn: 0, numAgents: 0, goal: null, options: null,
  planRequests: 0, planResponses: 0, lastStatus: null, lastRequestBody: null, model: null,
  numCandidates: 0, numValid: null, counts: null, fallback: false, selectedIndex: null, inspected: null,
  hovered: null, numAlternatives: 0, message: null, timeStep: 0, frames: 0, plannerOptions: null,
};
window.viewerState = pub;
window.viewerDebug = { view, get response() { return s.response; }, get request() { return s.request; } };

// ------------------------------------------------------------------------------------------- messages
function showMessage(kind, text, details) {
  const box = $("message");
  box.className = kind;
  box.replaceChildren();
  const span = document.createElement("span");
  span.textContent = text;
  box.append(span);
  if (details?.length) {
    const ul = document.createElement("ul");
    for (const d of details.slice(0, 8)) {
      const li = document.createElement("li");
      li.textContent = d.loc ? `${d.loc}: ${d.msg}` : JSON.stringify(d);
      ul.append(li);
    }
    box.append(ul);
  }
  const close = document.createElement("button");
  close.textContent = "×";
  close.title = "dismiss";
  close.onclick = () => clearMessage();
  box.append(close);
  box.hidden = false;
  pub.message = { kind, text };
}

function clearMessage() { $("message").hidden = true; pub.message = null; }

window.addEventListener("error", (e) => showMessage("error", `viewer error: ${e.message} (${e.filename?.split("/").pop()}:${e.lineno})`));
window.addEventListener("unhandledrejection", (e) => showMessage("error", `viewer error: ${e.reason?.message ?? e.reason}`));

// An HTTP answer that is not 2xx -> "422 validation_error: ..." (the service's {"error": {...}} body).
async function errorOf(resp) {
  let body = null;
  try { body = await resp.json(); } catch { /* not JSON */ }
  const err = body?.error;
  return { text: `${resp.status} ${err?.code ?? resp.statusText}: ${err?.message ?? "(no message)"}`,
           details: err?.details };
}

// ------------------------------------------------------------------------------------------- drawing
let pending = false;
function redraw() {
  if (pending) return;
  pending = true;
  requestAnimationFrame(() => {
    pending = false;
    try {
      if (s.colors) drawFrame(ctx, view, s, s.colors);
      pub.frames += 1;
    } catch (e) {
      if (pub.message?.text?.startsWith("cannot draw") !== true) showMessage("error", `cannot draw this scene: ${e.message}`);
    }
  });
}

function resize() {
  const r = canvas.parentElement.getBoundingClientRect();
  view.dpr = window.devicePixelRatio || 1;
  view.w = Math.max(1, r.width);
  view.h = Math.max(1, r.height);
  canvas.width = Math.round(view.w * view.dpr);
  canvas.height = Math.round(view.h * view.dpr);
  canvas.style.width = `${view.w}px`;
  canvas.style.height = `${view.h}px`;
  redraw();
}
new ResizeObserver(resize).observe(canvas.parentElement);

// ------------------------------------------------------------------------------------------- loading
async function loadMap(mapId) {
  if (s.map?.mapId === mapId) return true;
  pub.status = `loading map ${mapId}`;
  const resp = await fetch(`/maps/${encodeURIComponent(mapId)}?geometry=both`);
  if (!resp.ok) {
    const e = await errorOf(resp);
    showMessage("error", `map ${mapId}: ${e.text}`, e.details);
    return false;
  }
  s.map = buildMap(await resp.json());
  pub.mapId = mapId;
  pub.lanesDrawn = s.map.outlines.length;
  return true;
}

function setOptionsFrom(options) {
  const o = options ?? {};
  if (o.num_samples !== undefined) $("opt-samples").value = o.num_samples;
  if (o.horizon_s !== undefined) $("opt-horizon").value = o.horizon_s;
  if (o.seed !== undefined) $("opt-seed").value = o.seed;
  if (o.alternatives !== undefined) $("opt-alternatives").value = o.alternatives;
  if (o.planner !== undefined && pub.plannerOptions) $("opt-planner").value = o.planner;
}

// What keeps a request from being drawn (the service checks the rest when it is planned), or null.
function sceneProblem(req) {
  if (req === null || typeof req !== "object" || Array.isArray(req)) return "not a JSON object";
  if (typeof req.map_id !== "string") return "no map_id";
  const track = (t, name) => {
    if (!t || !Array.isArray(t.x) || !t.x.length) return `${name}: no states`;
    for (const k of ["y", "heading", "speed_mps"]) {
      if (!Array.isArray(t[k]) || t[k].length !== t.x.length) return `${name}.${k}: not ${t.x.length} numbers`;
    }
    if (t.valid !== undefined && t.valid !== null && !t.valid.some(Boolean)) return `${name}: no valid state`;
    return null;
  };
  const ego = track(req.ego?.history, "ego.history");
  if (ego) return ego;
  for (const [i, a] of (Array.isArray(req.agents) ? req.agents : []).entries()) {
    const p = track(a?.history, `agents[${i}].history`) ?? (a.future ? track(a.future, `agents[${i}].future`) : null);
    if (p) return p;
    if (!(a.length_m > 0 && a.width_m > 0)) return `agents[${i}]: no length_m / width_m`;
  }
  return null;
}

async function loadRequest(req, source) {
  const problem = sceneProblem(req);
  if (problem) {
    showMessage("error", `${source}: not a /plan request that can be drawn (${problem})`);
    return;
  }
  clearMessage();
  if (!(await loadMap(req.map_id))) return;
  s.request = req;
  s.response = null;
  s.goal = req.goal ?? null;
  s.selectedIndex = s.inspected = s.hovered = null;
  setOptionsFrom(req.options);
  const cur = currentState(req.ego.history);
  view.fit(cur.x, cur.y, 35);
  Object.assign(pub, { numAgents: (req.agents ?? []).length, goal: s.goal, numCandidates: 0, counts: null,
                       numValid: null, fallback: false, selectedIndex: null, inspected: null, hovered: null,
                       numAlternatives: 0, ready: true,
                       status: `scene loaded (${source})` });
  setHorizon(Math.round(Number($("opt-horizon").value) / DT_S) || 90);
  renderPanels();
  redraw();
}

async function loadRequestText(text, source) {
  let req;
  try { req = JSON.parse(text); } catch (e) { showMessage("error", `${source}: not JSON (${e.message})`); return; }
  await loadRequest(req, source);
}

async function loadExample() {
  const resp = await fetch("/viewer/example.json");
  if (!resp.ok) { const e = await errorOf(resp); showMessage("error", `example: ${e.text}`); return; }
  await loadRequest(await resp.json(), "example");
}

// ------------------------------------------------------------------------------------------- planning
function planBody() {
  const body = structuredClone(s.request);
  const opts = { ...(body.options ?? {}) };
  opts.num_samples = Number($("opt-samples").value);
  opts.horizon_s = Number($("opt-horizon").value);
  opts.seed = Number($("opt-seed").value);
  opts.alternatives = Number($("opt-alternatives").value);
  if ((opts.route_index ?? 0) >= opts.alternatives) delete opts.route_index;
  opts.return_candidates = "all";
  if (pub.plannerOptions) opts.planner = $("opt-planner").value;
  body.options = opts;
  if (s.goal) body.goal = s.goal;
  return body;
}

async function plan() {
  if (!s.request) { showMessage("error", "load a scene first"); return; }
  const body = planBody();
  const text = JSON.stringify(body);
  pub.lastRequestBody = text;
  pub.options = body.options;
  pub.planRequests += 1;
  pub.status = "planning";
  $("plan").disabled = true;
  let resp;
  try {
    resp = await fetch("/plan", { method: "POST", headers: { "Content-Type": "application/json" }, body: text });
  } catch (e) {
    showMessage("error", `POST /plan failed: ${e.message}`);
    pub.status = "plan failed";
    return;
  } finally {
    $("plan").disabled = false;
  }
  pub.lastStatus = resp.status;
  if (!resp.ok) {
    const e = await errorOf(resp);
    showMessage("error", `POST /plan: ${e.text}`, e.details);
    s.response = null;
    Object.assign(pub, { numCandidates: 0, counts: null, numValid: null, fallback: false, selectedIndex: null,
                         inspected: null, numAlternatives: 0, status: `plan refused (${resp.status})` });
    renderPanels();
    redraw();
    return;
  }
  const r = await resp.json();
  clearMessage();
  s.response = r;
  s.selectedIndex = r.selected_index;
  s.inspected = s.hovered = pub.hovered = null;
  const sampled = r.candidates.filter((c) => !c.fallback);
  Object.assign(pub, {
    planResponses: pub.planResponses + 1, numCandidates: sampled.length, numValid: r.num_valid,
    counts: statusCounts(r.candidates, s.colors.status_order), fallback: r.fallback,
    selectedIndex: r.selected_index, inspected: null, model: r.model, status: "planned",
    numAlternatives: r.alternatives.length,
  });
  setHorizon(Math.max(...r.candidates.map((c) => c.trajectory.t_s.length - 1)));
  renderPanels();
  redraw();
}

function inspect(i) {
  s.inspected = i;
  pub.inspected = i;
  renderPanels();
  redraw();
}

const renderPanels = () => panelsOf(s, pub, { redraw, inspect });
const renderDetails = () => detailsOf(s);

// ------------------------------------------------------------------------------------------- time
function setHorizon(steps) {
  s.horizonSteps = steps;
  const t = $("time");
  t.max = String(steps);
  setTime(Math.min(s.timeStep, steps));
}

function setTime(step) {
  const k = Math.max(0, Math.min(s.horizonSteps, Math.round(step) || 0));
  s.timeStep = k;
  pub.timeStep = k;
  $("time").value = String(k);
  $("time-label").textContent = `t = ${(k * DT_S).toFixed(2)} s`;
  redraw();
}

let playing = null;
function togglePlay() {
  if (playing !== null) { cancelAnimationFrame(playing); playing = null; $("play").textContent = "▶"; return; }
  $("play").textContent = "⏸";
  const t0 = performance.now() - s.timeStep * DT_S * 1000;
  const tick = (now) => {
    // a frame's timestamp may precede t0 (it is the frame's start): never a negative step
    const k = Math.floor(Math.max(0, now - t0) / 1000 / DT_S) % (s.horizonSteps + 1);
    if (k !== s.timeStep) setTime(k);
    playing = requestAnimationFrame(tick);
  };
  playing = requestAnimationFrame(tick);
}

// ------------------------------------------------------------------------------------------- pointer
function candidateAt(sx, sy) {
  if (!s.response) return null;
  let best = null, bestD = 7;
  s.response.candidates.forEach((c, i) => {
    if (s.hidden.has(candidateStatus(c)) && !c.fallback) return;
    const pts = c.trajectory.x.map((x, k) => view.toScreen(x, c.trajectory.y[k]));
    const d = distanceToPolyline(sx, sy, pts);
    if (d < bestD) { bestD = d; best = i; }
  });
  return best;
}

function laneAt(x, y) {
  const hits = s.map.outlines.filter((o) => pointInRing(x, y, o.ring));
  return (hits.find((o) => !o.isIntersection) ?? hits[0])?.laneId ?? null;
}

function setGoalAt(sx, sy, byLane) {
  const [x, y] = view.toWorld(sx, sy);
  if (byLane) {
    const lane = laneAt(x, y);
    if (lane === null) { showMessage("error", `no lane at (${x.toFixed(1)}, ${y.toFixed(1)})`); return; }
    s.goal = { lane_id: lane };
  } else {
    s.goal = { x: Math.round(x * 1000) / 1000, y: Math.round(y * 1000) / 1000 };
  }
  pub.goal = s.goal;
  s.goalMode = false;
  $("set-goal").classList.remove("armed");
  canvas.classList.remove("goal-mode");
  redraw();
}

let drag = null;
canvas.addEventListener("mousedown", (e) => { drag = { x: e.offsetX, y: e.offsetY, cx: view.cx, cy: view.cy, moved: false }; });
canvas.addEventListener("mousemove", (e) => {
  if (drag && (e.buttons & 1)) {
    const dx = e.offsetX - drag.x, dy = e.offsetY - drag.y;
    if (Math.hypot(dx, dy) > 3) drag.moved = true;
    view.cx = drag.cx - dx / view.scale;
    view.cy = drag.cy + dy / view.scale;
    redraw();
    return;
  }
  const h = candidateAt(e.offsetX, e.offsetY);
  const [wx, wy] = view.toWorld(e.offsetX, e.offsetY);
  $("hint").textContent = `x ${wx.toFixed(1)}  y ${wy.toFixed(1)}`;
  if (h !== s.hovered) { s.hovered = pub.hovered = h; renderDetails(); redraw(); }
});
canvas.addEventListener("mouseleave", () => {
  if (s.hovered !== null) { s.hovered = pub.hovered = null; renderDetails(); redraw(); }
});
window.addEventListener("mouseup", (e) => {
  const d = drag;
  drag = null;
  if (!d || d.moved || e.target !== canvas) return;
  if (s.goalMode && s.map) setGoalAt(e.offsetX, e.offsetY, e.shiftKey);
  else inspect(candidateAt(e.offsetX, e.offsetY));
});
canvas.addEventListener("wheel", (e) => {
  e.preventDefault();
  view.zoomAt(e.offsetX, e.offsetY, Math.exp(-e.deltaY * 0.0015));
  redraw();
}, { passive: false });

// ------------------------------------------------------------------------------------------- wiring
$("load-example").onclick = () => loadExample();
$("plan").onclick = () => plan();
$("set-goal").onclick = () => {
  s.goalMode = !s.goalMode;
  $("set-goal").classList.toggle("armed", s.goalMode);
  canvas.classList.toggle("goal-mode", s.goalMode);
};
$("file-input").onchange = async (e) => {
  const f = e.target.files[0];
  if (f) await loadRequestText(await f.text(), f.name);
  e.target.value = "";
};
$("paste-open").onclick = () => $("paste-dialog").showModal();
$("paste-load").onclick = async (e) => {
  e.preventDefault();
  $("paste-dialog").close();
  await loadRequestText($("paste-text").value, "pasted JSON");
};
$("time").oninput = (e) => setTime(Number(e.target.value));
window.addEventListener("keydown", (e) => {
  if (e.key === "Escape" && s.goalMode) { $("set-goal").click(); }
});
$("play").onclick = () => togglePlay();
const wrap = canvas.parentElement;
wrap.addEventListener("dragover", (e) => { e.preventDefault(); $("drop-hint").hidden = false; });
wrap.addEventListener("dragleave", () => { $("drop-hint").hidden = true; });
wrap.addEventListener("drop", async (e) => {
  e.preventDefault();
  $("drop-hint").hidden = true;
  const f = e.dataTransfer.files[0];
  if (f) await loadRequestText(await f.text(), f.name);
  else await loadRequestText(e.dataTransfer.getData("text/plain"), "dropped text");
});

// The service's own limits and options, from its OpenAPI document (PlanOptions).
async function readOptions() {
  const resp = await fetch("/openapi.json");
  if (!resp.ok) return;
  const spec = await resp.json();
  const schemas = spec.components?.schemas ?? {};
  const props = schemas.PlanOptions?.properties ?? {};
  const bound = (name, input) => { if (props[name]?.maximum !== undefined) $(input).max = props[name].maximum; };
  bound("num_samples", "opt-samples");
  bound("horizon_s", "opt-horizon");
  bound("alternatives", "opt-alternatives");
  const p = props.planner;
  if (!p) return;
  const resolve = (x) => (x.$ref ? schemas[x.$ref.split("/").pop()] ?? {} : x);
  const values = [...(resolve(p).enum ?? []), ...(p.anyOf ?? p.oneOf ?? []).flatMap((x) => resolve(x).enum ?? [])];
  if (!values.length) return;
  $("opt-planner").replaceChildren(...values.map((v) => el("option", { value: v }, v)));
  if (p.default !== undefined) $("opt-planner").value = p.default;
  $("planner-label").hidden = false;
  pub.plannerOptions = values;
}

async function waitReady() {
  for (;;) {
    let resp = null;
    try { resp = await fetch("/readyz"); } catch { /* not up yet */ }
    if (resp?.ok) {
      const body = await resp.json();
      pub.model = body.model;
      return;
    }
    pub.status = "service loading";
    showMessage("info", resp ? (await errorOf(resp)).text : "service not reachable; retrying");
    await new Promise((ok) => setTimeout(ok, 1000));
  }
}

async function start() {
  resize();
  const resp = await fetch("/viewer/colors.json");
  s.colors = await resp.json();
  renderPanels();
  await waitReady();
  clearMessage();
  await readOptions();
  renderPanels();
  await loadExample();
}

start();
