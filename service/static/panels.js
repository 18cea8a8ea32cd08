// The plan viewer's side panel: model, status legend with counts (each status can be hidden), summary,
// the inspected candidate's checks, stage timings and the list of all candidates.

import { candidateStatus, statusCounts } from "./scene.js";

const $ = (id) => document.getElementById(id);

export function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) (k === "style" ? e.setAttribute("style", v) : (e[k] = v));
  e.append(...children);
  return e;
}

function chip(color) { return el("span", { className: "chip", style: `background:${color}` }); }

export function renderPanels(s, pub, hooks) {
  const C = s.colors, r = s.response;
  const model = r?.model ?? pub.model;
  $("model-info").replaceChildren(model
    ? el("div", {}, el("b", {}, model.name), ` ${model.version}`, el("br"), el("code", {}, model.sha256.slice(0, 12)))
    : "–");
  const counts = r ? statusCounts(r.candidates, C.status_order) : null;
  $("legend").replaceChildren(...C.status_order.map((st) => {
    const box = el("input", { type: "checkbox", checked: !s.hidden.has(st) });
    box.dataset.status = st;
    box.onchange = () => { box.checked ? s.hidden.delete(st) : s.hidden.add(st); hooks.redraw(); };
    return el("label", { className: "legend-row" }, box, chip(C.status[st]), ` ${C.status_labels[st]}`,
              el("span", { className: "count", id: `count-${st}` }, counts ? String(counts[st]) : "–"));
  }));
  if (r) {
    const sel = r.selected_index === null ? null : r.candidates[r.selected_index];
    $("summary").replaceChildren(
      `${pub.numCandidates} sampled, ${r.num_valid} valid. `,
      sel === null ? "nothing selected" : sel.fallback
        ? el("b", { className: "fallback" }, "FALLBACK selected (no valid sample): a comfortable stop")
        : `selected: rank ${sel.rank} (${sel.source ?? "learned"} ${sel.sample_index})`,
      el("br"), `route ${r.route.length_m.toFixed(0)} m, ETA ${r.route.eta_s.toFixed(0)} s; ${r.alternatives.length} alternative(s)`);
  } else {
    $("summary").replaceChildren(s.request ? "Press Plan." : "Load a scene.");
  }
  $("timings").replaceChildren(...Object.entries(r?.timing_ms ?? {}).map(([k, v]) =>
    el("tr", { className: k === "total" ? "total" : "" }, el("td", {}, k), el("td", {}, v.toFixed(1)))));
  $("cand-table").replaceChildren(...(r ? [el("tr", {}, ...["rank", "status", "score", "progress m"].map((h) => el("th", {}, h)))] : []),
    ...(r?.candidates ?? []).map((c, i) => {
      const st = candidateStatus(c);
      const row = el("tr", { className: i === s.inspected ? "inspected" : "" },
        el("td", {}, c.fallback ? "fallback" : String(c.rank)), el("td", {}, chip(c.fallback ? C.fallback : C.status[st]), ` ${C.status_labels[st]}`),
        el("td", {}, c.score.toFixed(2)), el("td", {}, c.checks.progress_m.toFixed(1)));
      row.dataset.index = i;
      row.onclick = () => hooks.inspect(i);
      return row;
    }));
  renderDetails(s);
}

export function renderDetails(s) {
  const r = s.response, i = s.hovered ?? s.inspected;
  if (!r || i === null) { $("details").replaceChildren("Hover or click a candidate."); return; }
  const c = r.candidates[i], C = s.colors, st = candidateStatus(c);
  const rows = ["collision", "offroad", "route", "kinematics"].map((kind) => {
    const ch = c.checks[kind];
    const extra = kind === "collision" && ch.agent_id !== null ? `agent ${ch.agent_id}`
      : kind === "kinematics" && ch.reason ? ch.reason : "";
    return el("tr", { className: ch.ok ? "ok" : "fail" }, el("td", {}, C.status_labels[kind]), el("td", {}, ch.ok ? "ok" : "FAIL"),
              el("td", {}, ch.first_failure_s === null ? "" : `${ch.first_failure_s.toFixed(2)} s`), el("td", {}, extra));
  });
  $("details").replaceChildren(
    el("div", {}, chip(c.fallback ? C.fallback : C.status[st]), el("b", {}, c.fallback ? " fallback" : ` rank ${c.rank}`),
       c.fallback ? "" : ` (${c.source ?? "learned"} ${c.sample_index})`, i === r.selected_index ? el("b", {}, " — selected") : "",
       s.inspected === i ? " [pinned]" : ""),
    el("div", {}, `${c.valid ? "valid" : "invalid: " + C.status_labels[st] + " first"}; score ${c.score.toFixed(3)}, `
       + `log p ${c.log_prob === null ? "–" : c.log_prob.toFixed(1)}, progress ${c.checks.progress_m.toFixed(1)} m`),
    el("table", { className: "checks" }, ...rows),
    el("div", { className: "small" }, `max accel ${c.checks.kinematics.max_accel_mps2} m/s², decel ${c.checks.kinematics.max_decel_mps2}, `
       + `lateral ${c.checks.kinematics.max_lateral_accel_mps2}, rms jerk ${c.checks.jerk_rms_mps3} m/s³`));
}
