"""The model's inputs (static scene, per-step agents and lights, the AV's track) and the delta dynamics.

Dynamic inputs come per step (``StepInputs``): in training the agents' and lights' logs; a service has
no future, so it passes the agents' predicted states (or holds them) and the lights' current states for
every step, history included (``PackedFeatures`` has only the current light states).

Delta dynamics (paper, "Delta Actions Model"): s' = s + a, with (dx, dy) rotated from the AV frame into
the scene frame and heading += dheading (``delta_step``); ``delta_actions`` is its exact inverse.

"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from core.scene import DT_S

# ----------------------------------------------------------------------------------------------------
# Inputs


@dataclass
class StaticInputs:
    """Per scene, scene frame (``core.features.PackedFeatures`` as tensors, batch first).

    roadgraph (B, R, 7) + mask (B, R); route (B, P, 4) + mask (B, P); lights (B, L, 8) + mask (B, L): only
    the light geometry [x, y, dx, dy] is static, its states come per step (``StepInputs``); signs (B, G, 4)
    + mask (B, G): the stop and yield signs' lines (none: G = 0 or None)."""

    roadgraph: torch.Tensor
    roadgraph_mask: torch.Tensor
    route: torch.Tensor
    route_mask: torch.Tensor
    lights: torch.Tensor
    lights_mask: torch.Tensor
    signs: torch.Tensor | None = None
    signs_mask: torch.Tensor | None = None


@dataclass
class StepInputs:
    """Per scene and step, shared by all samples, scene frame. T steps (T may be 1).

    agents (B, T, N, 7) [x, y, cos h, sin h, speed, length, width] + agents_mask (B, T, N);
    light_states (B, T, L, 4) one-hot [unknown, red, yellow, green] of the packed lights."""

    agents: torch.Tensor
    agents_mask: torch.Tensor
    light_states: torch.Tensor

    def steps(self, start: int, stop: int) -> StepInputs:
        return StepInputs(self.agents[:, start:stop], self.agents_mask[:, start:stop],
                          self.light_states[:, start:stop])


@dataclass
class AVTrack:
    """The AV over T steps in the scene frame. pose (B, T, 3) [x, y, heading]; motion (B, T, 3): the delta
    action that led into each pose, in the AV frame of the step before ([speed * dt, 0, 0] where there is
    no previous pose); valid (B, T); size (B, 2) [length, width] in metres."""

    pose: torch.Tensor
    motion: torch.Tensor
    valid: torch.Tensor
    size: torch.Tensor

    def steps(self, start: int, stop: int) -> AVTrack:
        return AVTrack(self.pose[:, start:stop], self.motion[:, start:stop], self.valid[:, start:stop], self.size)


def delta_step(pose: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """s' = s + a: pose (..., 3) scene frame, action (..., 3) [dx, dy] in the AV frame, dheading."""
    c, s = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    return torch.stack([pose[..., 0] + c * action[..., 0] - s * action[..., 1],
                        pose[..., 1] + s * action[..., 0] + c * action[..., 1],
                        pose[..., 2] + action[..., 2]], dim=-1)


def delta_actions(pose: torch.Tensor) -> torch.Tensor:
    """Inverse of ``delta_step`` along a track: (..., T, 3) -> (..., T-1, 3); dheading wrapped to (-pi, pi]."""
    d = pose[..., 1:, :2] - pose[..., :-1, :2]
    h = pose[..., :-1, 2]
    c, s = torch.cos(h), torch.sin(h)
    dh = pose[..., 1:, 2] - h
    return torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1],
                        torch.atan2(torch.sin(dh), torch.cos(dh))], dim=-1)


def av_track_from_packed(ego: torch.Tensor, ego_mask: torch.Tensor) -> AVTrack:
    """The packed AV history (B, H, 7) [x, y, cos h, sin h, speed, length, width] + mask (B, H) as a track
    (what serving has). The first valid step's motion is [speed * dt, 0, 0]."""
    pose = torch.stack([ego[..., 0], ego[..., 1], torch.atan2(ego[..., 3], ego[..., 2])], dim=-1)
    first = torch.stack([ego[..., 4] * DT_S, torch.zeros_like(ego[..., 4]), torch.zeros_like(ego[..., 4])], -1)
    prev = torch.cat([first[:, :1], delta_actions(pose)], dim=1)
    prev_valid = torch.cat([torch.zeros_like(ego_mask[:, :1]), ego_mask[:, :-1]], dim=1)
    motion = torch.where((prev_valid & ego_mask).unsqueeze(-1), prev, first)
    return AVTrack(pose, motion, ego_mask, ego[:, -1, 5:7])
