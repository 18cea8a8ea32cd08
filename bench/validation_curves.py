"""The closed-loop validation curves of training runs side by side (the evidence for each training fix).

    python bench/validation_curves.py --runs runs/A runs/B ... --out reports/training_runs/curves

Reads each run's ``config.json`` and the records of ``metrics.jsonl`` that carry closed-loop validation
(``planner train --val-closed-loop N``); writes ``<out>.md`` (one row per run: what it is, its start, the
validation success at every evaluated step, the best step) and, per run, ``<out>/NAME.val.jsonl`` +
``NAME.config.json`` (small: the run directories themselves are not committed).
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import sys
from pathlib import Path


def describe(cfg: dict) -> str:
    c = cfg["config"]
    parts = [c["variant"], f"batch {c['batch_size']}", f"horizon {c['horizon']}", f"lr {c['lr']:g}"]
    for key, label in (("perturb", "perturb"), ("dart", "DART"), ("ema", "EMA"),
                       ("residual_actions", "residual actions"),
                       ("route_frame", "route frame"), ("lane_prior", "lane prior"), ("balance_bc", "balanced BC"),
                       ("val_closed_loop", "validation segments"),
                       ("curriculum_steps", "curriculum")):
        if c.get(key):
            parts.append(label if c[key] is True else f"{label} {c[key]}")
    init = cfg.get("init_from")
    if init:
        parts.append(f"from {init.get('path') or init.get('run')} (step {init.get('step', '?')})")
    return ", ".join(parts)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--runs", nargs="+", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    lines = ["# Closed-loop validation curves", "",
             f"Command: `{shlex.join(['python', *sys.argv])}`", "",
             "Validation: `validation` test set (val split), the first N segments of one seeded draw, sampled "
             "actions, other agents on log playback; success % (95 % CI about +-8 points at N = 128). One seed "
             "per run: read differences of a few points as noise.", "",
             "| run | what | validation success % by step | best |", "|---|---|---|---|"]
    for run in args.runs:
        cfg = json.loads((run / "config.json").read_text())
        recs = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if '"val_success"' in x]
        (args.out / f"{run.name}.val.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
        shutil.copyfile(run / "config.json", args.out / f"{run.name}.config.json")
        curve = ", ".join(f"{r['step']}: {r['val_success']:.1f}" for r in recs)
        best = max(recs, key=lambda r: (r["val_success"], -r["step"])) if recs else None
        best_s = (f"{best['val_success']:.1f} @ {best['step']} (off-road {best['val_offroad']:.1f}, collision "
                  f"{best['val_collision']:.1f}, progress {best['val_progress_ratio']:.0f})") if best else "-"
        lines.append(f"| {run.name} | {describe(cfg)} | {curve} | {best_s} |")
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print(args.out.with_suffix(".md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
