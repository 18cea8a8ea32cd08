"""``planner challenge data|label|train|score|figure``: the paper's challenge classifier and difficulty subsets.

data: the classifier's own dataset (another seed, fewer runs); label: a reference planner's closed-loop
rollouts on it, labelled by collisions and close calls; train: the (1024, 1024, 512, 32) MLP; score: every
segment of a test set; figure: success of evaluated policies per subset (``planner eval`` reports, split by
their per-segment results, never re-simulated)."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from cli.args import dataset_root, positive_int
from core.errors import PlannerError


def _command() -> str:
    return shlex.join(["planner", *sys.argv[1:]])


def configure_data(p: argparse.ArgumentParser) -> None:
    from core.challenge.dataset import DEFAULT_RUNS_PER_TOWN, DEFAULT_SEED

    p.add_argument("--out", required=True, type=dataset_root, metavar="DIR", help="dataset root (resumes)")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED,
                   help=f"base seed (default {DEFAULT_SEED}; the evaluation dataset's, 0, is refused)")
    p.add_argument("--runs-per-town", type=positive_int, default=DEFAULT_RUNS_PER_TOWN, metavar="N",
                   help=f"episodes per training town (default {DEFAULT_RUNS_PER_TOWN}: ~96 segments each)")
    p.add_argument("--workers", type=positive_int, default=1, metavar="N", help="parallel episodes (Ray; 1 inline)")


def run_data(args: argparse.Namespace) -> int:
    from core.challenge.dataset import challenge_config
    from core.data.generate import generate

    try:
        config = challenge_config(args.seed, args.runs_per_town)
    except ValueError as exc:
        raise PlannerError(str(exc)) from exc
    manifest = generate(config, args.out, workers=args.workers,
                        progress=lambda done, total, segs: print(f"{done}/{total} episodes, {segs} segments",
                                                                 flush=True))
    print(f"{args.out}: dataset {manifest['dataset_id']}, {manifest['num_segments']} segments")
    return 0


def configure_label(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, type=dataset_root, metavar="DIR", help="the challenge dataset")
    p.add_argument("--policy", required=True,
                   help="reference planner: 'rule' (core.planning.rule) or a trained run directory")
    p.add_argument("--limit", type=positive_int, metavar="N", help="the first N segments only")
    p.add_argument("--seed", type=int, default=0, help="a trained run's sampling seed (default 0)")
    p.add_argument("--out", required=True, type=Path, metavar="FILE.npz", help="labels (+ FILE.json sidecar)")


def run_label(args: argparse.Namespace) -> int:
    import time

    from core.challenge.labelset import label_dataset, save_labels
    from core.data.reader import DatasetReader

    reader = DatasetReader(args.data)
    info: dict = {"command": _command(), "dataset_id": reader.dataset_id, "dataset_root": str(reader.root),
                  "reference_policy": args.policy}
    if args.policy == "rule":
        from core.evaluation import rule

        def rollout(segs, routes):
            return [rule(s, r) for s, r in zip(segs, routes, strict=True)]
        batch = 8
    elif Path(args.policy).is_dir():
        from training.closed_loop import LearnedPolicy

        learned = LearnedPolicy(args.policy, seed=args.seed)
        info["policy_run"] = {"dir": str(args.policy), "step": learned.step, "checkpoint_file": learned.checkpoint_file,
                              "dataset_id": learned.run_info.get("dataset_id"), "seed": args.seed}

        def rollout(segs, routes):
            return learned(segs, routes, None)
        batch = learned.batch_size
    else:
        raise PlannerError(f"--policy must be 'rule' or a trained run directory, got {args.policy!r}")
    n = len(reader) if args.limit is None else min(args.limit, len(reader))
    t0 = time.perf_counter()
    arrays = label_dataset(reader, rollout, range(n), batch_size=batch,
                           progress=lambda d, t: print(f"{d}/{t} segments", flush=True))
    info["seconds"] = round(time.perf_counter() - t0, 1)
    save_labels(args.out, arrays, info)
    print(f"{args.out}: {n} segments, {int(arrays['label'].sum())} positive "
          f"({int(arrays['collision'].sum())} with a collision), {info['seconds']} s")
    return 0


def configure_train(p: argparse.ArgumentParser) -> None:
    p.add_argument("--labels", required=True, nargs="+", type=Path, metavar="FILE.npz",
                   help="labelled sets (planner challenge label) of one dataset; several: a segment is positive "
                        "if any reference planner's rollout is")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--epochs", type=positive_int, default=40)
    p.add_argument("--folds", type=positive_int, default=5, metavar="K",
                   help="held-out metrics from K-fold cross-validation over whole runs (default 5); the saved "
                        "model is then trained on every run")
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="model.pt, config.json, metrics.json")
    p.add_argument("--report", type=Path, metavar="reports/NAME",
                   help="also write NAME.json and NAME.md: held-out AUCs, reliability, label counts, the command")


def run_train(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from core.challenge.labelset import load_labels
    from training.challenge import Args, cross_validate, save_model, train_classifier

    torch.set_num_threads(1)
    sets = [load_labels(p) for p in args.labels]
    base, meta = sets[0]
    for arrays, m in sets[1:]:
        if m["dataset_id"] != meta["dataset_id"] or not np.array_equal(arrays["index"], base["index"]):
            raise PlannerError("--labels must label the same segments of the same dataset")
    label = np.logical_or.reduce([a["label"] for a, _ in sets])
    targs = Args(seed=args.seed, epochs=args.epochs)
    cv = cross_validate(base["features"], label, base["run_id"], targs, folds=args.folds,
                        log=lambda k, r: print(f"fold {k}: {r}", flush=True))
    cv["index"] = base["index"].tolist()
    model, report = train_classifier(base["features"], label, base["run_id"], targs,
                                     held=np.zeros(len(label), bool),
                                     log=lambda e, loss: print(f"epoch {e}: loss {loss:.4f}", flush=True))
    report["held_out"] = {k: v for k, v in cv.items() if k not in ("scores", "index")}
    report["cross_validation_scores"] = {"index": cv["index"], "score": cv["scores"], "label": label.tolist()}
    info = {"command": _command(), "seed": args.seed, "dataset_id": meta["dataset_id"],
            "labels": [{"file": str(p), "reference_policy": m["reference_policy"], "command": m["command"],
                        "n_positive": m["n_positive"]} for p, (_, m) in zip(args.labels, sets, strict=True)],
            "feature_names": meta["feature_names"], "window_s": meta["window_s"],
            "close_call_gap_m": meta["close_call_gap_m"], "n_segments": len(label),
            "n_positive": int(label.sum())}
    save_model(args.out, model, report, info)
    h = report["held_out"]
    if args.report:
        _write_train_report(args.report, info, report)
    print(f"held out ({args.folds}-fold over runs): {h['n']} segments ({h['n_positive']} positive): "
          f"ROC-AUC {h['roc_auc']:.3f}, "
          f"PR-AUC {h['pr_auc']:.3f} (positive rate {h['positive_rate']:.3f})")
    return 0


def configure_score(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, type=Path, metavar="DIR", help="planner challenge train --out")
    p.add_argument("--data", required=True, type=dataset_root, metavar="DIR", help="the evaluation dataset")
    p.add_argument("--test-set", required=True, choices=("unbiased", "route_generalization", "interactive"))
    p.add_argument("--out", required=True, type=Path, metavar="FILE.json")


def run_score(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from core.challenge.features import segment_features
    from core.challenge.scoring import undo_upsampling
    from core.data.reader import DatasetReader
    from core.data.test_sets import select
    from training.challenge import load_model, predict

    torch.set_num_threads(1)
    model, cfg = load_model(args.model)
    reader = DatasetReader(args.data)
    if reader.dataset_id == cfg["dataset_id"]:
        raise PlannerError("the classifier was trained on this dataset: score another (no test leakage)")
    cases = select(reader, args.test_set)
    features = np.stack([segment_features(reader[c.index]) for c in cases])
    scores = undo_upsampling(predict(model, features), cfg["upsample_factor"])
    out = {"command": _command(), "test_set": args.test_set, "dataset_id": reader.dataset_id,
           "model": str(args.model), "model_dataset_id": cfg["dataset_id"], "n_segments": len(cases),
           # 6 significant digits, not decimals: the scores span 1e-14 .. 1 and the low cut sits near 1e-8
           "index": [int(c.index) for c in cases], "score": [float(f"{s:.6g}") for s in scores]}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out) + "\n")
    print(f"{args.out}: {len(cases)} segments, score median {np.median(scores):.4f}, max {scores.max():.4f}")
    return 0


def configure_figure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scores-logged", required=True, type=Path, help="scores of the Unbiased set (sets the cuts)")
    p.add_argument("--scores-novel", required=True, type=Path, help="scores of the Route Generalization set")
    p.add_argument("--logged", required=True, nargs="+", type=Path, metavar="R.json",
                   help="planner eval reports, Unbiased set, logged route")
    p.add_argument("--novel", required=True, nargs="+", type=Path, metavar="R.json",
                   help="planner eval reports, Route Generalization set, novel route")
    p.add_argument("--out", required=True, type=Path, metavar="FIG.png")
    p.add_argument("--table", required=True, type=Path, metavar="reports/NAME", help="NAME.json and NAME.md")


def run_figure(args: argparse.Namespace) -> int:
    from core.challenge.figure import challenge_figure

    def read(p: Path) -> dict:
        try:
            return json.loads(p.read_text())
        except (OSError, ValueError) as exc:
            raise PlannerError(f"cannot read {p}: {exc}") from exc

    table, md = challenge_figure(read(args.scores_logged), read(args.scores_novel),
                                 [read(p) for p in args.logged], [read(p) for p in args.novel],
                                 args.out, _command())
    args.table.parent.mkdir(parents=True, exist_ok=True)
    args.table.with_suffix(".json").write_text(json.dumps(table, indent=2) + "\n")
    args.table.with_suffix(".md").write_text(md)
    print(md)
    return 0


def _write_train_report(out: Path, info: dict, report: dict) -> None:
    h = report["held_out"]
    body = {"info": info, "held_out": h, "train_on_all": {k: report["train"][k] for k in ("n", "n_positive", "roc_auc",
                                                                                          "pr_auc")},
            "upsample_factor": report["upsample_factor"], "args": report["args"]}
    lines = ["# Challenge classifier: held-out quality", "",
             f"Command: `{info['command']}`  ", f"Labelling dataset `{info['dataset_id']}`; seed {info['seed']}; "
             f"{info['n_segments']} segments, {info['n_positive']} positive "
             f"({100 * info['n_positive'] / info['n_segments']:.1f} %).",
             "", "Labels (a segment is positive if any listed reference planner's rollout has a collision or close "
             f"call; steps within +-{info['window_s']:g} s of one are positive; close call = box gap < "
             f"{info['close_call_gap_m']:g} m):", ""]
    lines += [f"- `{lab['reference_policy']}`: {lab['n_positive']} positive segments (`{lab['command']}`)"
              for lab in info["labels"]]
    lines += ["", f"Held out: {h['folds']}-fold cross-validation over whole runs (episodes); every segment scored by "
              "the model trained without its run. Scores are prior-corrected for the upsampling (odds / "
              f"{report['upsample_factor']:.1f}).", "",
              f"**ROC-AUC {h['roc_auc']:.3f}, PR-AUC {h['pr_auc']:.3f}** (positive rate {h['positive_rate']:.3f}: "
              "PR-AUC of a random score).", "", "| fold | segments | positive | ROC-AUC | PR-AUC |",
              "|---:|---:|---:|---:|---:|"]
    lines += [f"| {f['fold']} | {f['n']} | {f['n_positive']} | {f['roc_auc']:.3f} | {f['pr_auc']:.3f} |"
              for f in h["per_fold"]]
    lines += ["", "Reliability of the out-of-fold scores (10 equal-count bins by score):", "",
              "| bin | segments | score range | mean score | observed positive rate (95 % CI) |",
              "|---:|---:|---|---:|---:|"]
    lines += [f"| {k} | {r['n']} | {r['score_min']:.2e}–{r['score_max']:.2e} | {r['mean_score']:.2e} | "
              f"{r['positive_rate']:.4f} ± {r['ci95']:.4f} |" for k, r in enumerate(h["reliability"])]
    t = report["train"]
    lines += ["", f"The saved model is trained on every run: training-set ROC-AUC {t['roc_auc']:.3f}, PR-AUC "
              f"{t['pr_auc']:.3f} (in-sample; for reference only).", ""]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(body, indent=2) + "\n")
    out.with_suffix(".md").write_text("\n".join(lines))
