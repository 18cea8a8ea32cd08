"""The sending side of ``planner loadtest`` (``service.loadtest``): the test-set snapshots as /plan bodies, the
closed- and open-loop load against one target with an async httpx client, what it keeps of each answer, and
what the target says it serves (its model, its maps)."""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from core.scene import Segment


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
