"""What judging fault changes in /plan's verification: valid candidates and fallback rate when only the
AV's collisions count (``core.planning.verify``, nuPlan's at-fault rules) against every overlap.

Runs the service pipeline in-process (``service.planning.pipeline.plan``, the shipped ``models/default``,
one onnxruntime thread, ``options.planner = learned``) on ``--limit`` unbiased test snapshots
(``service.snapshot``: the other agents' futures are not sent, so the service extrapolates them at constant
velocity, as a client without a predictor would) and counts, from the same answers, candidates valid under
each rule; and, for the snapshots where no candidate is valid (the fallback answers), which checks the
candidates fail there (a candidate can fail several).

    python bench/verify_fault.py --data data/full --limit 200 --out bench/results/verify_fault.json \
        [--model models/default]
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True)
    p.add_argument("--limit", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--model", type=Path, default=ROOT / "models" / "default", help="exported model directory")
    args = p.parse_args()

    from core.data import test_sets
    from core.data.reader import DatasetReader
    from core.errors import PlannerError
    from core.maps import load_map
    from export.runtime import PolicyRuntime
    from service.api.schemas import PlanRequest
    from service.planning.pipeline import MapBundle, plan
    from service.snapshot import plan_request_from_segment

    reader = DatasetReader(args.data)
    runtime = PolicyRuntime(args.model, threads=1)
    failing: dict[str, int] = {}            # in fallback snapshots: candidates failing each check
    fallback_candidates = 0
    bundles: dict[str, MapBundle] = {}
    n = refused = 0
    cand = {"at_fault": 0, "any": 0}
    fallback = {"at_fault": 0, "any": 0}
    total_candidates = 0
    rear_only = 0
    t0 = time.perf_counter()
    for case in test_sets.select(reader, "unbiased", limit=args.limit, seed=args.seed):
        seg = reader[case.index]
        if seg.map_id not in bundles:
            bundles[seg.map_id] = MapBundle.build(load_map(seg.map_id))
        body = plan_request_from_segment(seg, bundles[seg.map_id].road_map, seed=case.index)
        body["options"] = {**body.get("options", {}), "planner": "learned"}
        try:
            out = plan(PlanRequest.model_validate(body), bundles[seg.map_id], runtime)
        except PlannerError:
            refused += 1
            continue
        n += 1
        sampled = [c for c in out["candidates"] if not c["fallback"]]
        total_candidates += len(sampled)
        v_fault = [c["valid"] for c in sampled]
        v_any = [c["valid"] and c["checks"]["collision"]["any_first_failure_s"] is None for c in sampled]
        rear_only += sum(a and not b for a, b in zip(v_fault, v_any, strict=True))
        cand["at_fault"] += sum(v_fault)
        cand["any"] += sum(v_any)
        fallback["at_fault"] += not any(v_fault)
        if not any(v_fault):
            fallback_candidates += len(sampled)
            for c in sampled:
                ch = c["checks"]
                names = [k for k in ("collision", "offroad", "route") if not ch[k]["ok"]]
                if not ch["kinematics"]["ok"]:
                    names.append(f"kinematics: {ch['kinematics']['reason']}")
                for name in names:
                    failing[name] = failing.get(name, 0) + 1
        fallback["any"] += not any(v_any)
    result = {
        "command": shlex.join(["python", "bench/verify_fault.py", *sys.argv[1:]]),
        "snapshots": n, "refused": refused, "candidates": total_candidates,
        "valid_fraction": {k: round(v / max(total_candidates, 1), 4) for k, v in cand.items()},
        "fallback_rate": {k: round(v / max(n, 1), 4) for k, v in fallback.items()},
        "valid_only_because_not_at_fault": rear_only,
        "model": runtime.manifest["version"],
        "fallback_snapshots_candidates_failing_pct": {k: round(100.0 * v / max(fallback_candidates, 1), 1)
                                                      for k, v in sorted(failing.items(), key=lambda kv: -kv[1])},
        "seconds": round(time.perf_counter() - t0, 1),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
