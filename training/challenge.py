"""The challenge classifier (the paper's Sec. "Challenge Classifier"): an MLP with (1024, 1024, 512, 32) hidden
layers over the t0 feature vector of ``core.challenge.features``, trained on a reference planner's labelled
rollouts (``core.challenge.labelset``) with positive segments upsampled.

Reads top to bottom: Args -> data (hold out whole runs) -> model -> loop -> held-out metrics. One seeding
block; CPU, one thread, deterministic for a seed (tested).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from core.challenge.scoring import average_precision, reliability_table, roc_auc, undo_upsampling

HIDDEN = (1024, 1024, 512, 32)


@dataclass(frozen=True)
class Args:
    seed: int = 0
    holdout_fraction: float = 0.25    # of the runs (episodes): their segments are never trained on
    epochs: int = 40
    batch_size: int = 128
    lr: float = 3e-4
    weight_decay: float = 1e-3
    dropout: float = 0.2
    upsample: float | None = None     # positives repeated this often per epoch; None: to balance the classes
    hidden: tuple[int, ...] = HIDDEN


class ChallengeMLP(nn.Module):
    """Standardised features -> (1024, 1024, 512, 32) ReLU layers (dropout between) -> one logit."""

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self, num_features: int, hidden: tuple[int, ...] = HIDDEN, dropout: float = 0.2):
        super().__init__()
        layers: list[nn.Module] = []
        width = num_features
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU(), nn.Dropout(dropout)]
            width = h
        layers.append(nn.Linear(width, 1))
        self.net = nn.Sequential(*layers)
        self.register_buffer("mean", torch.zeros(num_features))
        self.register_buffer("std", torch.ones(num_features))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net((x - self.mean) / self.std).squeeze(-1)


def split_runs(run_ids: np.ndarray, fraction: float, seed: int) -> np.ndarray:
    """(N,) bool, True for held-out segments: a seeded ``fraction`` of the distinct runs, at least one run per
    side. Runs, not segments: overlapping windows of one episode must not straddle the split."""
    runs = np.array(sorted(set(run_ids.tolist())))
    if len(runs) < 2:
        raise ValueError("need at least two runs to hold some out")
    k = min(max(1, round(fraction * len(runs))), len(runs) - 1)
    held = np.random.default_rng(seed).permutation(runs)[:k]
    return np.isin(run_ids, held)


def fold_of_runs(run_ids: np.ndarray, folds: int, seed: int) -> np.ndarray:
    """(N,) int fold of every segment: the distinct runs in a seeded order dealt round-robin to ``folds``."""
    runs = np.random.default_rng(seed).permutation(np.array(sorted(set(run_ids.tolist()))))
    if not 2 <= folds <= len(runs):
        raise ValueError(f"need 2 <= folds <= {len(runs)} runs, got {folds}")
    fold = {r: k % folds for k, r in enumerate(runs.tolist())}
    return np.array([fold[r] for r in run_ids.tolist()], np.int64)


def cross_validate(features: np.ndarray, labels: np.ndarray, run_ids: np.ndarray, args: Args = Args(),
                   folds: int = 5, log=None) -> dict:
    """Out-of-fold scores: each segment scored by the model trained without its run's fold (folds of whole
    runs); ROC-AUC, PR-AUC and reliability over all segments' out-of-fold scores, and per fold."""
    fold = fold_of_runs(np.asarray(run_ids), folds, args.seed)
    y = np.asarray(labels, bool)
    oof = np.full(len(y), np.nan)
    per_fold = []
    for k in range(folds):
        _, rep = train_classifier(features, y, run_ids, args, held=fold == k, keep_scores=True)
        oof[fold == k] = rep["held_out"].pop("scores")
        per_fold.append({"fold": k, **{m: rep["held_out"][m] for m in ("n", "n_positive", "roc_auc", "pr_auc")}})
        if log:
            log(k, per_fold[-1])
    return {"folds": folds, "per_fold": per_fold, "n": len(y), "n_positive": int(y.sum()),
            "positive_rate": float(y.mean()), "roc_auc": roc_auc(oof, y), "pr_auc": average_precision(oof, y),
            "reliability": reliability_table(oof, y, bins=10), "scores": oof.tolist()}


def train_classifier(features: np.ndarray, labels: np.ndarray, run_ids: np.ndarray, args: Args = Args(),
                     log=None, held: np.ndarray | None = None, keep_scores: bool = False) -> tuple[ChallengeMLP, dict]:
    """Train on the non-held-out runs (``held``: a mask; default a seeded ``holdout_fraction`` of the runs; all
    False: train on everything); returns the model (eval mode) and its train / held-out report."""
    torch.manual_seed(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    x = np.asarray(features, np.float32)
    y = np.asarray(labels, bool)
    if held is None:
        held = split_runs(np.asarray(run_ids), args.holdout_fraction, args.seed)
    held = np.asarray(held, bool)
    x_tr, y_tr = x[~held], y[~held]
    n_pos, n_neg = int(y_tr.sum()), int((~y_tr).sum())
    if n_pos == 0 or n_neg == 0:
        raise ValueError(f"the training runs need both classes ({n_pos} positive, {n_neg} negative)")
    factor = float(args.upsample) if args.upsample else max(1.0, n_neg / n_pos)
    model = ChallengeMLP(x.shape[1], args.hidden, args.dropout)
    model.mean.copy_(torch.from_numpy(x_tr.mean(axis=0)))
    model.std.copy_(torch.from_numpy(np.maximum(x_tr.std(axis=0), 1e-3)))
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    # upsampling: an epoch draws as many segments as there are, a positive `factor` times as likely as a negative
    weights = torch.from_numpy(np.where(y_tr, factor, 1.0))
    per_epoch = len(y_tr)
    xt, yt = torch.from_numpy(x_tr), torch.from_numpy(y_tr.astype(np.float32))
    loss_fn = nn.BCEWithLogitsLoss()
    history = []
    for epoch in range(args.epochs):
        model.train()
        order = torch.multinomial(weights, per_epoch, replacement=True, generator=gen)
        total = 0.0
        for k in range(0, per_epoch, args.batch_size):
            b = order[k:k + args.batch_size]
            loss = loss_fn(model(xt[b]), yt[b])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(b)
        history.append(total / per_epoch)
        if log:
            log(epoch, history[-1])
    model.eval()
    report = {"args": {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(args).items()},
              "upsample_factor": factor, "train_loss": history,
              "train": _split_report(model, x_tr, y_tr, factor),
              "held_out": _split_report(model, x[held], y[held], factor, keep_scores) if held.any() else None,
              "held_out_runs": sorted(set(np.asarray(run_ids)[held].tolist()))}
    return model, report


def predict(model: ChallengeMLP, features: np.ndarray) -> np.ndarray:
    """Raw scores in (0, 1) (the upsampled training prior; rank-equivalent to the corrected ones)."""
    with torch.no_grad():
        return torch.sigmoid(model(torch.from_numpy(np.asarray(features, np.float32)))).numpy().astype(np.float64)


def _split_report(model: ChallengeMLP, x: np.ndarray, y: np.ndarray, factor: float, keep_scores: bool = False) -> dict:
    p = undo_upsampling(predict(model, x), factor)
    out = {"n": len(y), "n_positive": int(y.sum()), "positive_rate": float(y.mean()) if len(y) else None,
           "roc_auc": roc_auc(p, y), "pr_auc": average_precision(p, y),
           "reliability": reliability_table(p, y, bins=5 if len(y) < 500 else 10)}
    if keep_scores:
        out["scores"] = p.tolist()
    return out


def save_model(out: Path, model: ChallengeMLP, report: dict, info: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    torch.save({"state": model.state_dict(), "num_features": int(model.mean.shape[0]),
                "hidden": list(report["args"]["hidden"]), "dropout": report["args"]["dropout"],
                "upsample_factor": report["upsample_factor"]}, out / "model.pt")
    (out / "config.json").write_text(json.dumps({**info, "args": report["args"]}, indent=2) + "\n")
    (out / "metrics.json").write_text(json.dumps(report, indent=2) + "\n")


def load_model(run: Path) -> tuple[ChallengeMLP, dict]:
    blob = torch.load(run / "model.pt", map_location="cpu", weights_only=True)
    model = ChallengeMLP(blob["num_features"], tuple(blob["hidden"]), blob["dropout"])
    model.load_state_dict(blob["state"])
    return model.eval(), {**json.loads((run / "config.json").read_text()), "upsample_factor": blob["upsample_factor"]}
