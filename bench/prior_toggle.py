"""What one part of the prior buys a trained policy, before any training: the same weights evaluated in closed
loop (sampled actions, other agents on log, the validation segments the trainer validates on) with the prior's
parts as trained and with some switched on or off (``PolicyConfig`` flags that add no weights, e.g.
``yield_prior``). Same segments, same noise seed for every row.

``--toggle learned_means=0`` asks what the network adds to the prior at all: the rows of the mixture head
that give the component means are zeroed, so every component's mean is the prior's action (the learned
mixture weights and scales, hence the sampling noise, stay).

    python bench/prior_toggle.py --run runs/bc_traj_route_priors --data data/full --limit 512 \
        --toggle yield_prior=1 --out bench/results/prior_toggle_yield.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

FLAGS = ("yield_prior", "curve_prior", "idm_prior", "light_dilemma", "yield_turning")
LEARNED_MEANS = "learned_means"     # not a PolicyConfig flag: 0 zeroes the head's mean outputs
METRICS = ("success", "collision", "offroad", "route_failure", "progress_ratio")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True, type=Path, help="trained run directory (best.pt)")
    p.add_argument("--data", required=True)
    p.add_argument("--limit", type=int, default=512)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--test-set", default="validation")
    p.add_argument("--toggle", action="append", default=[], metavar="FLAG=0|1",
                   help=f"a row with these PolicyConfig flags changed ({', '.join(FLAGS)}); repeatable")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()

    import torch

    from core.data.reader import DatasetReader
    from core.evaluation import evaluate
    from training.closed_loop import LearnedPolicy

    changes: dict[str, bool] = {}
    for t in args.toggle:
        flag, _, value = t.partition("=")
        if flag not in (*FLAGS, LEARNED_MEANS) or value not in ("0", "1"):
            p.error(f"--toggle {t!r}: want FLAG=0|1 with FLAG one of {', '.join(FLAGS)}")
        changes[flag] = value == "1"
    torch.set_num_threads(1)
    reader = DatasetReader(args.data)
    rows = []
    for label, change in (("as trained", {}), ("toggled: " + ", ".join(args.toggle), changes)):
        lp = LearnedPolicy(args.run, seed=args.seed)
        flags = {k: v for k, v in change.items() if k != LEARNED_MEANS}
        lp.policy.cfg = dataclasses.replace(lp.policy.cfg, **flags)
        if change.get(LEARNED_MEANS) is False:
            _zero_learned_means(lp.policy)
        t0 = time.perf_counter()
        with torch.no_grad():
            report = evaluate(reader, lp.name, args.test_set, limit=args.limit, seed=args.seed, batch_policy=lp)
        m = report["metrics"]
        rows.append({"row": label, "config": {f: getattr(lp.policy.cfg, f) for f in FLAGS},
                     "seconds": round(time.perf_counter() - t0, 1),
                     **{k: m[k]["mean"] for k in METRICS}, **{f"{k}_ci95": m[k].get("ci95") for k in METRICS}})
        print(rows[-1], flush=True)
    out = {"command": "python " + shlex.join(sys.argv), "run": str(args.run), "dataset": reader.dataset_id,
           "test_set": args.test_set, "segments": args.limit, "seed": args.seed, "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    lines = [f"# Prior toggle: {args.run.name}", "", f"Command: `{out['command']}`  ", f"{args.limit} "
             f"`{args.test_set}` segments of dataset `{reader.dataset_id}`, sampled actions, agents on log.", "",
             "| row | success % | collision % | off-road % | route failure % | progress ratio % |",
             "|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['row']} | " + " | ".join(f"{r[k]:.2f} ± {r[k + '_ci95'] or 0:.2f}" for k in METRICS) + " |")
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    return 0


def _zero_learned_means(policy) -> None:
    """The head's outputs per component are (logit, 3 means, 3 log-scales): zero the means' rows, so each mean
    is exactly what it is an offset from (the prior's action; ``training.model.Policy.gmm``)."""
    import torch

    from training.model import ACTION_DIM

    if not policy.cfg.residual_actions:
        raise SystemExit("learned_means=0 needs residual actions (the means are offsets from a prior)")
    per = 1 + 2 * ACTION_DIM
    rows = torch.tensor([k * per + 1 + j for k in range(policy.cfg.num_components) for j in range(ACTION_DIM)])
    with torch.no_grad():
        policy.head.weight[rows] = 0.0
        policy.head.bias[rows] = 0.0


if __name__ == "__main__":
    raise SystemExit(main())
