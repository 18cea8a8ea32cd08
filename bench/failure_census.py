"""Why the learned planner's closed-loop rollouts fail, one class per failed segment: the AV ran into something
(nuPlan's at-fault rules) while ahead of its log, or otherwise; something ran into the AV while it was slower
than its log (> 2 m/s), and which term of the longitudinal prior held it back most in the 1 s before it
fell behind (a lead, a light, a sign, a yield, or none: free-road IDM); hit while not slower; off-road or
route failure. Sampled actions, other agents on log, the validation segments (``core.data.test_sets``).

    python bench/failure_census.py --run runs/mgail_bc_route_corridor --data data/full --limit 2000 \
        --out reports/failure_census_mgail_bc_route_corridor [--feature agent_corridor_m=0]

The prior's terms are recorded by wrapping ``training.model.idm_prior_accel`` (the function the policy
calls once per rollout step); the rollout itself is unchanged.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import shlex
import sys
from pathlib import Path

import _report  # bench/_report.py

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

GAP_MPS, LAG_M, BEFORE_S = 2.0, 2.0, 1.0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True, type=Path)
    p.add_argument("--data", required=True)
    p.add_argument("--limit", type=int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--feature", action="append", default=[], metavar="FIELD=VALUE",
                   help="pack with this FeatureConfig field changed (e.g. agent_corridor_m=0); repeatable")
    args = p.parse_args()

    import numpy as np
    import torch

    import training.lead as lead
    import training.model as model
    from core.data.reader import DatasetReader
    from core.data.test_sets import select
    from core.evaluation import _map_context
    from core.metrics.closed_loop import segment_checks
    from core.scene import DT_S
    from training.batch import collate
    from training.closed_loop import HORIZON, LearnedPolicy, _with_av_future
    from training.data import SegmentExamples
    from training.diagnose import _rollout_poses, first_collision

    steps: list[dict[str, np.ndarray]] = []
    original = lead.idm_prior_accel

    def recorded(ld, v, length, sign_gap=None, v0=None, conflict_gap=None):
        free = torch.full_like(v, lead._FAR)
        terms = {"free": original(ld._replace(has=free < 0, gap=free, has_stop=free < 0), v, length, None, v0),
                 "lead": original(ld._replace(has_stop=free < 0), v, length, None, v0),
                 "light": original(ld._replace(gap=free), v, length, None, v0)}
        if sign_gap is not None:
            terms["sign"] = original(ld._replace(gap=free, has_stop=free < 0), v, length, sign_gap, v0)
        if conflict_gap is not None:
            terms["yield"] = original(ld._replace(gap=free, has_stop=free < 0), v, length, None, v0, conflict_gap)
        if v.shape[-1] == 1:                                  # a rollout step (the warm-up sees the history)
            steps.append({k: t[:, 0, -1].detach().numpy().copy() for k, t in terms.items()})
        return original(ld, v, length, sign_gap, v0, conflict_gap)

    model.idm_prior_accel = recorded
    torch.set_num_threads(1)
    learned = LearnedPolicy(args.run, seed=args.seed)
    if args.feature:
        change = {k: type(getattr(learned.features, k))(v) for k, _, v in (f.partition("=") for f in args.feature)}
        learned.features = dataclasses.replace(learned.features, **change)
    reader = DatasetReader(args.data)
    cases = select(reader, "validation", limit=args.limit, seed=args.seed)
    source = SegmentExamples(args.data, HORIZON, learned.features, cache_size=0, reader=reader)
    rows = []
    for k in range(0, len(cases), 32):
        chunk = [source[c.index] for c in cases[k:k + 32]]
        steps.clear()
        poses = _rollout_poses(learned.policy, collate(chunk), HORIZON, False, args.seed + k)
        for i, (case, ex, pose) in enumerate(zip(cases[k:k + 32], chunk, poses, strict=True)):
            seg = reader[case.index]
            graph, index = _map_context(seg.map_id)
            checks = segment_checks(_with_av_future(seg, ex.packed.frame, pose), seg, graph, index,
                                    route=seg.logged_route)
            hit = first_collision(checks, np.delete(seg.agent_ids, seg.ego_index), ex.packed.agent_ids)
            if hit is None and not checks.offroad_steps.any() and not checks.route_failure_steps.any():
                continue
            av_v = np.hypot(*np.diff(pose[:, :2], axis=0).T) / DT_S
            log_v = np.hypot(*np.diff(ex.av_pose[ex.history - 1:, :2], axis=0).T) / DT_S
            slow = np.flatnonzero(log_v[:len(av_v)] - av_v[:len(log_v)] > GAP_MPS)
            binding = None
            if len(slow) and steps:
                window = range(max(0, int(slow[0]) - round(BEFORE_S / DT_S)), int(slow[0]) + 1)
                votes = collections.Counter(min(steps[t], key=lambda name: steps[t][name][i]) for t in window)
                binding = votes.most_common(1)[0][0]
            if hit is None:
                kind = "off-road or route failure"
            elif hit["at_fault"]:
                kind = ("AV ran into it, ahead of its log" if hit["lag_m"] < -LAG_M else "AV ran into it, otherwise")
                if not hit.get("packed", True):
                    kind += " (a car it was never given)"
            elif binding is not None:
                kind = f"hit while slower than its log, held back by: {binding}"
            else:
                kind = "hit, not slower than its log"
            rows.append({"segment": int(case.index), "map": seg.map_id, "class": kind, "collision": hit,
                         "slower_from_s": None if not len(slow) else round(float(slow[0]) * DT_S, 2)})
    counts = collections.Counter(r["class"] for r in rows)
    out = {"command": "python " + shlex.join(sys.argv), "run": str(args.run), "dataset": reader.dataset_id,
           "segments": len(cases), "failures": len(rows), "classes": dict(counts.most_common()), "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(out, indent=1) + "\n")
    lines = [f"# Failure census: {args.run.name}", "", f"Command: `{out['command']}`  ",
             f"Packing: {json.dumps(dataclasses.asdict(learned.features))}  ",
             f"{len(cases)} validation segments of dataset `{reader.dataset_id}`, sampled actions, agents on log: "
             f"{len(rows)} failed ({100.0 * len(rows) / max(len(cases), 1):.2f} %).", ""]
    print(_report.write_markdown(args.out, lines, ("class", "segments", "% of all"),
                                 [(c, n, f"{100.0 * n / max(len(cases), 1):.2f}") for c, n in counts.most_common()]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
