"""Can a discriminator tell the policy's closed-loop states from the expert's at all? MGAIL's signal is D's
gradient; in the runs so far D sat at chance (loss 2 ln 2). This probe separates "D is under-trained" from
"the states are not separable": the policy's sampled 6 s rollouts (no gradient) on train and held-out
validation segments, then ROC AUC on the held-out ones (expert = positive) of (1) the run's own
discriminator, (2) a fresh one of the same architecture trained offline for many epochs on the train
rollouts at a higher learning rate, (3) logistic regression on hand features of each state (speed,
acceleration, yaw rate, jerk) and (4) on a 1 s window of them. AUC over every step and over the steps after
3 s (where the rollouts have had time to differ).

    python bench/disc_probe.py --run runs/mgail_bc_route_corridor --data data/full --train 128 --val 64 \
        --out bench/results/disc_probe.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
import time
from pathlib import Path

import _report  # bench/_report.py

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

LATE_STEP = 45          # 3 s at 15 Hz


def auc(pos, neg) -> float:
    """ROC AUC by ranks (ties count half): P(score of a positive > score of a negative)."""
    import numpy as np
    from scipy.stats import rankdata

    ranks = rankdata(np.concatenate([pos, neg]))
    return float((ranks[:len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def logistic_scores(xtr, ytr, xva):
    """L2-regularised logistic regression (LBFGS) on standardised features: scores of ``xva``."""
    import torch

    mu, sd = xtr.mean(0), xtr.std(0).clamp(min=1e-6)
    w = torch.zeros(xtr.shape[1], dtype=torch.float64, requires_grad=True)
    b = torch.zeros((), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=200)

    def closure():
        opt.zero_grad()
        z = (xtr - mu) / sd @ w + b
        loss = torch.nn.functional.binary_cross_entropy_with_logits(z, ytr) + 1e-3 * w.square().sum()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        return ((xva - mu) / sd @ w + b).numpy()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True, type=Path)
    p.add_argument("--data", required=True)
    p.add_argument("--train", type=int, default=128, help="train-split segments for the offline discriminator")
    p.add_argument("--val", type=int, default=64, help="held-out validation segments")
    p.add_argument("--horizon", type=int, default=90)
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--actions", choices=("sample", "mode"), default="sample",
                   help="the policy's rollouts with sampled actions (as evaluated and trained) or the mode (no "
                        "sampling noise)")
    p.add_argument("--ego-motion", choices=("speed", "full", "dynamics"), default="speed",
                   help="the fresh discriminator's ego motion input: speed (the model's, as in the paper) or "
                        "full ([vx, vy, yaw rate]) or dynamics (full + acceleration, yaw acceleration, jerk)")
    p.add_argument("--out", required=True, type=Path)
    args = p.parse_args()

    import numpy as np
    import torch

    from core.data.reader import DatasetReader
    from core.scene import DT_S
    from training.batch import collate
    from training.closed_loop import LearnedPolicy
    from training.data import SegmentExamples
    from training.gmm import draw_noise
    from training.losses import discriminator_logits, discriminator_loss, policy_rollout
    from training.model import Discriminator, DiscriminatorConfig, with_route
    from training.run_files import load_checkpoint

    t0 = time.perf_counter()
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    learned = LearnedPolicy(args.run, seed=args.seed)
    reader = DatasetReader(args.data)
    source = SegmentExamples(args.data, args.horizon, learned.features, cache_size=0, reader=reader)
    rng = np.random.default_rng(args.seed)
    pools = {"train": rng.permutation(reader.split_indices("train"))[:args.train],
             "val": reader.split_indices("val")[:args.val]}
    gen = torch.Generator().manual_seed(args.seed)
    data: dict[str, list] = {}
    for split, idx in pools.items():
        data[split] = []
        for k in range(0, len(idx), 8):
            batch = collate([source[int(i)] for i in idx[k:k + 8]])
            noise = draw_noise((len(batch.segment_ids), 1, args.horizon), learned.policy.cfg.num_components, gen)
            with torch.no_grad():
                roll = policy_rollout(learned.policy, batch, noise, mode=args.actions == "mode")
            h = batch.history
            expert = (batch.expert.pose[:, None, h:h + args.horizon], batch.expert.motion[:, None, h:h + args.horizon])
            data[split].append((batch, expert, (roll.poses[:, :, 1:], roll.motions[:, :, 1:])))

    def d_scores(disc, split: str) -> tuple[np.ndarray, np.ndarray]:
        pos, neg = [], []
        with torch.no_grad():
            for batch, (ep, em), (pp, pm) in data[split]:
                logits = discriminator_logits(disc, batch, torch.cat([ep, pp], 1), torch.cat([em, pm], 1))
                pos.append(logits[:, 0].numpy())
                neg.append(logits[:, 1].numpy())
        return np.concatenate(pos), np.concatenate(neg)                         # (n, T) each

    def summary(pos: np.ndarray, neg: np.ndarray) -> dict[str, float]:
        return {"auc_all": round(auc(pos.ravel(), neg.ravel()), 4),
                "auc_after_3s": round(auc(pos[:, LATE_STEP:].ravel(), neg[:, LATE_STEP:].ravel()), 4)}

    rows: dict[str, dict] = {}
    ckpt = load_checkpoint(args.run / "checkpoint.pt")
    if ckpt.get("discriminator"):
        own = json.loads((args.run / "config.json").read_text())["model"]["discriminator"]["encoder"]["ego_motion"]
        base = DiscriminatorConfig()
        disc = Discriminator(with_route(dataclasses.replace(
            base, encoder=dataclasses.replace(base.encoder, ego_motion=own)), True))
        disc.load_state_dict(ckpt["discriminator"])
        rows["the run's discriminator"] = summary(*d_scores(disc.eval(), "val"))
    base = DiscriminatorConfig()
    fresh = Discriminator(with_route(dataclasses.replace(
        base, encoder=dataclasses.replace(base.encoder, ego_motion=args.ego_motion)), True))
    opt = torch.optim.Adam(fresh.parameters(), lr=args.lr)
    curve = []
    for epoch in range(args.epochs):
        fresh.train()
        losses = []
        for batch, (ep, em), (pp, pm) in data["train"]:
            logits = discriminator_logits(fresh, batch, torch.cat([ep, pp], 1), torch.cat([em, pm], 1))
            loss = discriminator_loss(logits[:, :1], logits[:, 1:])
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss))
        fresh.eval()
        curve.append({"epoch": epoch + 1, "train_loss": round(float(np.mean(losses)), 4),
                      "train": summary(*d_scores(fresh, "train")), "val": summary(*d_scores(fresh, "val"))})
        print(curve[-1], flush=True)
    name = f"a fresh discriminator ({args.ego_motion} ego motion), {args.epochs} epochs at lr {args.lr:g}"
    rows[name] = curve[-1]["val"] | {"train_auc_all": curve[-1]["train"]["auc_all"]}

    # hand features of each state and of a 1 s window: what any discriminator could use at most, cheaply
    def features(split: str, window: int) -> tuple[torch.Tensor, torch.Tensor]:
        xs, ys = [], []
        for _, (_, em), (_, pm) in data[split]:
            for label, m in ((1.0, em[:, 0]), (0.0, pm[:, 0])):
                v, yaw = m[..., 0] / DT_S, m[..., 2] / DT_S                     # (B, T)
                a = torch.diff(v, dim=-1, prepend=v[:, :1]) / DT_S
                j = torch.diff(a, dim=-1, prepend=a[:, :1]) / DT_S
                f = torch.stack([v, a, yaw, j, a.abs(), yaw.abs()], -1)        # (B, T, 6)
                if window > 1:
                    f = f.unfold(1, window, 1).flatten(-2)                       # (B, T - w + 1, 6 w)
                xs.append(f[:, LATE_STEP:].reshape(-1, f.shape[-1]).double())
                ys.append(torch.full((xs[-1].shape[0],), label, dtype=torch.float64))
        return torch.cat(xs), torch.cat(ys)

    for window in (1, 15):
        xtr, ytr = features("train", window)
        xva, yva = features("val", window)
        s = logistic_scores(xtr, ytr, xva)
        name = "logistic regression, one state" if window == 1 else f"logistic regression, a {window}-step window"
        rows[name] = {"auc_after_3s": round(auc(s[yva.numpy() == 1], s[yva.numpy() == 0]), 4)}

    out = {"command": "python " + shlex.join(sys.argv), "run": str(args.run), "dataset": reader.dataset_id,
           "train_segments": len(pools["train"]), "val_segments": len(pools["val"]), "horizon": args.horizon,
           "rows": rows, "curve": curve, "seconds": round(time.perf_counter() - t0, 1)}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    lines = [f"# Discriminator probe: {args.run.name}", "", f"Command: `{out['command']}`  ",
             f"{'Sampled' if args.actions == 'sample' else 'Mode'} {args.horizon}-step rollouts of the policy; "
             f"{len(pools['train'])} train and "
             f"{len(pools['val'])} held-out validation segments of dataset `{reader.dataset_id}`; ROC AUC of expert "
             "(positive) against policy states on the held-out ones (0.5: inseparable).", ""]
    print(_report.write_markdown(args.out, lines, ("classifier", "AUC, every step", "AUC, after 3 s"),
                                 [(n, r.get("auc_all", "-"), r["auc_after_3s"]) for n, r in rows.items()]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
