"""What one training run is configured with (``TrainConfig``): the variants of Table 1 and their loss weights,
the checks on every field, and which fields a resumed run may change (``check_resumable``)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from core.errors import PlannerError
from core.features import FeatureConfig
from core.scene import CURRENT_STEP, SEGMENT_STEPS
from training.losses import LossWeights

PAPER_VARIANTS = ("bc", "bc_route", "mgail", "mgail_route", "mgail_bc", "mgail_bc_route")
# extra, clearly named: + the closed-loop trajectory term (training.losses.trajectory_loss); not in the paper
TRAJ_VARIANTS = ("bc_traj_route", "mgail_bc_traj_route")
VARIANTS = PAPER_VARIANTS + TRAJ_VARIANTS
MAX_HORIZON = SEGMENT_STEPS - CURRENT_STEP - 1          # future steps a segment holds after the current one
SIGN_SLOTS = 8      # sign stop lines packed for the sign prior (those on the route ahead first)
# may change between a run and its resume: they do not change what the steps compute
RESUMABLE_CHANGES = ("data", "out", "steps", "eval_every", "workers", "resume", "val_segments", "val_closed_loop",
                     "compile")


@dataclass(frozen=True)
class TrainConfig:
    variant: str                         # one of VARIANTS: bc | mgail | mgail_bc, each optionally + "_route"
    data: str                            # dataset root (planner gen-data); trains on "train", validates on "val"
    out: str                             # run directory (runs/NAME)
    steps: int = 1000                    # optimizer steps; the budget is steps x batch_size for every variant
    batch_size: int = 8                  # global batch (scenes per step, split across data-parallel ranks)
    horizon: int = 30                    # future steps (2 s at 15 Hz) for BC targets and closed-loop rollouts
    bptt_window: int | None = None       # detach the rollout every W steps (None: backprop the whole horizon)
    samples: int = 1                     # closed-loop rollouts per scene per step (MGAIL variants)
    lr: float = 3e-4                     # Adam, both models (paper)
    grad_clip: float = 10.0              # max L2 norm of each model's gradient (paper)
    seed: int = 0                        # seeds python, numpy, torch (init), the noise stream and the batches
    eval_every: int = 100                # validation, checkpoint and curves every K steps (and at the end)
    val_segments: int = 16               # the first N val segments score the BC NLL
    workers: int = 0                     # DataLoader worker processes (0: batches built inline)
    resume: bool = False                 # continue from out/checkpoint.pt (a fresh start if there is none)
    weights: LossWeights | None = None   # None: from the variant (bc*: BC only; mgail*: adversarial only;
    #                                      mgail_bc*: LossWeights(), adversarial : BC = 2 : 1; *_traj*: + L_traj)
    perturb: float = 0.0                 # share of training examples turned into recovery demonstrations
    #                                      (training.augment; 0: the logged tracks only)
    dart: float = 0.0                    # share of the other examples driven with DART noise and labelled
    #                                      with a lane-keeping controller's clean actions (training.augment)
    balance_bc: bool = False             # rescale the BC gradient to the closed-loop terms' (EMA) norm times
    #                                      the weight ratio, so the weights mean what they say
    curriculum_steps: int = 0            # rollouts grow from 15 steps to ``horizon`` over these steps (0: off)
    residual_actions: bool = False       # the policy predicts the change of the action (PolicyConfig)
    route_frame: bool = False            # the AV's offset and heading error against the route join its
    #                                      own features (route variants; EncoderConfig.route_frame)
    lane_prior: float = 0.0              # the means are offsets from a lane-keeping prior action with this
    #                                      gain (1/m; PolicyConfig.lane_prior_gain; 0: off)
    lane_prior_rate: float = 0.0         # ... its gain rate / speed (1/s) with lane_prior the floor (0: off)
    lead_features: bool = False          # the gaps to the car ahead on the route and to a red light join the
    #                                      ego group (EncoderConfig.lead_features; route-frame policies)
    idm_prior: bool = False              # the lane prior's dx follows IDM on the lead and the red light
    #                                      (PolicyConfig.idm_prior; needs lane_prior and lead_features)
    sign_prior: bool = False             # ... and stops at stop and yield signs, waits 1 s, goes (needs idm_prior;
    #                                      PolicyConfig.sign_prior, FeatureConfig.max_signs = SIGN_SLOTS)
    curve_prior: bool = False            # ... and slows for curves ahead (PolicyConfig.curve_prior)
    yield_prior: bool = False            # ... and yields at conflicts with crossing traffic (PolicyConfig.yield_prior)
    light_dilemma: bool = False          # ... and drives through lights it cannot stop for (PolicyConfig.light_dilemma)
    yield_turning: bool = False          # ... the yield prior's paths bend at the agents' yaw rates (needs yield_prior)
    agent_corridor: float = 0.0          # route variants: FeatureConfig.agent_corridor_m (0: the nearest agents only)
    disc_dynamics: bool = False          # the discriminator sees [ax, yaw acceleration, jerk] too (EncoderConfig)
    compile: bool = False                # torch.compile the rollout step (~1.35x on CPU after ~90 s compiling)
    init_from: str | None = None         # a fresh run starts from this policy: a run dir (best.pt, else
    #                                      checkpoint.pt) or a checkpoint file
    val_closed_loop: int = 0             # closed-loop validation on this many val segments (sampled actions,
    #                                      other agents on log) every eval_every steps; best.pt by success
    disc_warmup: int = 0                 # the first N steps train only the discriminator (the policy and its
    #                                      average stay as initialised), so D separates before it steers
    relative_mgail: float | None = None  # the paper's relative MGAIL weight lambda_P / (lambda_P + lambda_BC)
    #                                      for mgail_bc* variants (None: the paper's 2/3)
    ema: float = 0.0                     # Polyak average of the policy's weights, decay per step (0: off);
    #                                      closed-loop validation and best.pt use the average
    lane_follow: bool = False            # variants without route: the route group, route frame and priors
    #                                      follow the lane-follow route (core.routing.lane_follow: the AV's lane,
    #                                      straight on at forks), not the goal, which it is not told

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise PlannerError(f"unknown variant {self.variant!r}; variants are {', '.join(VARIANTS)}")
        for name in ("steps", "batch_size", "samples", "eval_every", "val_segments"):
            if getattr(self, name) < 1:
                raise PlannerError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 1 <= self.horizon <= MAX_HORIZON:
            raise PlannerError(f"horizon must be in 1..{MAX_HORIZON} (a segment's future), got {self.horizon}")
        if self.bptt_window is not None and self.bptt_window < 1:
            raise PlannerError(f"bptt_window must be >= 1, got {self.bptt_window}")
        if self.workers < 0 or not (self.lr > 0 and self.grad_clip > 0):
            raise PlannerError("workers must be >= 0 and lr, grad_clip > 0")
        if not (0.0 <= self.perturb <= 1.0 and 0.0 <= self.dart <= 1.0) or min(self.curriculum_steps,
                                                                                self.val_closed_loop) < 0:
            raise PlannerError("perturb and dart must be in [0, 1]; curriculum_steps, val_closed_loop >= 0")
        if self.disc_warmup < 0 or (self.disc_warmup and not self.adversarial):
            raise PlannerError("disc_warmup must be >= 0 and needs an adversarial (mgail*) variant")
        if self.relative_mgail is not None and not (0.0 < self.relative_mgail < 1.0
                                                    and self.variant.startswith("mgail_bc")):
            raise PlannerError("relative_mgail must be in (0, 1) and needs an mgail_bc* variant")
        if not 0.0 <= self.ema < 1.0:
            raise PlannerError(f"ema must be in [0, 1), got {self.ema}")
        if self.disc_dynamics and not self.adversarial:
            raise PlannerError("disc_dynamics needs an adversarial (mgail*) variant")
        if self.lane_follow and self.route:
            raise PlannerError("lane_follow is for the variants without route (a route variant follows its goal)")
        if self.agent_corridor < 0 or (self.agent_corridor and not self.path):
            raise PlannerError("agent_corridor must be >= 0 and needs a route variant or lane_follow (it packs "
                               "along the route)")
        if self.lead_features and not (self.route_frame and self.path):
            raise PlannerError("lead_features needs route-frame features and a route variant or lane_follow")
        if self.route_frame and not self.path:
            raise PlannerError("route_frame needs a route variant or lane_follow (a path to measure against)")
        if self.lane_prior < 0 or (self.lane_prior and not (self.residual_actions and self.route_frame
                                                             and self.path)):
            raise PlannerError("lane_prior must be >= 0 and needs residual actions, route-frame features and a "
                               "route variant or lane_follow")
        if self.idm_prior and not (self.lane_prior and self.lead_features):
            raise PlannerError("idm_prior needs lane_prior and lead_features")
        if self.lane_prior_rate < 0 or (self.lane_prior_rate and not self.lane_prior):
            raise PlannerError("lane_prior_rate must be >= 0 and needs lane_prior (its floor)")
        if (self.sign_prior or self.curve_prior or self.yield_prior or self.light_dilemma) and not self.idm_prior:
            raise PlannerError("sign_prior, curve_prior, yield_prior and light_dilemma need idm_prior")
        if self.yield_turning and not self.yield_prior:
            raise PlannerError("yield_turning bends the yield prior's paths: it needs yield_prior")

    @property
    def route(self) -> bool:
        return self.variant.endswith("_route")

    @property
    def path(self) -> bool:
        """Whether the policy follows a path: its goal route, or (lane_follow) the lane-follow route."""
        return self.route or self.lane_follow

    @property
    def route_source(self) -> str:
        """What the policy is conditioned on (``training.closed_loop.ROUTE_SOURCES``)."""
        return "lane_follow" if self.lane_follow else "goal"

    @property
    def adversarial(self) -> bool:
        return self.variant.startswith("mgail")

    @property
    def closed_loop(self) -> bool:
        """Whether a step rolls the policy out (adversarial or trajectory terms)."""
        return self.adversarial or "_traj" in self.variant

    def features(self) -> FeatureConfig:
        """Route variants pack the roadgraph along the route corridor too (lane_follow: along its path); the
        others never see the route, not even through which roadgraph points are packed."""
        if not self.path:
            return FeatureConfig(roadgraph_corridor_m=0.0)
        return FeatureConfig(max_signs=SIGN_SLOTS if self.sign_prior else 0, agent_corridor_m=self.agent_corridor)

    def rollout_steps(self, step: int) -> int:
        """Rollout length at 0-based ``step``: the curriculum's multiple of 15 steps (1 s), up to horizon."""
        if not self.curriculum_steps or step >= self.curriculum_steps:
            return self.horizon
        grown = 15 + (self.horizon - 15) * step / self.curriculum_steps
        return max(1, min(self.horizon, 15 * int(grown // 15)))

    def loss_weights(self) -> LossWeights:
        if self.weights is not None:
            return self.weights
        rel = self.relative_mgail
        if self.variant == "mgail_bc_traj_route":
            return LossWeights(trajectory=1.0) if rel is None else LossWeights(mgail=rel, bc=1.0 - rel, trajectory=1.0)
        if self.variant == "bc_traj_route":
            return LossWeights(discriminator=0.0, mgail=0.0, bc=1.0, trajectory=1.0)
        if self.variant.startswith("mgail_bc"):
            return LossWeights() if rel is None else LossWeights.from_relative_mgail(rel)
        if self.adversarial:
            return LossWeights(discriminator=1.0, mgail=1.0, bc=0.0)
        return LossWeights(discriminator=0.0, mgail=0.0, bc=1.0)

    def to_json(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "weights": dataclasses.asdict(self.loss_weights())}


def check_resumable(saved: dict[str, Any], cfg: TrainConfig, saved_dataset: str, dataset: str) -> None:
    now = cfg.to_json()
    # a field added after the run was saved means its default there (the run could not have set it)
    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
    saved = {**{k: defaults[k] for k in now if k not in saved and k in defaults}, **saved}
    diff = sorted(k for k in set(saved) | set(now) if k not in RESUMABLE_CHANGES and saved.get(k) != now.get(k))
    if diff:
        raise PlannerError("cannot resume: the run was made with different "
                           + ", ".join(f"{k} ({saved.get(k)!r} != {now.get(k)!r})" for k in diff))
    if saved_dataset != dataset:
        raise PlannerError(f"cannot resume: the run trained on dataset {saved_dataset}, --data is {dataset}")
