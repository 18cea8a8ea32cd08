"""``planner train``, ``planner export`` and ``planner diagnose``: the commands that make, ship and examine a
learned policy (each imports torch only when it runs)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from cli.args import dataset_root, existing_file, positive_int
from core.errors import PlannerError

# Kept literal so `planner --help` needs no torch; tests/test_train.py checks them against training.train.
TRAIN_VARIANTS = ("bc", "bc_route", "mgail", "mgail_route", "mgail_bc", "mgail_bc_route", "bc_traj_route",
                  "mgail_bc_traj_route")
TRAIN_DEFAULTS = {"steps": 1000, "batch_size": 8, "horizon": 30, "seed": 0, "eval_every": 100, "workers": 0,
                  "disc_warmup": 0, "lr": 3e-4, "perturb": 0.0, "dart": 0.0, "curriculum_steps": 0,
                  "val_closed_loop": 0, "lane_prior": 0.0, "lane_prior_rate": 0.0, "agent_corridor": 0.0}


def add_flags(p: argparse.ArgumentParser, **helps: str) -> None:
    """On/off options, each given as dest=help (``--route-frame`` for ``route_frame``), in --help in that order."""
    for dest, text in helps.items():
        p.add_argument("--" + dest.replace("_", "-"), action="store_true", help=text)


def configure_train(p: argparse.ArgumentParser) -> None:
    d = TRAIN_DEFAULTS
    p.add_argument("--variant", required=True, choices=TRAIN_VARIANTS,
                   help="losses: bc (BC only), mgail (adversarial only), mgail_bc (adversarial : BC = 2 : 1); "
                        "_route: with the route features; _traj: + the closed-loop trajectory term (not in the "
                        "paper)")
    p.add_argument("--data", required=True, type=dataset_root, metavar="DIR",
                   help="dataset root (planner gen-data): a path or an fsspec URL")
    p.add_argument("--out", required=True, type=Path, metavar="runs/NAME", help="run directory")
    p.add_argument("--steps", type=positive_int, default=d["steps"], metavar="N",
                   help=f"optimizer steps; every variant trains on steps x batch size segments (default {d['steps']})")
    p.add_argument("--batch-size", type=positive_int, default=d["batch_size"], metavar="B",
                   help=f"scenes per step, over all processes (default {d['batch_size']})")
    p.add_argument("--horizon", type=positive_int, default=d["horizon"], metavar="T",
                   help=f"future steps for BC targets and closed-loop rollouts (default {d['horizon']}, 15 Hz)")
    p.add_argument("--bptt-window", type=positive_int, metavar="W",
                   help="truncate backprop through the rollout every W steps (default: the whole horizon)")
    p.add_argument("--seed", type=int, default=d["seed"], help=f"seed (default {d['seed']})")
    add_flags(p, resume="continue from runs/NAME/checkpoint.pt exactly (a fresh start if there is none)")
    p.add_argument("--eval-every", type=positive_int, default=d["eval_every"], metavar="K",
                   help=f"validation, checkpoint and curves every K steps (default {d['eval_every']})")
    p.add_argument("--workers", type=int, default=d["workers"], metavar="N",
                   help=f"data-loader worker processes, 0 builds batches inline (default {d['workers']})")
    p.add_argument("--lr", type=float, default=d["lr"], help=f"Adam learning rate (default {d['lr']})")
    p.add_argument("--perturb", type=float, default=d["perturb"], metavar="P",
                   help="share of training examples made recovery demonstrations (training/augment.py; "
                        f"default {d['perturb']})")
    p.add_argument("--dart", type=float, default=d["dart"], metavar="P",
                   help="share of the remaining examples driven with DART noise, labelled with a lane "
                        f"keeper's clean actions (training/augment.py; default {d['dart']})")
    p.add_argument("--ema", type=float, default=0.0, metavar="DECAY",
                   help="keep a Polyak average of the policy's weights (e.g. 0.99); closed-loop validation and "
                        "best.pt use it (default: off)")
    p.add_argument("--disc-warmup", type=int, default=d["disc_warmup"], metavar="N",
                   help="mgail* variants: the first N steps train only the discriminator (the policy stays as "
                        "initialised), so it separates before its gradient moves the policy")
    p.add_argument("--relative-mgail", type=float, metavar="R",
                   help="mgail_bc* variants: the paper's relative MGAIL weight lambda_P / (lambda_P + lambda_BC) "
                        "(default 2/3)")
    add_flags(p, balance_bc="scale the BC gradient to the closed-loop terms' norm times the weight ratio")
    p.add_argument("--curriculum-steps", type=int, default=d["curriculum_steps"], metavar="N",
                   help="rollouts grow from 1 s to --horizon over the first N steps (default: off)")
    p.add_argument("--val-closed-loop", type=int, default=d["val_closed_loop"], metavar="N",
                   help="closed-loop validation on N val segments every --eval-every steps; keeps best.pt "
                        "by success (default: off)")
    add_flags(p, residual_actions="the policy's mixture means are the previous action plus a learned change",
              route_frame="route variants: the AV's lateral offset and heading error against the route join its "
                          "own features")
    p.add_argument("--lane-prior", type=float, default=d["lane_prior"], metavar="GAIN",
                   help="the mixture means are offsets from a lane-keeping prior action (gain in 1/m, e.g. 0.1; "
                        "needs --residual-actions --route-frame; default: off)")
    p.add_argument("--lane-prior-rate", type=float, default=d["lane_prior_rate"], metavar="RATE",
                   help="with --lane-prior: scale its gain with speed to RATE / speed (1/s, e.g. 1.5), the "
                        "--lane-prior gain its floor, so an offset decays in time at every speed (default: off)")
    add_flags(p,
              lead_features="route variants with --route-frame: the gaps along the route to the car ahead and to a "
                            "red light's stop line join the AV's own features",
              idm_prior="with --lane-prior and --lead-features: the prior's speed follows IDM on the car ahead and "
                        "the red light instead of keeping the previous speed",
              sign_prior="with --idm-prior: the prior also stops at stop and yield signs, stands 1 s and goes, as "
                         "the expert does",
              curve_prior="with --idm-prior: the prior's desired speed is capped by the route's curves ahead, as "
                          "the expert's is",
              yield_prior="with --idm-prior: the prior also yields at conflicts with crossing and merging traffic "
                          "(whoever reaches the shared spot later waits), as the expert does")
    p.add_argument("--agent-corridor", type=float, default=d["agent_corridor"], metavar="M",
                   help="route variants: up to a quarter of the agent slots for cars within M m of the route ahead "
                        "that the nearest-first packing leaves out (0: nearest only)")
    add_flags(p,
              disc_dynamics="mgail* variants: the discriminator also sees the AV's acceleration, yaw acceleration "
                            "and jerk over the rollout (the paper's D(s) sees pose and speed)",
              light_dilemma="with --idm-prior: the prior stops for a yellow or red light only when it can (at most "
                            "3.25 / 5 m/s^2), else drives through, as the expert does",
              yield_turning="with --yield-prior: the agents' paths bend at their yaw rates (a turning car claims "
                            "no conflict on a route it never reaches)",
              compile="torch.compile the rollout step (faster closed-loop steps after ~1-2 min of compiling)",
              lane_follow="variants without route: not told the goal, the route group, --route-frame and the "
                          "priors follow the AV's lane, straight on at forks (core.routing.lane_follow)")
    p.add_argument("--init-from", type=Path, metavar="runs/NAME",
                   help="start a fresh run from another policy: a run directory (best.pt, else checkpoint.pt) "
                        "or a .pt file")


def run_train(args: argparse.Namespace) -> int:
    from training.train import TrainConfig, train
    if args.workers < 0:
        raise PlannerError(f"--workers must be >= 0, got {args.workers}")
    cfg = TrainConfig(variant=args.variant, data=str(args.data), out=str(args.out), steps=args.steps,
                      batch_size=args.batch_size, horizon=args.horizon, bptt_window=args.bptt_window,
                      seed=args.seed, eval_every=args.eval_every, workers=args.workers, resume=args.resume,
                      lr=args.lr, perturb=args.perturb, dart=args.dart, ema=args.ema, balance_bc=args.balance_bc,
                      curriculum_steps=args.curriculum_steps, val_closed_loop=args.val_closed_loop,
                      residual_actions=args.residual_actions, route_frame=args.route_frame, compile=args.compile,
                      lane_prior=args.lane_prior, lead_features=args.lead_features, idm_prior=args.idm_prior,
                      sign_prior=args.sign_prior, lane_prior_rate=args.lane_prior_rate, curve_prior=args.curve_prior,
                      yield_prior=args.yield_prior, light_dilemma=args.light_dilemma, yield_turning=args.yield_turning,
                      disc_warmup=args.disc_warmup,
                      agent_corridor=args.agent_corridor, disc_dynamics=args.disc_dynamics,
                      relative_mgail=args.relative_mgail, lane_follow=args.lane_follow,
                      init_from=str(args.init_from) if args.init_from else None)
    last = train(cfg, ["planner", *sys.argv[1:]])
    if os.environ.get("RANK", "0") != "0":                          # under torchrun, rank 0 speaks
        return 0
    if "loss" not in last:
        print(f"{args.out}: nothing to do, the run is at step {last['step']} of {args.steps}")
    else:
        print(f"{args.out}: step {last['step']}, loss {last['loss']:.4g}"
              + (f", val BC NLL {last['val_bc']:.4g}" if "val_bc" in last else ""))
    return 0


# ---------------------------------------------------------------------------------------------- export
def configure_export(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, type=Path, metavar="runs/NAME",
                   help="trained run directory (config.json + checkpoint.pt of planner train)")
    p.add_argument("--out", required=True, type=Path, metavar="models/NAME",
                   help="model directory to write (model.onnx, model_batched.onnx + manifest.json)")
    p.add_argument("--name", help="model name (default: the run directory's name)")
    p.add_argument("--version", help="model version (default: <run>-step<N>-<sha256 prefix>)")
    p.add_argument("--eval-report", type=existing_file, metavar="PATH",
                   help="planner eval report (.json) to ship as the evaluation summary "
                        "(default: reports/<run name>_unbiased.json if present)")


def run_export(args: argparse.Namespace) -> int:
    import shlex

    from export.package import export_run  # torch: imported only here

    manifest = export_run(args.checkpoint, args.out, name=args.name, version=args.version,
                          eval_report=args.eval_report, command=shlex.join(["planner", *sys.argv[1:]]))
    size = manifest["files"]["model"]["bytes"]
    print(f"{args.out}: {manifest['name']} {manifest['version']}, model.onnx {size / 1e6:.2f} MB, "
          f"sha256 {manifest['sha256'][:12]}, evaluation {'included' if manifest['evaluation'] else 'none'}")
    return 0


# ---------------------------------------------------------------------------------------------- diagnose
def configure_diagnose(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", required=True, type=Path, metavar="runs/NAME", help="trained run directory")
    p.add_argument("--data", required=True, type=dataset_root, metavar="DIR",
                   help="dataset root (planner gen-data): a path or an fsspec URL")
    p.add_argument("--test-set", default="validation",
                   choices=("validation", "unbiased", "route_generalization", "interactive", "unseen_town"),
                   help="segments to diagnose on (default validation: the val split)")
    p.add_argument("--limit", type=positive_int, default=256, metavar="N", help="segments (default 256)")
    p.add_argument("--seed", type=int, default=0, help="seed of the draw and the noise (default 0)")
    p.add_argument("--checkpoint-file", choices=("best", "last"), default="best",
                   help="best.pt (closed-loop validation; default) or checkpoint.pt")
    p.add_argument("--out", type=Path, metavar="reports/NAME",
                   help="write NAME.json and NAME.md (default reports/diagnosis_<run name>)")


def run_diagnose(args: argparse.Namespace) -> int:
    import shlex

    from training import diagnose as dg  # torch: imported only here

    if not args.policy.is_dir():
        raise PlannerError(f"--policy {args.policy}: not a trained run directory")
    report = dg.diagnose(args.policy, args.data, args.test_set, args.limit, args.seed, args.checkpoint_file)
    out = args.out or Path("reports") / f"diagnosis_{args.policy.name}"
    for path in dg.write(report, out, shlex.join(["planner", *sys.argv[1:]])):
        print(path)
    return 0
