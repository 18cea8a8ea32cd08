"""End-to-end training throughput of a shipped recipe: ``planner train`` itself (real data, inline batch
building, the run's priors and flags), today's path against faster ones in the same run, as ratios.

    python bench/train_recipe.py --run runs/mgail_bc_route_turning --data data/full \\
        --out bench/results/train_recipe.json [--steps 12] [--warmup 3]

Each row starts ``planner train`` (``torchrun --standalone`` for more than one process) with the run's own
command (``config.json``), only ``--out``, ``--steps``, ``--batch-size``, ``--compile`` changed, closed-loop
validation off (``--eval-every`` past the last step) and no discriminator warm-up (``--disc-warmup 0``: every
step a full MGAIL + BC step), from the run's weights (``--init-from``).
Segments/s = global batch / median wall time between consecutive steps of ``metrics.jsonl`` after
``--warmup`` steps (``elapsed_s``: the step plus building its batch, the compile excluded by the warmup).
The first row is today's path: one process, batch 8, eager, torch's default threads. Rows run one after
another, so each has the machine to itself; run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _machine  # bench/_machine.py: shared by every benchmark
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
# (processes, global batch, compiled): today's path first, it is every ratio's baseline
ROWS = ((1, 8, False), (1, 32, False), (1, 32, True), (2, 32, False), (2, 32, True))
_DROP_VALUED = {"--out", "--steps", "--batch-size", "--eval-every", "--val-closed-loop", "--disc-warmup"}


def recipe_args(command: str) -> list[str]:
    """A run's ``planner train`` arguments without the ones each row sets itself."""
    words = shlex.split(command)
    assert words[:2] == ["planner", "train"], command
    out, it = [], iter(words[2:])
    for w in it:
        if w in _DROP_VALUED:
            next(it)
        elif w != "--compile":
            out.append(w)
    return out


def step_rates(metrics: Path, warmup: int) -> list[float]:
    """Wall seconds between consecutive training steps after ``warmup`` of them."""
    rows = [json.loads(line) for line in metrics.read_text().splitlines() if line.strip()]
    t = [r["elapsed_s"] for r in rows if "elapsed_s" in r and r["step"] > warmup]
    return list(np.diff(t))


def run_row(args: argparse.Namespace, base: list[str], procs: int, batch: int, compiled: bool,
            tmp: Path) -> dict:
    out = tmp / f"p{procs}_b{batch}_{'compile' if compiled else 'eager'}"
    # --disc-warmup 0: a warm-up step trains D alone (no BC term, no policy update), cheaper than the steps
    # a run spends its time on; every timed step here is a full one
    train = [*base, "--out", str(out), "--steps", str(args.steps), "--batch-size", str(batch),
             "--eval-every", str(args.steps + 1), "--disc-warmup", "0"] + (["--compile"] if compiled else [])
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    if procs == 1:
        cmd = [sys.executable, "-m", "cli.main", "train", *train]
    else:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(procs),
               "-m", "cli.main", "train", *train]
        env["OMP_NUM_THREADS"] = str(max(1, (os.cpu_count() or procs) // procs))
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"row {procs}x{batch} compile={compiled} failed:\n{proc.stderr[-3000:]}")
    gaps = step_rates(out / "metrics.jsonl", args.warmup)
    losses = [r["loss"] for r in map(json.loads, (out / "metrics.jsonl").read_text().splitlines()) if "loss" in r]
    sec = float(np.median(gaps))
    first = next(json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()
             if '"elapsed_s"' in line)["elapsed_s"]
    return {"processes": procs, "global_batch": batch, "compiled": compiled, "timed_steps": len(gaps),
            "s_per_step": sec, "s_per_step_min_max": [float(min(gaps)), float(max(gaps))],
            "segments_per_s": batch / sec, "first_step_s": first, "wall_s": wall, "losses": losses,
            "command": shlex.join(["python", *cmd[1:]])}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", type=Path, required=True, help="a trained run: its config.json's command")
    p.add_argument("--data", help="override the recipe's --data")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--steps", type=int, default=12)
    p.add_argument("--warmup", type=int, default=3, help="steps not timed (the compile happens in step 1)")
    args = p.parse_args(argv)
    if args.steps - args.warmup < 3:
        p.error("--steps must exceed --warmup by at least 3")

    config = json.loads((args.run / "config.json").read_text())
    base = recipe_args(config["command"])
    if args.data:
        i = base.index("--data")
        base[i + 1] = args.data
    if "--init-from" not in base:
        base += ["--init-from", str(args.run)]
    else:
        base[base.index("--init-from") + 1] = str(args.run)
    machine = _machine.machine_info("torch")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for procs, batch, compiled in ROWS:
            row = run_row(args, base, procs, batch, compiled, Path(tmp))
            rows.append(row)
            print(f"{procs} process(es), batch {batch}, {'compiled' if compiled else 'eager'}: "
                  f"{row['segments_per_s']:.2f} segments/s ({row['s_per_step']:.2f} s/step)", flush=True)
    for r in rows:
        r["vs_today"] = r["segments_per_s"] / rows[0]["segments_per_s"]
        # the same batches and noise (same global batch and seed): a compiled or 2-process row must train as
        # its 1-process eager twin does, step for step
        twin = next(t for t in rows if t["global_batch"] == r["global_batch"] and t["processes"] == 1
                    and not t["compiled"])
        r["max_rel_loss_diff_vs_eager_1p"] = float(max(abs(a - b) / max(abs(b), 1e-9)
                                                       for a, b in zip(r["losses"], twin["losses"], strict=True)))
    out = {"command": shlex.join(["python", *sys.argv]),
           "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"), "machine": machine,
           "recipe": {"run": str(args.run), "command": config["command"], "dataset_id": config.get("dataset_id")},
           "steps": args.steps, "warmup": args.warmup, "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    md = (f"# Training throughput of a shipped recipe, end to end\n\nCommand: `{out['command']}` ({out['created']}); "
          f"torch {machine['torch']}, {machine['cpu_count']} CPUs, load at start {machine['loadavg_at_start']}; "
          f"recipe `{args.run}` (dataset `{config.get('dataset_id')}`), steps {args.warmup + 1}–{args.steps} timed.\n\n"
          "| processes | global batch | rollout step | segments/s | s / step (min–max) | vs today | first step s "
          "| loss vs 1-process eager, max rel. diff |\n|---:|---:|---|---:|---|---:|---:|---:|\n"
          + "".join(f"| {r['processes']} | {r['global_batch']} | {'torch.compile' if r['compiled'] else 'eager'} | "
                    f"{r['segments_per_s']:.2f} | {r['s_per_step']:.2f} ({r['s_per_step_min_max'][0]:.2f}–"
                    f"{r['s_per_step_min_max'][1]:.2f}) | {r['vs_today']:.2f}x | {r['first_step_s']:.0f} | "
                    f"{r['max_rel_loss_diff_vs_eager_1p']:.1e} |\n"
                    for r in rows)
          + "\nToday's path is the first row (how the recipe was trained). The last column compares each row's "
            "training loss, step by step, with the 1-process eager row of the same global batch (the same batches "
            "and noise): compiling or splitting the batch over processes must not change what is trained. "
            "First step: includes `torch.compile`'s compiling (a row after another compiled one reuses the "
            "on-disk inductor cache). Rows:\n\n"
          + "".join(f"- `{r['command']}`\n" for r in rows))
    args.out.with_suffix(".md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
