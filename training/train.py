"""Train one policy variant of Table 1 (``planner train``); reads top to bottom like a cleanrl script.

Variants (paper, Table 1): ``bc`` (L_BC only), ``mgail`` (L_D and L_P only), ``mgail_bc`` (adversarial : BC
= 2 : 1 on the policy, ``LossWeights()``), each with (``*_route``) or without the route group. Every variant
gets the same budget: ``steps`` x ``batch_size`` training segments; the loss weights are the only difference
between the BC, MGAIL and MGAIL + BC runs, and the route group the only difference between a variant and
its ``_route`` twin.

One step: a batch of train segments (``training.data``: a pure function of seed and step), for MGAIL
variants fresh rollout noise from a seeded generator, ``training.losses`` (``bc_loss`` + L2, or
``mgail_bc_losses``), one backward, each model's gradient clipped to an L2 norm of ``grad_clip`` and
stepped by its own Adam (lr 3e-4, as in the paper).

A run directory ``out`` holds:

* ``config.json``: the exact ``TrainConfig`` (loss weights resolved), the model configs, the dataset id from
  its manifest, the git commit, the command line, and one entry per resume;
* ``metrics.jsonl``: one JSON object per step (``step`` = updates done, ``examples`` = step x batch size,
  every loss term, discriminator accuracies, pre-clip gradient norms, ``seconds`` of compute and
  ``data_seconds`` waiting for the batch) plus ``val_bc`` (BC NLL on the first ``val_segments`` val
  segments, nats per step) every ``eval_every`` steps, at step 0 and at the last step;
* ``checkpoint.pt``: models, optimizers, step and every RNG state, written every ``eval_every`` steps and at
  the end to a temporary file in the same directory, fsynced, then ``os.replace``-d over the old one: a kill
  at any moment leaves the previous checkpoint or the new one, never a torn file;
* ``curves.png``: the training curves, redrawn with every checkpoint.

``resume`` continues from ``checkpoint.pt`` exactly: the same batches (they depend on the step only), the
same noise stream (its generator state is in the checkpoint), the same optimizer moments, so N steps +
resume + N steps equals 2N steps (tests/test_train.py). Metrics past the checkpoint (written before a kill)
are dropped on resume.

Data parallel: under ``torchrun --nproc_per_node P`` (env ``WORLD_SIZE`` > 1) every rank builds the same
models from the same seed, draws the same global noise, trains on its contiguous 1/P of each global batch
and averages gradients with one all-reduce (gloo) before clipping, so P processes compute the same update
as one process on the whole batch (to float rounding); rank 0 alone validates and writes the run directory.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
import os
import random
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from core.data.reader import DatasetReader
from core.data.store import code_version
from core.errors import PlannerError
from core.evaluation import evaluate
from core.fileio import atomic_write
from training.augment import Dart, Perturbation
from training.closed_loop import LearnedPolicy
from training.data import SegmentExamples, StepBatches, step_loader
from training.gmm import ACTION_DIM, draw_noise
from training.losses import bc_loss, mgail_bc_losses
from training.model import Discriminator, DiscriminatorConfig, Policy, PolicyConfig, with_route
from training.run_files import (
    BEST_FILE,
    CHECKPOINT_FILE,
    CONFIG_FILE,
    CURVES_FILE,
    METRICS_FILE,
    git_commit,
    load_checkpoint,
    plot_curves,
    read_metrics,
    restore_rng_states,
    rng_states,
    save_checkpoint,
    write_json,
)
from training.train_config import VARIANTS as VARIANTS
from training.train_config import TrainConfig, check_resumable

# ---------------------------------------------------------------------------------------------------- distributed


def init_distributed() -> tuple[int, int, bool]:
    """(rank, world size, whether this call created the process group); torchrun sets the env vars."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return 0, 1, False
    import torch.distributed as dist

    created = not dist.is_initialized()
    if created:
        dist.init_process_group("gloo")
    return dist.get_rank(), dist.get_world_size(), created


def all_reduce_mean(tensors: list[torch.Tensor], world: int) -> None:
    """Average ``tensors`` in place over the ranks with one flat all-reduce."""
    if world == 1 or not tensors:
        return
    import torch.distributed as dist

    flat = torch.cat([t.reshape(-1) for t in tensors])
    dist.all_reduce(flat)
    flat /= world
    offset = 0
    for t in tensors:
        t.copy_(flat[offset:offset + t.numel()].view_as(t))
        offset += t.numel()


# ---------------------------------------------------------------------------------------------------- training


@torch.no_grad()
def validation_bc(policy: Policy, batches: list) -> float | None:
    """Mean BC NLL (nats per step) over the validation batches, weighted by their scene counts."""
    if not batches:
        return None
    total = sum(bc_loss(policy, b).item() * len(b.segment_ids) for b in batches)
    return total / sum(len(b.segment_ids) for b in batches)


EGO_INPUT = "encoder.ego.dense1.weight"


def load_widened(policy: Policy, state: dict[str, torch.Tensor]) -> None:
    """Load a policy's weights into ``policy``, which may read more ego features than the source (new
    trailing input columns of the ego group's first layer, e.g. the lead features): those columns start at
    zero, so the widened policy computes exactly what the source did until training moves them."""
    own = policy.state_dict()
    src = state.get(EGO_INPUT)
    if src is not None and own[EGO_INPUT].shape != src.shape:
        if own[EGO_INPUT].shape[0] != src.shape[0] or own[EGO_INPUT].shape[1] < src.shape[1]:
            raise PlannerError(f"--init-from: the ego layer {tuple(src.shape)} does not fit "
                               f"{tuple(own[EGO_INPUT].shape)}")
        wide = torch.zeros_like(own[EGO_INPUT])
        wide[:, :src.shape[1]] = src
        state = {**state, EGO_INPUT: wide}
    policy.load_state_dict(state)


def _progress_error(metrics: dict[str, Any]) -> float:
    ratio = metrics.get("val_progress_ratio")
    return abs(ratio - 100.0) if ratio is not None else math.inf


def better(val: dict[str, Any], best: dict[str, Any]) -> bool:
    """Closed-loop validation ``val`` beats the ``best`` record: higher success, or the same success with
    a route progress ratio nearer 100 %."""
    success = val["val_success"] or 0.0
    return success > best["success"] or (success == best["success"]
                                          and _progress_error(val) < _progress_error(best.get("metrics", {})))


def reset_dx_residual(policy: Policy) -> None:
    """Zero the head's dx mean outputs: a source trained against the speed-keeping base learned its speed
    changes relative to it, which the longitudinal prior now makes; the widened start drives the prior's dx."""
    k, width = policy.cfg.num_components, 1 + 2 * ACTION_DIM
    rows = torch.arange(k) * width + 1                       # [logit, dx, dy, dheading, 3 log-scales] per component
    with torch.no_grad():
        policy.head.weight[rows] = 0.0
        policy.head.bias[rows] = 0.0


def train(cfg: TrainConfig, argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run (or resume) one training run; returns the last metrics record."""
    out = Path(cfg.out)
    weights = cfg.loss_weights()
    command = shlex.join(sys.argv if argv is None else argv)

    # ---- distributed: one process unless torchrun started several
    rank, world, own_group = init_distributed()
    main_proc = rank == 0
    if cfg.batch_size % world:
        raise PlannerError(f"batch size {cfg.batch_size} is not divisible by {world} processes")

    # ---- seeding: every rank alike (same initial models, same noise for the global batch)
    random.seed(cfg.seed)
    np.random.seed(cfg.seed)                  # noqa: NPY002 (the legacy global stream, for code that uses it)
    torch.manual_seed(cfg.seed)
    noise_gen = torch.Generator().manual_seed(cfg.seed)

    # ---- data
    reader = DatasetReader(cfg.data)
    train_pool = reader.split_indices("train")
    if len(train_pool) == 0:
        raise PlannerError(f"{cfg.data}: no train segments")
    features = cfg.features()
    examples = SegmentExamples(cfg.data, cfg.horizon, features, route_source=cfg.route_source)
    perturbation = Perturbation(probability=cfg.perturb) if cfg.perturb else None
    dart = Dart(probability=cfg.dart) if cfg.dart else None
    batches = StepBatches(examples, train_pool, cfg.batch_size, cfg.seed, cfg.steps, rank, world, perturbation,
                          dart)
    val_pool = reader.split_indices("val")[:cfg.val_segments]
    val_batches = ([examples.batch(val_pool[i:i + cfg.batch_size]) for i in range(0, len(val_pool), cfg.batch_size)]
                   if main_proc else [])

    # ---- models and optimizers
    base = PolicyConfig(residual_actions=cfg.residual_actions, lane_prior_gain=cfg.lane_prior,
                        lane_prior_rate=cfg.lane_prior_rate,
                        idm_prior=cfg.idm_prior, sign_prior=cfg.sign_prior, curve_prior=cfg.curve_prior,
                        yield_prior=cfg.yield_prior, light_dilemma=cfg.light_dilemma,
                        yield_turning=cfg.yield_turning)
    base = dataclasses.replace(base, encoder=dataclasses.replace(base.encoder, route_frame=cfg.route_frame,
                                                                 lead_features=cfg.lead_features))
    policy = Policy(with_route(base, cfg.path))
    disc_cfg = DiscriminatorConfig()
    if cfg.disc_dynamics:
        disc_cfg = dataclasses.replace(disc_cfg, encoder=dataclasses.replace(disc_cfg.encoder, ego_motion="dynamics"))
    disc = Discriminator(with_route(disc_cfg, cfg.path)) if cfg.adversarial else None
    if cfg.compile:                      # the step is called T times per rollout with the same shapes
        policy.step = torch.compile(policy.step, dynamic=False)  # type: ignore[method-assign]
    opt_policy = torch.optim.Adam(policy.parameters(), lr=cfg.lr)
    opt_disc = torch.optim.Adam(disc.parameters(), lr=cfg.lr) if disc is not None else None
    params = list(policy.parameters()) + (list(disc.parameters()) if disc is not None else [])

    # ---- run directory: fresh, or resume from the checkpoint
    ckpt_path, config_path, metrics_path = out / CHECKPOINT_FILE, out / CONFIG_FILE, out / METRICS_FILE
    start = 0
    best: dict[str, Any] | None = None          # {"step", "success", ...} of best.pt
    resumed_ema: dict[str, torch.Tensor] | None = None
    grad_ema: dict[str, float] = {}             # EMA gradient norms of the BC and closed-loop terms
    run_info: dict[str, Any] = {
        "config": cfg.to_json(), "dataset_id": reader.dataset_id,
        "dataset_root": cfg.data if "://" in cfg.data else str(Path(cfg.data).resolve()),
        "git_commit": git_commit(), "code_version": code_version(), "command": command, "world_size": world,
        "torch": torch.__version__, "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "features": dataclasses.asdict(features),
        "model": {"policy": dataclasses.asdict(policy.cfg),
                  "discriminator": dataclasses.asdict(disc.cfg) if disc is not None else None},
        "resumes": []}
    if ckpt_path.exists():
        if not cfg.resume:
            raise PlannerError(f"{ckpt_path} exists: pass --resume to continue that run, or choose another --out")
        ckpt = load_checkpoint(ckpt_path)
        check_resumable(ckpt["config"], cfg, ckpt["dataset_id"], reader.dataset_id)
        policy.load_state_dict(ckpt["policy"])
        opt_policy.load_state_dict(ckpt["opt_policy"])
        if disc is not None and opt_disc is not None:
            disc.load_state_dict(ckpt["discriminator"])
            opt_disc.load_state_dict(ckpt["opt_discriminator"])
        restore_rng_states(ckpt["rng"], noise_gen)
        start = int(ckpt["step"])
        best, grad_ema = ckpt.get("best"), ckpt.get("grad_ema", grad_ema)
        resumed_ema = ckpt.get("ema_policy")
        if config_path.exists():
            previous = json.loads(config_path.read_text())
            run_info = {**previous, "config": cfg.to_json(),
                        "resumes": [*previous.get("resumes", []),
                                    {"step": start, "command": command, "git_commit": run_info["git_commit"],
                                     "world_size": world, "created": run_info["created"]}]}
    elif cfg.init_from:
        src = Path(cfg.init_from)               # a run directory (its best.pt, else checkpoint.pt) or a .pt file
        src_ckpt = src if src.is_file() else src / BEST_FILE if (src / BEST_FILE).exists() else src / CHECKPOINT_FILE
        init = load_checkpoint(src_ckpt)
        load_widened(policy, init["policy"])
        if cfg.idm_prior and not (init.get("config") or {}).get("idm_prior"):
            reset_dx_residual(policy)
        from core.fileio import sha256_file

        # enough to rebuild the start: the source run's step (its batches are a function of the step)
        run_info["init_from"] = {"path": str(src_ckpt), "step": init.get("step"), "sha256": sha256_file(src_ckpt),
                                 "config": init.get("config")}
    if not ckpt_path.exists() and world > 1:
        import torch.distributed as dist

        for p in params:                                    # the same seed gives the same init; make sure
            dist.broadcast(p.data, 0)
    # Why an average: closed-loop fine-tuning swings (validation 65 -> 42 -> 50 % within 300 steps at lr
    # 3e-5); the average of the recent weights moves less than any one of them. A fresh module, not a
    # deepcopy: ``policy.step`` may be a compiled function bound to ``policy``.
    ema_policy: Policy | None = None
    if cfg.ema:
        ema_policy = Policy(policy.cfg)
        ema_policy.load_state_dict(resumed_ema if resumed_ema is not None else policy.state_dict())
        ema_policy.requires_grad_(False)
    if main_proc:
        out.mkdir(parents=True, exist_ok=True)
        for stale in out.glob(".*.tmp"):                   # a kill mid-write leaves these; never read
            stale.unlink()
        write_json(config_path, run_info)
        # drop what was logged past the checkpoint (all of it for a fresh start)
        kept = [r for r in read_metrics(metrics_path) if r["step"] <= start] if start else []
        atomic_write(metrics_path, lambda f: f.write("".join(json.dumps(r) + "\n" for r in kept).encode()))

    def log(record: dict[str, Any]) -> None:
        with open(metrics_path, "a") as f:
            f.write(json.dumps(record, allow_nan=True) + "\n")

    def checkpoint(step: int) -> None:
        state = {"step": step, "config": cfg.to_json(), "dataset_id": reader.dataset_id,
                 "policy": policy.state_dict(), "opt_policy": opt_policy.state_dict(),
                 "discriminator": disc.state_dict() if disc is not None else None,
                 "opt_discriminator": opt_disc.state_dict() if opt_disc is not None else None,
                 "rng": rng_states(noise_gen), "best": best, "grad_ema": grad_ema,
                 "ema_policy": ema_policy.state_dict() if ema_policy is not None else None}
        save_checkpoint(ckpt_path, state)
        plot_curves(read_metrics(metrics_path), out / CURVES_FILE,
                    f"{cfg.variant}: {Path(cfg.out).name} (batch {cfg.batch_size}, horizon {cfg.horizon})")

    def closed_loop_validation(step: int) -> dict[str, float]:
        """Sampled closed-loop rollouts on the first val segments; writes best.pt when success improves (or
        equals the best with a progress ratio nearer 100 %: a prior that already drives well leaves the
        success flat while training corrects its speed, and step 0 must not win that tie)."""
        nonlocal best
        judged = ema_policy if ema_policy is not None else policy
        with torch.no_grad():
            report = evaluate(reader, "validation", "validation", limit=cfg.val_closed_loop, seed=cfg.seed,
                              batch_policy=LearnedPolicy.live(judged, features, seed=cfg.seed,
                                                              route_source=cfg.route_source))
        policy.train()
        m = report["metrics"]
        val = {f"val_{k}": m[k]["mean"] for k in ("success", "offroad", "collision", "route_failure",
                                                   "progress_ratio")}
        if best is None or better(val, best):
            best = {"step": step, "success": val["val_success"] or 0.0, "metrics": val}
            save_checkpoint(out / BEST_FILE, {"step": step, "config": cfg.to_json(), "dataset_id": reader.dataset_id,
                                              "policy": judged.state_dict(), "validation": report,
                                              "ema": cfg.ema})
        return val

    if main_proc and start == 0:
        first: dict[str, Any] = {"step": 0, "examples": 0}
        if (val := validation_bc(policy, val_batches)) is not None:
            first["val_bc"] = val
        if cfg.val_closed_loop:
            first.update(closed_loop_validation(0))
        log(first)

    # ---- the loop
    from tqdm import tqdm

    bar = tqdm(total=cfg.steps, initial=start, unit="step", dynamic_ncols=True, disable=not main_proc)
    record: dict[str, Any] = {"step": start}
    t_run, t_data = time.perf_counter(), time.perf_counter()
    for step, batch in enumerate(step_loader(batches, start, cfg.workers), start=start):
        t0 = time.perf_counter()
        values: dict[str, torch.Tensor] = {}
        bc_part: torch.Tensor | None = None
        warm = step < cfg.disc_warmup          # only D learns: the policy's terms weigh nothing, it is not stepped
        w = dataclasses.replace(weights, mgail=0.0, bc=0.0, trajectory=0.0) if warm else weights
        if cfg.closed_loop:
            gumbel, normal = draw_noise((cfg.batch_size, cfg.samples, cfg.horizon), policy.cfg.num_components,
                                        noise_gen)
            t_roll = cfg.rollout_steps(step)
            rows = slice(rank * (cfg.batch_size // world), (rank + 1) * (cfg.batch_size // world))
            losses = mgail_bc_losses(policy, disc, batch, (gumbel[rows, :, :t_roll], normal[rows, :, :t_roll]),
                                     w, cfg.bptt_window)
            total = losses.total
            values.update(l2_policy=losses.l2_policy)
            if disc is not None:
                values.update(discriminator=losses.discriminator, mgail=losses.mgail,
                              l2_discriminator=losses.l2_discriminator,
                              d_expert_acc=(losses.expert_logits > 0).float().mean(),
                              d_policy_acc=(losses.policy_logits < 0).float().mean())
            if w.trajectory:
                values["trajectory"] = losses.trajectory
            if w.bc:
                values["bc"] = losses.bc
                if cfg.balance_bc:
                    bc_part = w.bc * losses.bc
                    total = total - bc_part
        else:
            bc, l2 = bc_loss(policy, batch), policy.l2_penalty(weights.l2)
            total = weights.bc * bc + l2
            values.update(bc=bc, l2_policy=l2)
        values = {"loss": total + bc_part if bc_part is not None else total, **values}

        opt_policy.zero_grad(set_to_none=True)
        if opt_disc is not None:
            opt_disc.zero_grad(set_to_none=True)
        reduced: set[int] = set()             # parameters whose gradients are already averaged over the ranks
        if bc_part is not None:
            # BC's gradient (~1e3, tight GMM scales) would drown the closed-loop terms' (~1-10): give it the
            # closed-loop terms' EMA norm times the weight ratio, so "adversarial : BC = 2 : 1" holds in norm
            pp = [p for p in policy.parameters()]
            g_bc = [g if g is not None else torch.zeros_like(p)
                    for p, g in zip(pp, torch.autograd.grad(bc_part, pp, retain_graph=True, allow_unused=True),
                                    strict=True)]
            total.backward()
            g_cl = [p.grad if p.grad is not None else torch.zeros_like(p) for p in pp]
            # the norms below are the global batch's: average both parts over the ranks first (each rank's
            # own half has other norms, and the update would depend on the number of processes)
            all_reduce_mean(g_bc + g_cl, world)
            reduced = {id(p) for p in pp}
            n_bc = float(torch.sqrt(sum((g.square().sum() for g in g_bc), torch.zeros(()))))
            n_cl = float(torch.sqrt(sum((g.square().sum() for g in g_cl), torch.zeros(()))))
            for key, n in (("bc", n_bc), ("closed_loop", n_cl)):
                grad_ema[key] = n if key not in grad_ema else 0.98 * grad_ema[key] + 0.02 * n
            ratio = (weights.bc / max(weights.mgail * cfg.adversarial + weights.trajectory, 1e-12)
                     * grad_ema["closed_loop"] / max(grad_ema["bc"], 1e-12))
            for p, gc, g in zip(pp, g_cl, g_bc, strict=True):
                p.grad = gc + ratio * g
            values["grad_norm_bc_raw"] = torch.tensor(n_bc)
            values["grad_norm_closed_loop_raw"] = torch.tensor(n_cl)
        else:
            total.backward()
        all_reduce_mean([p.grad for p in params if p.grad is not None and id(p) not in reduced], world)
        grad_norms = {"grad_norm_policy": torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip)}
        if not warm:
            opt_policy.step()
        if ema_policy is not None and not warm:
            with torch.no_grad():
                for avg, p in zip(ema_policy.parameters(), policy.parameters(), strict=True):
                    avg.lerp_(p, 1.0 - cfg.ema)
                for buf, live in zip(ema_policy.buffers(), policy.buffers(), strict=True):
                    buf.copy_(live)
        if disc is not None and opt_disc is not None:
            grad_norms["grad_norm_discriminator"] = torch.nn.utils.clip_grad_norm_(disc.parameters(), cfg.grad_clip)
            opt_disc.step()

        scalars = torch.stack([v.detach().float() for v in values.values()])
        all_reduce_mean([scalars], world)                   # log the global batch's means
        done = step + 1
        record = {"step": done, "examples": done * cfg.batch_size,
                  **{k: float(v) for k, v in zip(values, scalars.tolist(), strict=True)},
                  **{k: float(v) for k, v in grad_norms.items()},
                  "seconds": time.perf_counter() - t0, "data_seconds": t0 - t_data,
                  "elapsed_s": time.perf_counter() - t_run}
        at_eval = done % cfg.eval_every == 0 or done == cfg.steps
        if main_proc:
            if at_eval and (val := validation_bc(policy, val_batches)) is not None:
                record["val_bc"] = val
            if at_eval and cfg.val_closed_loop:
                record.update(closed_loop_validation(done))
                record["best_step"] = best["step"] if best else None
            log(record)
            if at_eval:
                checkpoint(done)
            bar.set_postfix({k: f"{record[k]:.3g}" for k in ("bc", "discriminator", "mgail") if k in record},
                            refresh=False)
            bar.update(1)
        t_data = time.perf_counter()
    bar.close()
    if own_group:
        import torch.distributed as dist

        dist.destroy_process_group()
    return record
