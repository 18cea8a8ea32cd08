"""Data adapter: a ``core`` Segment + RoadMap -> the model's tensors, and collation into batches.

One example covers the S = H + T steps [CURRENT_STEP - H + 1, CURRENT_STEP + T] (H = the packing history,
T = the training horizon), all in the scene frame of ``core.features.pack_segment`` at CURRENT_STEP:

* static: the packed roadgraph, route and light geometry (``StaticInputs``);
* steps (per step, shared by every sample of the scene): the packed agents' states (their history is the
  packed ``agents`` array, their future is read from the log for the same rows) and the packed lights'
  states (looked up per step: ``PackedFeatures`` does not say which light is which, so each packed light
  is matched by position to the map's traffic-light stop lines);
* expert: the AV's logged poses (x, y, heading), the delta action leading into each pose (the first one
  [speed * dt, 0, 0]), its size; expert_actions (S - 1, 3): a_t = pose_{t+1} - pose_t with (dx, dy)
  rotated into the AV's frame at t and dheading wrapped, exactly ``training.inputs.delta_actions`` (the
  inverse of the rollout's ``delta_step``).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch

from core.features import FeatureConfig, PackedFeatures, pack_segment, to_frame
from core.maps.types import RoadMap
from core.scene import CURRENT_STEP, DT_S, LIGHT_UNKNOWN, SEGMENT_STEPS, Segment
from training.inputs import AVTrack, StaticInputs, StepInputs, delta_actions

LIGHT_STATES = 4


@dataclass(frozen=True)
class SceneExample:
    """numpy, one scene. av_pose (S, 3) float64; agents (S, N, 7), agents_mask (S, N); light_states (S, L)
    LIGHT_* codes; S = history + horizon steps starting at CURRENT_STEP - history + 1. ``av_label`` and
    ``av_reference`` are set by ``training.augment.dart_example`` only."""

    segment_id: str
    packed: PackedFeatures
    av_pose: np.ndarray
    av_speed: np.ndarray
    agents: np.ndarray
    agents_mask: np.ndarray
    light_states: np.ndarray
    history: int
    horizon: int
    av_label: np.ndarray | None = None       # (S, 3) the pose each action should reach (DART); None: av_pose
    av_reference: np.ndarray | None = None   # (S, 3) the trajectory term's target; None: av_pose


def segment_example(segment: Segment, road_map: RoadMap, horizon: int, config: FeatureConfig | None = None
                    ) -> SceneExample:
    config = config or FeatureConfig()
    h = config.history
    lo, hi = CURRENT_STEP - h + 1, CURRENT_STEP + horizon + 1
    if lo < 0 or hi > SEGMENT_STEPS or horizon < 1:
        raise ValueError(f"steps [{lo}, {hi}) do not fit a segment of {SEGMENT_STEPS} steps")
    packed = pack_segment(segment, road_map, config, CURRENT_STEP)
    frame, t = packed.frame, segment.agents
    e = segment.ego_index

    av_xy = to_frame(np.stack([t.x[e, lo:hi], t.y[e, lo:hi]], -1), frame)
    av_pose = np.concatenate([av_xy, (t.heading[e, lo:hi].astype(np.float64) - frame[2])[:, None]], -1)

    # packed agents are named by id: map them back to segment rows
    row_of_id = {int(i): r for r, i in enumerate(segment.agent_ids.tolist())}
    n = len(packed.agent_ids)
    agents = np.zeros((hi - lo, n, 7), np.float64)
    mask = np.zeros((hi - lo, n), bool)
    for slot, aid in enumerate(packed.agent_ids.tolist()):
        if aid < 0:
            continue
        r = row_of_id[aid]
        xy = to_frame(np.stack([t.x[r, lo:hi], t.y[r, lo:hi]], -1), frame)
        dh = t.heading[r, lo:hi].astype(np.float64) - frame[2]
        agents[:, slot] = np.stack([xy[:, 0], xy[:, 1], np.cos(dh), np.sin(dh), t.speed[r, lo:hi],
                                    t.length[r, lo:hi], t.width[r, lo:hi]], -1)
        mask[:, slot] = t.valid[r, lo:hi]
    agents[~mask] = 0.0

    light_states = np.full((hi - lo, len(packed.lights_mask)), LIGHT_UNKNOWN, np.int64)
    seg_index = {int(i): k for k, i in enumerate(segment.light_ids.tolist())}
    for slot in np.flatnonzero(packed.lights_mask).tolist():
        k = seg_index.get(int(packed.light_ids[slot]))
        if k is not None:
            light_states[:, slot] = segment.light_states[k, lo:hi]
    return SceneExample(segment.segment_id, packed, av_pose, t.speed[e, lo:hi].astype(np.float64), agents, mask,
                        light_states, h, horizon)


@dataclass
class SceneBatch:
    """B scenes as tensors; S = history + horizon steps, index history - 1 = CURRENT_STEP.

    static: ``StaticInputs``; steps: ``StepInputs`` over the S steps; expert: ``AVTrack`` over the S steps;
    expert_actions (B, S - 1, 3): the action from each expert pose toward the next (DART: toward the label
    pose); reference (B, S, 3): the closed-loop trajectory term's target (the expert's poses unless DART set
    one); ego, ego_mask: the packed AV history (B, H, 7), (B, H), what serving has instead of ``expert``."""

    static: StaticInputs
    steps: StepInputs
    expert: AVTrack
    expert_actions: torch.Tensor
    ego: torch.Tensor
    ego_mask: torch.Tensor
    history: int
    horizon: int
    segment_ids: list[str]
    reference: torch.Tensor | None = None

    @property
    def reference_pose(self) -> torch.Tensor:
        return self.expert.pose if self.reference is None else self.reference

    @property
    def current(self) -> int:
        return self.history - 1

    @property
    def history_track(self) -> AVTrack:
        """The expert over the history steps, current included (a rollout's start)."""
        return self.expert.steps(0, self.history)

    @property
    def expert_future_states(self) -> torch.Tensor:
        """(B, T + 1, 3) the AV's logged poses from the current step on (index 0: the current pose)."""
        return self.expert.pose[:, self.current:]

    @property
    def expert_future_actions(self) -> torch.Tensor:
        """(B, T, 3) the expert's delta actions from the current step on."""
        return self.expert_actions[:, self.current:]

    @property
    def agents_future(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, T, N, 7), (B, T, N): the packed agents' logged states at steps CURRENT + 1 .. CURRENT + T."""
        return self.steps.agents[:, self.history:], self.steps.agents_mask[:, self.history:]

    def to(self, dtype: torch.dtype) -> SceneBatch:
        def cast(x):
            return x.to(dtype) if torch.is_floating_point(x) else x

        def cast_all(obj):
            return type(obj)(**{f.name: cast(getattr(obj, f.name)) for f in fields(obj)})

        return SceneBatch(cast_all(self.static), cast_all(self.steps), cast_all(self.expert),
                          cast(self.expert_actions), cast(self.ego), self.ego_mask, self.history, self.horizon,
                          self.segment_ids, None if self.reference is None else cast(self.reference))


def collate(examples: list[SceneExample], dtype: torch.dtype = torch.float32) -> SceneBatch:
    if not examples or len({(x.history, x.horizon) for x in examples}) != 1:
        raise ValueError("collate needs examples with one history and horizon")

    def stack(get, as_dtype=dtype):
        return torch.as_tensor(np.stack([get(x) for x in examples])).to(as_dtype)

    def stack_bool(get):
        return torch.as_tensor(np.stack([get(x) for x in examples]).astype(bool))

    static = StaticInputs(
        roadgraph=stack(lambda x: x.packed.roadgraph), roadgraph_mask=stack_bool(lambda x: x.packed.roadgraph_mask),
        route=stack(lambda x: x.packed.route), route_mask=stack_bool(lambda x: x.packed.route_mask),
        lights=stack(lambda x: x.packed.lights), lights_mask=stack_bool(lambda x: x.packed.lights_mask),
        signs=stack(lambda x: x.packed.signs), signs_mask=stack_bool(lambda x: x.packed.signs_mask))
    one_hot = torch.nn.functional.one_hot(stack(lambda x: x.light_states, torch.int64), LIGHT_STATES)
    steps = StepInputs(stack(lambda x: x.agents), stack_bool(lambda x: x.agents_mask), one_hot.to(dtype))

    pose = stack(lambda x: x.av_pose, torch.float64)
    actions = delta_actions(pose)                                       # float64, then cast
    if any(x.av_label is not None for x in examples):                   # DART: act toward the label pose
        label = stack(lambda x: x.av_pose if x.av_label is None else x.av_label, torch.float64)
        actions = delta_actions(torch.stack([pose[:, :-1], label[:, 1:]], dim=2)).squeeze(2)
    reference = None
    if any(x.av_reference is not None for x in examples):
        reference = stack(lambda x: x.av_pose if x.av_reference is None else x.av_reference)
    speed = stack(lambda x: x.av_speed, torch.float64)
    first = torch.stack([speed[:, 0] * DT_S, torch.zeros_like(speed[:, 0]), torch.zeros_like(speed[:, 0])], -1)
    motion = torch.cat([first[:, None], actions], dim=1)
    size = stack(lambda x: x.packed.ego[-1, 5:7])
    expert = AVTrack(pose.to(dtype), motion.to(dtype), torch.ones(pose.shape[:2], dtype=torch.bool), size)
    return SceneBatch(static, steps, expert, actions.to(dtype), stack(lambda x: x.packed.ego),
                      stack_bool(lambda x: x.packed.ego_mask), examples[0].history, examples[0].horizon,
                      [x.segment_id for x in examples], reference)
