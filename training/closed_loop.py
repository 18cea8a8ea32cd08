"""A trained run as a closed-loop policy for ``core.evaluation``: batched rollouts of the AV over whole
segments, other agents on log playback (the paper's Table 1 setting) or, with reactive agents
(``core.sim.reactive``), stepped together with the AV.

``LearnedPolicy(run_dir)`` loads ``config.json`` + ``best.pt`` (the checkpoint chosen by closed-loop
validation; ``checkpoint="last"``: ``checkpoint.pt``, the latest step; a run without ``best.pt`` uses
``checkpoint.pt``) written by ``planner train``; ``LearnedPolicy.live(policy, features)`` wraps a model that
is being trained (the trainer's closed-loop validation). Calling it on lists of segments and goal routes
returns the segments with the AV's future replaced by one sampled closed-loop rollout each (seeded noise,
so an evaluation is reproducible). The feature packing is the run's own (``config.json`` "features";
runs made before it was recorded used the radius-only packing).
"""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path

import numpy as np
import torch

from core.errors import PlannerError
from core.features import FeatureConfig, feature_config_from_dict, from_frame, to_frame
from core.maps import load_map
from core.routing.lane_follow import without_goal
from core.scene import CURRENT_STEP, DT_S, SEGMENT_STEPS, RouteRef, Segment
from core.sim.reactive import ReactiveAgents
from training.batch import collate, segment_example
from training.encoder import EncoderConfig
from training.gmm import draw_noise
from training.inputs import StepInputs, delta_step
from training.losses import policy_rollout
from training.model import Policy, PolicyConfig

HORIZON = SEGMENT_STEPS - CURRENT_STEP - 1          # the whole 9 s future
ROUTE_SOURCES = ("goal", "lane_follow")


class LearnedPolicy:
    batch_size = 32

    def __init__(self, run_dir: str | Path, seed: int = 0, naive: bool = False, checkpoint: str = "best",
                 actions: str = "sample", route_source: str | None = None):
        run = Path(run_dir)
        if checkpoint not in ("best", "last"):
            raise PlannerError(f"checkpoint must be best or last, got {checkpoint!r}")
        config_path, ckpt_path = run / "config.json", run / "checkpoint.pt"
        if checkpoint == "best" and (run / "best.pt").exists():
            ckpt_path = run / "best.pt"
        if not config_path.exists() or not ckpt_path.exists():
            raise PlannerError(f"{run} is not a trained run (needs config.json and checkpoint.pt from planner train)")
        info = json.loads(config_path.read_text())
        cfg = _tuples(info["model"]["policy"])
        cfg["encoder"] = EncoderConfig(**{**LEGACY_ENCODER, **_tuples(cfg["encoder"])})
        policy = Policy(PolicyConfig(**cfg))
        state = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        policy.load_state_dict(state["policy"])
        # a run not told the goal (TrainConfig.lane_follow) follows its lane unless the caller says otherwise
        own = "lane_follow" if info.get("config", {}).get("lane_follow") else "goal"
        self._setup(run.name, policy, run_features(info), seed, naive, actions, route_source or own)
        # rebuilds this policy in an evaluation worker (core.evaluation, --workers)
        self.factory = functools.partial(LearnedPolicy, run, seed, naive, checkpoint, actions, self.route_source)
        self.run_info = info
        self.step = int(state.get("step", 0))
        self.checkpoint_file = ckpt_path.name

    @classmethod
    def live(cls, policy: Policy, features: FeatureConfig, seed: int = 0, name: str = "validation",
             route_source: str = "goal") -> LearnedPolicy:
        """A policy object (e.g. the one being trained) as an evaluation policy; call under ``torch.no_grad``."""
        self = cls.__new__(cls)
        self._setup(name, policy, features, seed, False, "sample", route_source)
        self.run_info, self.step, self.checkpoint_file = {}, 0, ""
        return self

    def _setup(self, name: str, policy: Policy, features: FeatureConfig, seed: int, naive: bool,
               actions: str, route_source: str) -> None:
        if actions not in ("sample", "mode"):
            raise PlannerError(f"actions must be sample or mode, got {actions!r}")
        if route_source not in ROUTE_SOURCES:
            raise PlannerError(f"route_source must be one of {', '.join(ROUTE_SOURCES)}, got {route_source!r}")
        # goal: the policy follows the goal route it is judged by; lane_follow: it is not told the goal and
        # follows its lane, straight on at forks (core.routing.lane_follow; the route-conditioning ablation)
        self.route_source = route_source
        self.name = name
        self.actions = actions      # sample: the paper's evaluation; mode: the best component's mean
        self.naive = naive          # the naive re-encoding encoder form (same parameters; the ablation row)
        self.policy = policy.eval()
        self.generator = torch.Generator().manual_seed(seed)
        self.features = features

    def skip(self, n: int) -> None:
        """Advance the noise stream past a call on ``n`` segments (what a worker scoring later batches skips)."""
        draw_noise((n, 1, HORIZON), self.policy.cfg.num_components, self.generator)

    def __call__(self, segments: list[Segment], routes: list[RouteRef],
                 worlds: list[ReactiveAgents | None] | None = None) -> list[Segment]:
        """One rollout per segment along its goal route. ``worlds`` (reactive agents, one per segment or
        None): the AV is stepped inside them, the packed agents they control seen where they are."""
        examples = []
        for seg, route in zip(segments, routes, strict=True):
            conditioned = dataclasses.replace(seg, logged_route=route)   # the goal route the policy follows ...
            if self.route_source == "lane_follow":                       # ... or, not told it, its lane
                conditioned = without_goal(conditioned)
            examples.append(segment_example(conditioned, load_map(seg.map_id), HORIZON, self.features))
        batch = collate(examples)
        noise = draw_noise((len(examples), 1, HORIZON), self.policy.cfg.num_components, self.generator)
        reactive = worlds is not None and any(w is not None for w in worlds)
        with torch.no_grad():
            if reactive:
                assert worlds is not None
                poses = self._reactive_rollout(segments, examples, batch, noise, worlds)
            else:
                rollout = policy_rollout(self.policy, batch, noise, naive=self.naive, mode=self.actions == "mode")
                poses = rollout.poses[:, 0].double().numpy()                             # (B, T + 1, 3)
        out = [_with_av_future(seg, ex.packed.frame, p) for seg, ex, p in zip(segments, examples, poses,
                                                                                  strict=True)]
        if reactive:
            assert worlds is not None
            out = [w.segment(o) if w is not None else o for o, w in zip(out, worlds, strict=True)]
        return out

    def _reactive_rollout(self, segments: list[Segment], examples: list, batch, noise,
                          worlds: list[ReactiveAgents | None]) -> np.ndarray:
        """``Policy.rollout`` one step at a time (one sample per scene), the worlds stepped with the AV's
        new pose after each step and the agents they control re-packed into the next step's inputs.
        Without controlled agents it is the same computation as ``Policy.rollout`` (tested)."""
        policy = self.policy
        gumbel, normal = noise
        h_len = batch.history
        cache = policy.encode_static(batch.static, naive=self.naive)
        history = batch.history_track
        if h_len > 1:
            warm = policy.encode_dynamic(cache, batch.steps.steps(0, h_len - 1))
            state = policy.warm_up(cache, warm, history.steps(0, h_len - 1))
        else:
            state = policy.initial_state(len(examples), 1, normal)
        pose, motion = history.pose[:, -1:], history.motion[:, -1:]
        agents, mask, lights = batch.steps.agents.clone(), batch.steps.agents_mask, batch.steps.light_states
        # (scene, packed slot, segment row) for every packed agent a world controls
        controlled = []
        for b, (seg, ex, w) in enumerate(zip(segments, examples, worlds, strict=True)):
            if w is None:
                continue
            row_of_id = {int(i): r for r, i in enumerate(seg.agent_ids.tolist())}
            for slot, aid in enumerate(ex.packed.agent_ids.tolist()):
                if aid >= 0 and row_of_id[aid] in w.rows:
                    controlled.append((b, slot, row_of_id[aid]))
        poses = [pose[:, 0].double().numpy()]
        for k in range(HORIZON):
            t = h_len - 1 + k                                    # the inputs' index of segment step CURRENT + k
            # with turning yield paths the step before too: the agents' yaw rates need it
            lo = max(t - 1, 0) if policy.cfg.yield_turning else t
            dyn = policy.encode_dynamic(cache, StepInputs(agents[:, lo:t + 1], mask[:, lo:t + 1], lights[:, lo:t + 1]))
            gmm, state = policy.step(cache, dyn.steps(t - lo, t - lo + 1), pose, motion, history.size, state)
            action = (gmm.mode_of_best_component() if self.actions == "mode"
                      else gmm.sample(gumbel[:, :, k], normal[:, :, k]))
            pose, motion = delta_step(pose, action), action
            now = pose[:, 0].double().numpy()
            for b, (ex, w) in enumerate(zip(examples, worlds, strict=True)):
                if w is None:
                    continue
                frame = ex.packed.frame
                xy, before = from_frame(now[b, :2], frame), from_frame(poses[-1][b, :2], frame)
                w.step(float(xy[0]), float(xy[1]), float(now[b, 2] + frame[2]),
                       float(np.linalg.norm(xy - before)) / DT_S)
            poses.append(now)
            if k + 1 < HORIZON:
                for b, slot, row in controlled:
                    w = worlds[b]
                    assert w is not None
                    st, frame = w.states(CURRENT_STEP + k + 1), examples[b].packed.frame
                    xy = to_frame(np.array([st.x[row], st.y[row]]), frame)
                    dh = st.heading[row] - frame[2]
                    agents[b, t + 1, slot] = torch.tensor([xy[0], xy[1], np.cos(dh), np.sin(dh), st.speed[row],
                                                           st.length[row], st.width[row]], dtype=agents.dtype)
        return np.stack(poses, 1)                                                        # (B, T + 1, 3)


def _with_av_future(seg: Segment, frame: np.ndarray, poses: np.ndarray) -> Segment:
    """The segment with the AV's states after the current step taken from scene-frame ``poses`` (T + 1, 3)."""
    t = seg.agents
    e = seg.ego_index
    xy = from_frame(poses[1:, :2], frame)
    x, y, h, v = (np.array(getattr(t, f), dtype=np.float64) for f in ("x", "y", "heading", "speed"))
    x[e, CURRENT_STEP + 1:] = xy[:, 0]
    y[e, CURRENT_STEP + 1:] = xy[:, 1]
    h[e, CURRENT_STEP + 1:] = poses[1:, 2] + frame[2]
    prev = np.vstack([[x[e, CURRENT_STEP], y[e, CURRENT_STEP]], xy[:-1]])
    v[e, CURRENT_STEP + 1:] = np.linalg.norm(xy - prev, axis=1) / DT_S
    return dataclasses.replace(seg, agents=dataclasses.replace(t, x=x, y=y, heading=h, speed=v))


def run_features(info: dict) -> FeatureConfig:
    """The feature packing a run was trained with (its config.json; runs made before it was recorded used
    the legacy radius-only packing)."""
    return feature_config_from_dict(info.get("features", {}))


# What a stored encoder config meant before a field existed (models and runs keep what they were trained on).
LEGACY_ENCODER = {"route_frame_curvature": False}


def _tuples(d: dict) -> dict:
    """JSON turns tuples into lists; dataclass configs want tuples back."""
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
