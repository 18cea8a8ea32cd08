"""Torch references for the exported rollout (tests, bench/export.py): ``Policy.rollout`` on exactly the
inputs the runtime feeds ``model.onnx``."""

from __future__ import annotations

import torch

from export.onnx_export import PACKED_INPUTS
from training.inputs import StaticInputs, StepInputs, av_track_from_packed
from training.model import Policy


def runtime_inputs(example) -> dict:
    """``PolicyRuntime.rollout`` arguments from a ``training.batch.SceneExample`` (its logged future):
    packed, agents_future (T, N, 7), agents_future_mask (T, N), light_states (T, L, 4) one-hot at current + k."""
    import numpy as np

    h, t = example.history, example.horizon
    states = example.light_states[h - 1: h - 1 + t]
    return {"packed": example.packed, "agents_future": example.agents[h: h + t].astype(np.float32),
            "agents_future_mask": example.agents_mask[h: h + t],
            "light_states": np.eye(4, dtype=np.float32)[states]}


def reference_rollout(policy: Policy, packed, agents_future, agents_future_mask, light_states,
                      noise: tuple, naive: bool = False):
    """``Policy.rollout`` (torch eager) on the runtime's inputs: history steps see the packed agents and the
    packed light states, rollout step k the agents at current + k and ``light_states[k]``."""
    gumbel, normal = (torch.as_tensor(x)[None] for x in noise)
    t = normal.shape[2]
    f = {k: torch.as_tensor(getattr(packed, k)) for k in PACKED_INPUTS}
    h = f["ego"].shape[0]
    static = StaticInputs(f["roadgraph"][None], f["roadgraph_mask"][None], f["route"][None], f["route_mask"][None],
                          f["lights"][None], f["lights_mask"][None])
    if policy.cfg.sign_prior:
        static.signs, static.signs_mask = torch.as_tensor(packed.signs)[None], torch.as_tensor(packed.signs_mask)[None]
    agents = torch.cat([f["agents"].transpose(0, 1), torch.as_tensor(agents_future[: t - 1])])[None]
    mask = torch.cat([f["agents_mask"].transpose(0, 1), torch.as_tensor(agents_future_mask[: t - 1])])[None]
    lights = torch.cat([f["lights"][None, :, 4:8].expand(h - 1, -1, -1), torch.as_tensor(light_states[:t])])[None]
    with torch.no_grad():
        cache = policy.encode_static(static, naive=naive)
        dynamic = policy.encode_dynamic(cache, StepInputs(agents, mask, lights))
        return policy.rollout(cache, dynamic, av_track_from_packed(f["ego"][None], f["ego_mask"][None]),
                              (gumbel, normal))
