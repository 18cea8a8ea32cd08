"""A trained run as a closed-loop policy for ``core.evaluation``: batched rollouts of the AV over whole
segments, other agents on log playback (the paper's Table 1 setting).

``LearnedPolicy(run_dir)`` loads ``config.json`` + ``checkpoint.pt`` written by ``planner train``; calling
it on lists of segments and goal routes returns the segments with the AV's future replaced by one sampled
closed-loop rollout each (seeded noise, so an evaluation is reproducible).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from core.errors import PlannerError
from core.features import FeatureConfig, from_frame
from core.maps import load_map
from core.scene import CURRENT_STEP, DT_S, SEGMENT_STEPS, RouteRef, Segment
from training.batch import collate, segment_example
from training.gmm import draw_noise
from training.losses import policy_rollout
from training.model import EncoderConfig, Policy, PolicyConfig

HORIZON = SEGMENT_STEPS - CURRENT_STEP - 1          # the whole 9 s future


class LearnedPolicy:
    batch_size = 32

    def __init__(self, run_dir: str | Path, seed: int = 0, naive: bool = False):
        run = Path(run_dir)
        config_path, ckpt_path = run / "config.json", run / "checkpoint.pt"
        if not config_path.exists() or not ckpt_path.exists():
            raise PlannerError(f"{run} is not a trained run (needs config.json and checkpoint.pt from planner train)")
        info = json.loads(config_path.read_text())
        self.name = run.name
        self.naive = naive          # the naive re-encoding encoder form (same parameters; the ablation row)
        self.run_info = info
        cfg = _tuples(info["model"]["policy"])
        cfg["encoder"] = EncoderConfig(**_tuples(cfg["encoder"]))
        self.policy = Policy(PolicyConfig(**cfg))
        state = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        self.policy.load_state_dict(state["policy"])
        self.policy.eval()
        self.step = int(state.get("step", 0))
        self.generator = torch.Generator().manual_seed(seed)
        self.features = FeatureConfig()

    def __call__(self, segments: list[Segment], routes: list[RouteRef]) -> list[Segment]:
        examples = []
        for seg, route in zip(segments, routes, strict=True):
            conditioned = dataclasses.replace(seg, logged_route=route)   # the goal route the policy follows
            examples.append(segment_example(conditioned, load_map(seg.map_id), HORIZON, self.features))
        batch = collate(examples)
        noise = draw_noise((len(examples), 1, HORIZON), self.policy.cfg.num_components, self.generator)
        with torch.no_grad():
            rollout = policy_rollout(self.policy, batch, noise, naive=self.naive)
        poses = rollout.poses[:, 0].double().numpy()                                     # (B, T + 1, 3)
        return [_with_av_future(seg, ex.packed.frame, p) for seg, ex, p in zip(segments, examples, poses,
                                                                                   strict=True)]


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


def _tuples(d: dict) -> dict:
    """JSON turns tuples into lists; dataclass configs want tuples back."""
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
