"""Load-test client for ``POST /plan`` that also judges the answers (``planner loadtest``).

It replays real test-set snapshots (``core.data.test_sets.select`` + ``service.snapshot.plan_request_from_segment``)
against one service, or the same snapshots against two targets side by side, with an async httpx client. A
target is a service and optionally one of its models (``model``: sent as ``options.model``; every answer
must name it, else it counts as ``wrong_model``), so two models can be compared on two services or on one
service that serves both (``PLANNER_MODELS``). It reports

* load: offered and achieved request rates, latency p50/p90/p99 (ms), errors by HTTP status (or transport
  error), the server's own per-stage ``timing_ms``;
* trajectories, per snapshot (its first successful answer): the selected plan against the logged expert
  (ADE/FDE at 1, 3 and 6 s), the fraction of valid candidates, the fallback rate, the diversity of the
  sampled candidates (mean pairwise distance of their final points), and, replaying the logged scene (every
  other agent on its log, ``core.metrics.checks`` with the segment's boxes and a ``LaneIndex`` of the map),
  whether the selected plan collides or leaves the road. The service verifies against constant-velocity
  extrapolations; the replay checks against what the other agents really did.

Two load models: closed loop (``rate_hz=None``: ``concurrency`` clients, each sends its next request when its
answer arrives; offered rate = requests sent / duration) and open loop (``rate_hz``: requests scheduled at a
fixed rate, at most ``concurrency`` in flight; latency counts from the *scheduled* send time, so a server
that falls behind shows it instead of hiding it by slowing the client down).

numpy, httpx and core only: nothing here imports torch.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import functools
import itertools
import json
import math
import os
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from core.scene import CURRENT_STEP, DT_S, Segment

ADE_HORIZONS_S = (1.0, 3.0, 6.0)
PERCENTILES = (50, 90, 99)
_TIME_EPS_S = 1e-3


@dataclass(frozen=True)
class Snapshot:
    """One test-set case: the request body and the logged segment it came from (the reference)."""

    index: int                          # global index in the dataset
    segment: Segment
    body: bytes                         # the JSON request body

    @property
    def segment_id(self) -> str:
        return self.segment.segment_id


@dataclass
class Sample:
    """One request: which snapshot, when (s after the run's start; scheduled time in open loop), how long
    (ms, until the body was read), the status (HTTP code, or ``"transport:<Error>"``) and the answer's
    summary (successful answers only)."""

    snapshot: int
    t_s: float
    latency_ms: float
    status: int | str
    answer: dict | None = None

    @property
    def ok(self) -> bool:
        return self.status == 200 and self.answer is not None


@dataclass
class LoadResult:
    url: str
    model: dict                          # what the service says of the model: id, name, version, sha256
    samples: list[Sample] = field(default_factory=list)
    duration_s: float = 0.0              # the requested duration (sending window)
    wall_s: float = 0.0                  # start to the last answer
    rate_hz: float | None = None
    concurrency: int = 1
    host_loadavg_1m: tuple[float, float] = (math.nan, math.nan)     # this host's, at the start and the end
    requested_model: str | None = None   # options.model sent (None: the service's default)


# ---------------------------------------------------------------------------------------------- snapshots
def load_snapshots(data: str | Path, test_set: str = "unbiased", limit: int = 50, seed: int = 0,
                   maps: Sequence[str] | None = None, num_samples: int = 32, horizon_s: float = 6.0,
                   planner: str | None = None) -> list[Snapshot]:
    """Up to ``limit`` cases of ``test_set`` (seeded draw, ``core.data.test_sets.select``) on ``maps`` (all maps
    when None), as /plan bodies with per-snapshot seeds (the case's dataset index), so a rerun sends the same
    requests; ``planner`` sets ``options.planner`` (None: the service's default)."""
    from core.data.reader import DatasetReader
    from core.data.test_sets import select
    from service.snapshot import plan_request_from_segment

    reader = DatasetReader(data)
    wanted = None if maps is None else set(maps)
    out: list[Snapshot] = []
    for case in select(reader, test_set, limit=None if wanted else limit, seed=seed):
        if len(out) >= limit:
            break
        seg = reader[case.index]
        if wanted is not None and seg.map_id not in wanted:
            continue
        body = plan_request_from_segment(seg, num_samples=num_samples, horizon_s=horizon_s, seed=case.index)
        if planner is not None:
            body["options"] = {**body.get("options", {}), "planner": planner}
        out.append(Snapshot(case.index, seg, json.dumps(body).encode()))
    return out


# ---------------------------------------------------------------------------------------------- answers
def _trajectory(candidate: dict) -> dict[str, np.ndarray]:
    traj = candidate.get("trajectory", candidate)
    return {k: np.asarray(traj[k], dtype=np.float64) for k in ("t_s", "x", "y", "heading")}


def summarize_answer(answer: dict) -> dict:
    """What the report needs of a /plan answer: the selected trajectory, every sampled candidate's final
    point and validity, the fallback flag and the server's stage timings (the rest is dropped)."""
    cands = answer.get("candidates") or []
    sel = answer.get("selected_index")
    chosen = cands[sel] if isinstance(sel, int) and 0 <= sel < len(cands) else None
    selected = _trajectory(chosen) if chosen is not None else None
    sampled = [c for c in cands if not c.get("fallback")]
    finals = np.array([[c["trajectory"]["x"][-1], c["trajectory"]["y"][-1]] for c in sampled if c["trajectory"]["x"]],
                      dtype=np.float64).reshape(-1, 2)
    return {
        "model_id": (answer.get("model") or {}).get("id"),
        "selected": selected,
        "selected_valid": bool(chosen.get("valid")) if chosen is not None else False,
        "finals": finals,
        "num_candidates": len(cands),
        "num_samples": int(answer.get("num_samples", len(sampled))) + int(answer.get("num_proposals", 0)),
        "num_valid": int(answer.get("num_valid", sum(bool(c.get("valid")) for c in sampled))),
        "fallback": bool(answer.get("fallback")),
        "timing_ms": {k: float(v) for k, v in (answer.get("timing_ms") or {}).items()},
    }


def expert_errors(t_s: np.ndarray, xy: np.ndarray, segment: Segment,
                  horizons_s: Sequence[float] = ADE_HORIZONS_S) -> dict[str, float]:
    """ADE/FDE (m) of a plan ``(t_s (T,), xy (T, 2))`` against the logged AV of ``segment``, at each horizon.

    A plan state at time t (after the current state) is compared with the log at step CURRENT_STEP + t/dt.
    ADE@H: mean distance over the plan's states with 0 < t <= H; FDE@H: distance at t = H; NaN when the plan
    does not reach H.
    """
    t_s, xy = np.asarray(t_s, dtype=np.float64), np.asarray(xy, dtype=np.float64)
    future = t_s > _TIME_EPS_S
    steps = CURRENT_STEP + np.rint(t_s[future] / DT_S).astype(np.int64)
    e = segment.ego_index
    keep = steps < segment.agents.num_steps
    steps, pts = steps[keep], xy[future][keep]
    ref = np.stack([segment.agents.x[e, steps], segment.agents.y[e, steps]], axis=-1).astype(np.float64)
    d = np.linalg.norm(pts - ref, axis=-1)
    t = t_s[future][keep]
    out: dict[str, float] = {}
    for h in horizons_s:
        name = f"{h:g}s"
        upto = t <= h + _TIME_EPS_S
        reaches = len(t) > 0 and t.max() >= h - _TIME_EPS_S
        out[f"ade_{name}"] = float(d[upto].mean()) if reaches and upto.any() else math.nan
        at = np.flatnonzero(np.abs(t - h) <= _TIME_EPS_S)
        out[f"fde_{name}"] = float(d[at[0]]) if reaches and len(at) else math.nan
    return out


def replay_checks(t_s: np.ndarray, traj: dict[str, np.ndarray], segment: Segment, index) -> dict[str, bool]:
    """Collision and off-road of a plan in the logged scene: the AV's box (its logged size) along the plan
    against every other agent's logged box at the same step (``core.metrics.checks.ego_overlaps``) and
    against the drivable surface (``offroad_steps`` with ``index``, a ``LaneIndex`` of the segment's map).

    The logged agents do not react to the plan, so a plan slower than the expert may be hit from behind by
    a follower that was following the logged AV: ``collision_front`` counts only first contacts with an
    agent whose centre is ahead of the AV's (positive along its heading), the plan driving into someone."""
    from core.metrics.checks import ego_overlaps, offroad_steps

    t_s = np.asarray(t_s, dtype=np.float64)
    future = t_s > _TIME_EPS_S
    steps = CURRENT_STEP + np.rint(t_s[future] / DT_S).astype(np.int64)
    keep = steps < segment.agents.num_steps
    steps = steps[keep]
    a = segment.agents
    e = segment.ego_index
    ego = np.stack([traj["x"][future][keep], traj["y"][future][keep], a.length[e, steps], a.width[e, steps],
                    traj["heading"][future][keep]], axis=-1)                                   # (T, 5)
    others = np.arange(a.num_agents) != e
    other_boxes = a.boxes()[others][:, steps]                                                  # (A, T, 5)
    other_valid = a.valid[others][:, steps]
    hits = ego_overlaps(ego, other_boxes, other_valid)                                         # (A, T)
    front = False
    if hits.any():
        t_first = int(np.flatnonzero(hits.any(axis=0))[0])
        rel = other_boxes[hits[:, t_first], t_first, :2] - ego[t_first, :2]                   # (hit, 2)
        h = ego[t_first, 4]
        front = bool(np.any(rel[:, 0] * np.cos(h) + rel[:, 1] * np.sin(h) > 0.0))
    return {"collision": bool(hits.any()), "collision_front": front,
            "offroad": bool(offroad_steps(ego, index).any())}


def mean_pairwise_distance(points: np.ndarray) -> float:
    """Mean Euclidean distance over all unordered pairs of ``points (N, 2)``; NaN for N < 2."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 2:
        return math.nan
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    iu = np.triu_indices(len(p), k=1)
    return float(d[iu].mean())


def snapshot_quality(summary: dict, snap: Snapshot, index) -> dict[str, float | bool]:
    """The per-snapshot trajectory metrics of one answer (see the module docstring)."""
    row: dict[str, float | bool] = {
        "valid_fraction": summary["num_valid"] / summary["num_samples"] if summary["num_samples"] else math.nan,
        "fallback": summary["fallback"],
        "selected_valid": summary["selected_valid"],
        "diversity_final_m": mean_pairwise_distance(summary["finals"]),
    }
    sel = summary["selected"]
    if sel is None:
        return row
    row.update(expert_errors(sel["t_s"], np.stack([sel["x"], sel["y"]], axis=-1), snap.segment))
    row.update({f"replay_{k}": v for k, v in replay_checks(sel["t_s"], sel, snap.segment, index).items()})
    # the same replay of the logged expert over the same times: what the log itself scores (its collisions with
    # logged traffic, its off-road corners), the reference the plan's numbers are read against
    a, e = snap.segment.agents, snap.segment.ego_index
    steps = np.clip(CURRENT_STEP + np.rint(sel["t_s"] / DT_S).astype(np.int64), 0, a.num_steps - 1)
    logged = {"x": a.x[e, steps], "y": a.y[e, steps], "heading": a.heading[e, steps]}
    row.update({f"expert_replay_{k}": v for k, v in replay_checks(sel["t_s"], logged, snap.segment, index).items()})
    return row


# ---------------------------------------------------------------------------------------------- load
def with_model(body: bytes, model: str | None) -> bytes:
    """A /plan body with ``options.model`` set (unchanged for None: the service's default)."""
    if model is None:
        return body
    req = json.loads(body)
    req["options"] = {**(req.get("options") or {}), "model": model}
    return json.dumps(req).encode()


async def _post(client, url: str, snap_i: int, body: bytes, t_ref: float, t_sched: float,
                expect_model: str | None = None) -> Sample:
    import httpx

    try:
        r = await client.post(url, content=body, headers={"Content-Type": "application/json"})
        latency_ms = 1000.0 * (time.perf_counter() - t_ref - t_sched)
        answer = None
        if r.status_code == 200:
            try:
                answer = summarize_answer(r.json())
            except (ValueError, KeyError, TypeError, IndexError):
                return Sample(snap_i, t_sched, latency_ms, "bad_answer")
            if expect_model is not None and answer["model_id"] != expect_model:
                return Sample(snap_i, t_sched, latency_ms, "wrong_model")
        return Sample(snap_i, t_sched, latency_ms, r.status_code, answer)
    except httpx.HTTPError as exc:
        return Sample(snap_i, t_sched, 1000.0 * (time.perf_counter() - t_ref - t_sched),
                      f"transport:{type(exc).__name__}")


async def _run_load(base_url: str, snapshots: Sequence[Snapshot], concurrency: int, duration_s: float,
                    rate_hz: float | None, timeout_s: float, model: str | None) -> LoadResult:
    import httpx

    url = base_url.rstrip("/") + "/plan"
    bodies = [with_model(s.body, model) for s in snapshots]
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    order = itertools.cycle(range(len(snapshots)))
    samples: list[Sample] = []
    async with httpx.AsyncClient(timeout=timeout_s, limits=limits) as client:
        info = await _model_info(client, base_url, model)
        load_before = os.getloadavg()[0]
        t_ref = time.perf_counter()

        if rate_hz is None:                         # closed loop: `concurrency` clients back to back
            async def worker() -> None:
                while (t := time.perf_counter() - t_ref) < duration_s:
                    i = next(order)
                    samples.append(await _post(client, url, i, bodies[i], t_ref, t, model))

            await asyncio.gather(*(worker() for _ in range(concurrency)))
        else:                                       # open loop: scheduled sends, at most `concurrency` in flight
            gate = asyncio.Semaphore(concurrency)

            async def one(i: int, t_sched: float) -> None:
                async with gate:
                    samples.append(await _post(client, url, i, bodies[i], t_ref, t_sched, model))

            tasks = []
            for k in itertools.count():
                t_sched = k / rate_hz
                if t_sched >= duration_s:
                    break
                await asyncio.sleep(max(0.0, t_sched - (time.perf_counter() - t_ref)))
                tasks.append(asyncio.create_task(one(next(order), t_sched)))
            await asyncio.gather(*tasks)
        wall_s = time.perf_counter() - t_ref
    samples.sort(key=lambda s: s.t_s)
    return LoadResult(base_url, info, samples, duration_s, wall_s, rate_hz, concurrency,
                      (load_before, os.getloadavg()[0]), model)


async def _get_json(client, url: str) -> tuple[Any, str | None]:
    """(the JSON body, None) of a 200 answer, else (None, what went wrong)."""
    import httpx

    path = "/" + url.split("/")[-1]
    try:
        r = await client.get(url)
    except httpx.HTTPError as exc:
        return None, f"transport:{type(exc).__name__}"
    if r.status_code != 200:
        return None, f"GET {path}: HTTP {r.status_code}"
    try:
        return r.json(), None
    except ValueError:
        return None, f"GET {path}: not JSON"


async def _model_info(client, base_url: str, model: str | None = None) -> dict:
    """The served name (``id``), name, version, sha256 and created of the model a target plans with: from
    ``GET /models`` (``model``, or the default), else ``GET /model`` for the default of a service without
    ``/models``; or the error, for a report that still says what it hit."""
    keys = ("name", "version", "sha256", "created")
    base = base_url.rstrip("/")
    listing, err = await _get_json(client, base + "/models")
    if listing is not None:
        want = model if model is not None else listing.get("default")
        for m in listing.get("models", []):
            if m.get("id") == want:
                manifest = m.get("manifest") or {}
                return {"id": want, **{k: m.get(k, manifest.get(k)) for k in keys if k in m or k in manifest}}
        return {"error": f"model {want!r} is not served (GET /models: "
                         f"{', '.join(str(m.get('id')) for m in listing.get('models', []))})"}
    if model is not None or (err or "").startswith("transport:"):
        return {"error": err}
    m, err = await _get_json(client, base + "/model")
    if m is None:
        return {"error": err}
    return {k: m.get(k) for k in keys if k in m}


def run_load(base_url: str, snapshots: Sequence[Snapshot], concurrency: int = 1, duration_s: float = 10.0,
             rate_hz: float | None = None, timeout_s: float = 60.0, model: str | None = None) -> LoadResult:
    """Send ``snapshots`` to ``base_url``'s /plan; ``model``: one of its models by name (None: its default)."""
    if not snapshots:
        raise ValueError("no snapshots to send")
    if concurrency < 1 or not duration_s > 0 or (rate_hz is not None and not rate_hz > 0):
        raise ValueError("concurrency >= 1, duration_s > 0 and rate_hz > 0 (or None) are required")
    return asyncio.run(_run_load(base_url, snapshots, concurrency, duration_s, rate_hz, timeout_s, model))


# ---------------------------------------------------------------------------------------------- statistics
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


# ---------------------------------------------------------------------------------------------- report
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


def served_maps(base_url: str, timeout_s: float = 30.0) -> list[str] | None:
    """Map ids the service serves (``GET /maps``), or None when it does not say."""
    import httpx

    try:
        r = httpx.get(base_url.rstrip("/") + "/maps", timeout=timeout_s)
        body = r.json() if r.status_code == 200 else None
    except (httpx.HTTPError, ValueError):
        return None
    items = body.get("maps") if isinstance(body, dict) else body
    if not isinstance(items, list):
        return None
    ids = [m.get("map_id") if isinstance(m, dict) else m for m in items]
    return [i for i in ids if isinstance(i, str)] or None


__all__ = [
    "ADE_HORIZONS_S", "LoadResult", "Sample", "Snapshot", "build_report", "expert_errors", "latency_stats",
    "load_snapshots", "load_summary", "mean_pairwise_distance", "pool_quality", "render_markdown", "replay_checks",
    "run_load", "served_maps", "summarize_answer", "with_model", "write_report",
]
