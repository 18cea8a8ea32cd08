"""Verification of /plan's candidates: today's numpy implementation (``tests/verify_reference.py``) against
the compiled one (``core.planning.verify``), same inputs, same run, interleaved.

    python bench/verify.py --data data/full --limit 40 --repeats 5 --out bench/results/verify.json

Inputs are recorded requests: the service pipeline (``service.planning.pipeline.plan``, ``models/default``,
one onnxruntime thread, ``planner=learned``, 32 samples x 6 s = 90 steps) runs on ``--limit`` unbiased test
snapshots (``service.snapshot``, all towns) and every call it makes to ``verify`` is recorded (arguments
as given). Each recording is then verified by both implementations ``--repeats`` times, alternating; the
results are compared field by field (all equal, or the run fails). ``agents32``: the same recordings with
their agents topped up to 32 by copies shifted 3.5 m sideways and 6 m along (the issue's 32 candidates x 90
steps x 32 agents). Reported: p50 / p90 / mean ms per call of each, and new / old ratios.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import shlex
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import _machine  # noqa: E402  (bench/_machine.py)
import numpy as np  # noqa: E402


def record(data: str, limit: int) -> list[tuple[list, dict]]:
    import service.planning.pipeline as pipeline
    from core.data import DatasetReader, test_sets
    from core.errors import PlannerError
    from core.maps import load_map
    from export.runtime import PolicyRuntime
    from service.api.schemas import PlanRequest
    from service.snapshot import plan_request_from_segment

    reader = DatasetReader(data)
    runtime = PolicyRuntime(ROOT / "models" / "default", threads=1)
    calls: list[tuple[list, dict]] = []
    real_verify = pipeline.verify

    def recording(*args, **kwargs):
        calls.append((list(args), dict(kwargs)))
        return real_verify(*args, **kwargs)

    pipeline.verify = recording              # the bench's own recorder, not part of the service
    bundles: dict = {}
    try:
        for case in test_sets.select(reader, "unbiased", limit=limit, seed=0):
            seg = reader[case.index]
            if seg.map_id not in bundles:
                bundles[seg.map_id] = pipeline.MapBundle.build(load_map(seg.map_id))
            body = plan_request_from_segment(seg, bundles[seg.map_id].road_map, seed=case.index)
            body["options"]["planner"] = "learned"
            try:
                pipeline.plan(PlanRequest.model_validate(body), bundles[seg.map_id], runtime)
            except PlannerError:
                continue
    finally:
        pipeline.verify = real_verify
    return calls


def top_up_agents(args: list, kwargs: dict, count: int = 32) -> tuple[list, dict]:
    """The recording with its agents copied (each copy shifted 3.5 m left and 6 m ahead along its heading)
    up to ``count`` agents."""
    args, kwargs = list(args), dict(kwargs)
    boxes, valid, ids = args[4], args[5], args[6]
    speed = kwargs.get("agent_speed_mps")
    reps = -(-count // len(boxes))
    out_b, out_v, out_i, out_s = [boxes], [valid], [ids], [speed]
    for r in range(1, reps):
        b = boxes.copy()
        h = b[..., 4]
        b[..., 0] += 6.0 * r * np.cos(h) - 3.5 * r * np.sin(h)
        b[..., 1] += 6.0 * r * np.sin(h) + 3.5 * r * np.cos(h)
        out_b.append(b)
        out_v.append(valid)
        out_i.append(ids + 100_000 * r)
        out_s.append(speed)
    args[4] = np.concatenate(out_b)[:count]
    args[5] = np.concatenate(out_v)[:count]
    args[6] = np.concatenate(out_i)[:count]
    if speed is not None:
        kwargs["agent_speed_mps"] = np.concatenate(out_s)[:count]
    return args, kwargs


def equal(a, b) -> bool:
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "progress_m":
            if not np.allclose(x, y, rtol=0, atol=1e-9):
                return False
        elif isinstance(x, np.ndarray):
            if not np.array_equal(x, y):
                return False
        elif x != y:
            return False
    return True


def stats(ms: list[float]) -> dict:
    a = np.asarray(ms)
    return {"n": len(a), "p50": round(float(np.median(a)), 3), "p90": round(float(np.percentile(a, 90)), 3),
            "mean": round(float(a.mean()), 3), "max": round(float(a.max()), 3)}


def time_both(calls: list[tuple[list, dict]], repeats: int) -> dict:
    from core.planning import verify as new
    from tests import verify_reference as old

    old_ms: list[float] = []
    new_ms: list[float] = []
    mismatches = 0
    for args, kwargs in calls:
        for k in range(repeats):
            order = (old, new) if k % 2 == 0 else (new, old)
            outs = {}
            for mod in order:
                t0 = time.perf_counter()
                outs[mod] = mod.verify(*args, **kwargs)
                (old_ms if mod is old else new_ms).append(1e3 * (time.perf_counter() - t0))
            mismatches += not equal(outs[old], outs[new])
    o, n = stats(old_ms), stats(new_ms)
    return {"old_ms": o, "new_ms": n, "mismatches": mismatches,
            "ratio_new_over_old": {"p50": round(n["p50"] / o["p50"], 4), "mean": round(n["mean"] / o["mean"], 4)},
            "speedup_p50": round(o["p50"] / n["p50"], 2)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True)
    p.add_argument("--limit", type=int, default=40)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()

    calls = record(args.data, args.limit)
    learned = [c for c in calls if c[0][0].shape[:2] == (32, 91)]          # the samples (not the fallbacks)
    from core.planning import verify as new
    from tests import verify_reference as old

    for a, k in calls[:2]:                                                   # compile / warm both
        new.verify(*a, **k)
        old.verify(*a, **k)
    shapes = [(int(a[0].shape[0]), int(a[0].shape[1] - 1), int(a[4].shape[0])) for a, _ in learned]
    result = {
        "command": shlex.join(["python", "bench/verify.py", *sys.argv[1:]]),
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "machine": _machine.machine_info("numba", "scipy", "matplotlib"),
        "recorded_calls": len(calls), "learned_calls": len(learned),
        "candidates_steps_agents": {"S": sorted({s for s, _, _ in shapes}), "T": sorted({t for _, t, _ in shapes}),
                                    "agents_min": min(a for *_, a in shapes), "agents_max": max(a for *_, a in shapes),
                                    "agents_mean": round(float(np.mean([a for *_, a in shapes])), 1)},
        "recorded": time_both(learned, args.repeats),
        "agents32": time_both([top_up_agents(a, k) for a, k in learned if len(a[4])], args.repeats),
        "goal_ms": 3.0,
    }
    print(json.dumps({k: result[k] for k in ("recorded", "agents32")}, indent=2))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    bad = result["recorded"]["mismatches"] + result["agents32"]["mismatches"]
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
