"""The report of ``planner loadtest`` (``service.loadtest``): load statistics per target, the pooled trajectory
metrics, and the JSON and markdown files."""

from __future__ import annotations

import datetime as dt
import functools
import json
import math
import os
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from service.loadtest_client import LoadResult, Snapshot
from service.loadtest_quality import snapshot_quality

PERCENTILES = (50, 90, 99)


def latency_stats(latencies_ms: Sequence[float]) -> dict[str, float | int]:
    """n, mean, min, max and the PERCENTILES (numpy's linear interpolation) of latencies in ms."""
    x = np.asarray(latencies_ms, dtype=np.float64)
    if len(x) == 0:
        return {"n": 0, **{f"p{p}": math.nan for p in PERCENTILES}, "mean": math.nan, "min": math.nan,
                "max": math.nan}
    return {"n": len(x), **{f"p{p}": float(np.percentile(x, p)) for p in PERCENTILES},
            "mean": float(x.mean()), "min": float(x.min()), "max": float(x.max())}


def load_summary(res: LoadResult) -> dict[str, Any]:
    ok = [s for s in res.samples if s.ok]
    errors = Counter(str(s.status) for s in res.samples if not s.ok)
    offered = res.rate_hz if res.rate_hz is not None else len(res.samples) / res.duration_s
    stages: dict[str, list[float]] = {}
    for s in ok:
        assert s.answer is not None
        for k, v in s.answer["timing_ms"].items():
            stages.setdefault(k, []).append(v)
    return {
        "mode": "open loop" if res.rate_hz is not None else "closed loop",
        "concurrency": res.concurrency,
        "duration_s": res.duration_s,
        "wall_s": res.wall_s,
        "requests": len(res.samples),
        "ok": len(ok),
        "offered_rps": float(offered),
        "achieved_rps": len(ok) / res.wall_s if res.wall_s > 0 else math.nan,
        "latency_ms": latency_stats([s.latency_ms for s in ok]),
        "latency_all_ms": latency_stats([s.latency_ms for s in res.samples]),
        "errors": dict(sorted(errors.items())),
        "server_timing_ms": {k: float(np.mean(v)) for k, v in stages.items()},
        "host_cpus": os.cpu_count(),
        "host_loadavg_1m": list(res.host_loadavg_1m),
    }


def first_answers(res: LoadResult) -> dict[int, dict]:
    """snapshot -> its first successful answer's summary (one judgement per snapshot, not per request)."""
    out: dict[int, dict] = {}
    for s in res.samples:
        if s.answer is not None and s.ok and s.snapshot not in out:
            out[s.snapshot] = s.answer
    return out


def pool_quality(rows: Sequence[dict[str, float | bool]]) -> dict[str, dict[str, float | int | str]]:
    """Mean (rates and boolean metrics in %) and 95 % half-width over the snapshots where a metric is defined."""
    names: list[str] = []
    for r in rows:
        names += [k for k in r if k not in names]
    out: dict[str, dict[str, float | int | str]] = {}
    for name in names:
        vals = np.array([float(r[name]) for r in rows if name in r], dtype=np.float64)
        vals = vals[np.isfinite(vals)]
        boolean = all(isinstance(r[name], bool) for r in rows if name in r)
        scale = 100.0 if boolean or name == "valid_fraction" else 1.0
        n = len(vals)
        mean = float(vals.mean()) if n else math.nan
        ci = 1.96 * float(vals.std(ddof=1)) / math.sqrt(n) if n >= 2 else math.nan
        out[name] = {"mean": mean * scale, "ci95": ci * scale, "n": n, "unit": "%" if scale == 100.0 else "m"}
    return out


def build_report(snapshots: Sequence[Snapshot], results: Sequence[LoadResult], settings: dict,
                 command: str = "") -> dict:
    """The JSON report: settings, per service the load summary, the pooled trajectory metrics, the
    per-snapshot rows and the raw samples; with two services, the metrics on the snapshots both answered."""
    from core.maps import load_map
    from core.maps.lane_index import LaneIndex

    indexes: dict[str, Any] = {}

    def index_for(map_id: str):
        if map_id not in indexes:
            indexes[map_id] = LaneIndex(load_map(map_id))
        return indexes[map_id]

    services = []
    per_service_rows: list[dict[int, dict]] = []
    for res in results:
        rows = {i: snapshot_quality(a, snapshots[i], index_for(snapshots[i].segment.map_id))
                for i, a in sorted(first_answers(res).items())}
        per_service_rows.append(rows)
        services.append({
            "url": res.url, "requested_model": res.requested_model, "model": res.model, "load": load_summary(res),
            "quality": pool_quality(list(rows.values())), "snapshots_answered": len(rows),
            "per_snapshot": [{"snapshot": i, "segment_id": snapshots[i].segment_id, **_jsonable(r)}
                             for i, r in rows.items()],
            "samples": [{"snapshot": s.snapshot, "t_s": round(s.t_s, 4), "latency_ms": round(s.latency_ms, 3),
                         "status": s.status} for s in res.samples],
        })
    report: dict[str, Any] = {
        "command": command,
        "created": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "settings": settings,
        "snapshots": [{"snapshot": k, "index": s.index, "segment_id": s.segment_id, "map_id": s.segment.map_id}
                      for k, s in enumerate(snapshots)],
        "services": services,
    }
    if len(results) == 2:
        common = sorted(set(per_service_rows[0]) & set(per_service_rows[1]))
        report["paired"] = {
            "snapshots": len(common),
            "quality": [pool_quality([rows[i] for i in common]) for rows in per_service_rows],
        }
    return _jsonable(report)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None                 # JSON has no NaN: undefined metrics are null
    return obj


QUALITY_ROWS = (
    ("ade_1s", "ADE @ 1 s (m)"), ("fde_1s", "FDE @ 1 s (m)"), ("ade_3s", "ADE @ 3 s (m)"),
    ("fde_3s", "FDE @ 3 s (m)"), ("ade_6s", "ADE @ 6 s (m)"), ("fde_6s", "FDE @ 6 s (m)"),
    ("valid_fraction", "valid candidates (%)"), ("selected_valid", "selected plan valid (%)"),
    ("fallback", "fallback (%)"), ("diversity_final_m", "diversity: mean pairwise final distance (m)"),
    ("replay_collision", "selected plan collides, logged scene (%)"),
    ("replay_collision_front", "selected plan runs into an agent ahead, logged scene (%)"),
    ("replay_offroad", "selected plan off-road, logged scene (%)"),
    ("expert_replay_collision", "reference: logged expert collides, same steps (%)"),
    ("expert_replay_collision_front", "reference: logged expert runs into an agent ahead (%)"),
    ("expert_replay_offroad", "reference: logged expert off-road, same steps (%)"),
)


def _fmt(v: Any, digits: int = 1) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def _metric_cell(q: dict, name: str) -> str:
    m = q.get(name)
    if not m or m["mean"] is None:
        return "-"
    ci = f" ± {_fmt(m['ci95'], 2)}" if m.get("ci95") is not None else ""
    return f"{_fmt(m['mean'], 2)}{ci}"


def _model_label(service: dict) -> str:
    m = service["model"]
    return str(m.get("id") or m.get("name") or service.get("requested_model") or m.get("error", "?"))


def render_markdown(report: dict) -> str:
    s = report["settings"]
    svcs = report["services"]
    heads = [f"{i + 1}: {_model_label(sv)}" for i, sv in enumerate(svcs)]
    lines = [
        f"# Load test: {s['test_set']} snapshots against `POST /plan`",
        "",
        f"Command: `{report['command']}`",
        "",
        f"Created {report['created']}; dataset `{s['data']}` ({s.get('dataset_id', '?')}), test set {s['test_set']}, "
        f"{len(report['snapshots'])} snapshots ({', '.join(sorted({x['map_id'] for x in report['snapshots']}))}), "
        f"{s['num_samples']} samples x {s['horizon_s']:g} s per request, seed = the snapshot's dataset index. "
        f"Load: {svcs[0]['load']['mode']}, concurrency {s['concurrency']}, {s['duration_s']:g} s per service"
        + (f", {s['rate_hz']:g} req/s scheduled" if s.get("rate_hz") else "") + ".",
        "",
        "Targets (service, model):",
        "",
    ]
    for h, sv in zip(heads, svcs, strict=True):
        m = sv["model"]
        asked = sv.get("requested_model")
        lines.append(f"- {h} at `{sv['url']}`"
                     + (f" with `options.model = {asked}`" if asked else "")
                     + f": model {m.get('id', '-')} = {m.get('name', '-')} version {m.get('version', '-')}, "
                     f"sha256 `{m.get('sha256', m.get('error', '-'))}`")
    lines += ["", "## Load", "", "| | " + " | ".join(heads) + " |", "|---" * (len(svcs) + 1) + "|"]

    def row(label: str, cells: Sequence[str]) -> None:
        lines.append(f"| {label} | " + " | ".join(cells) + " |")

    loads = [sv["load"] for sv in svcs]
    row("requests (ok)", [f"{ld['requests']} ({ld['ok']})" for ld in loads])
    row("offered rate (req/s)", [_fmt(ld["offered_rps"], 2) for ld in loads])
    row("achieved rate (req/s)", [_fmt(ld["achieved_rps"], 2) for ld in loads])
    for p in PERCENTILES:
        row(f"latency p{p} (ms)", [_fmt(ld["latency_ms"][f"p{p}"]) for ld in loads])
    row("latency mean / max (ms)", [f"{_fmt(ld['latency_ms']['mean'])} / {_fmt(ld['latency_ms']['max'])}"
                                    for ld in loads])
    row("client host: CPUs, 1-min load average at start / end",
        [f"{ld['host_cpus']}, {_fmt(ld['host_loadavg_1m'][0], 2)} / {_fmt(ld['host_loadavg_1m'][1], 2)}"
         for ld in loads])
    row("errors by status", [", ".join(f"{k}: {v}" for k, v in ld["errors"].items()) or "none" for ld in loads])
    stages = sorted({k for ld in loads for k in ld["server_timing_ms"]})
    for st in stages:
        row(f"server `{st}` mean (ms)", [_fmt(ld["server_timing_ms"].get(st), 2) for ld in loads])

    def quality_table(title: str, quals: Sequence[dict], n: Sequence[int]) -> None:
        lines.extend(["", title, "", "| metric | " + " | ".join(heads) + " |", "|---" * (len(svcs) + 1) + "|"])
        row("snapshots", [str(k) for k in n])
        for key, label in QUALITY_ROWS:
            row(label, [_metric_cell(q, key) for q in quals])

    quality_table("## Trajectories (each snapshot's first answer; mean ± 95 % half-width)",
                  [sv["quality"] for sv in svcs], [sv["snapshots_answered"] for sv in svcs])
    if "paired" in report and report["paired"]["snapshots"] == 0:
        lines += ["", "## Paired", "", "No snapshot was answered by both targets."]
    elif "paired" in report:
        quality_table(f"## Paired: the {report['paired']['snapshots']} snapshots both targets answered",
                      report["paired"]["quality"], [report["paired"]["snapshots"]] * 2)
    lines += [
        "",
        "Definitions: latency is measured by the client from send (open loop: the scheduled send) to the whole "
        "answer read; offered rate = requests sent / duration (open loop: the schedule), achieved = successful "
        "answers / wall time. ADE/FDE @ H: the selected plan against the logged expert over (0, H] / at H. "
        "Valid candidates: the service's own verdict (num_valid / num_samples), against constant-velocity "
        "futures of the other agents. Replay: the selected plan in the logged scene, every other agent on its "
        "log (core.metrics.checks: oriented-box overlap; a box corner > 0.5 m off the lanes); the logged agents "
        "do not react to the plan, so a plan slower than the expert can be hit from behind by a follower of the "
        "logged AV: 'ahead' counts first contacts with an agent whose centre is ahead of the AV. Diversity: mean "
        "distance between the final points of all pairs of sampled candidates. Expert = scripted driver on "
        "CARLA towns.",
        "",
    ]
    return "\n".join(lines)


def _write_bytes(data: bytes, f) -> None:
    f.write(data)


def write_report(report: dict, out: str | Path) -> tuple[Path, Path]:
    from core.fileio import atomic_write

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    json_path, md_path = out.with_suffix(".json"), out.with_suffix(".md")
    for path, data in ((json_path, (json.dumps(report, indent=1) + "\n").encode()),
                       (md_path, render_markdown(report).encode())):
        atomic_write(path, functools.partial(_write_bytes, data))
    return json_path, md_path
