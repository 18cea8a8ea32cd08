"""A /plan request as the arrays ``core.features.pack`` and the verification take.

Histories of different lengths are aligned at the current (last) state and front-padded as invalid.
Agents' futures: the given states where valid; past the end of a given future, and for agents without one,
an extrapolation from the last valid state: constant velocity (heading and speed held; the default) or, with
``options.agent_forecast = "turn_rate"``, the last step's yaw rate decaying (``core.planning.forecast``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.features import PackedFeatures, to_frame
from core.planning.forecast import turn_rate_forecast, yaw_rate
from core.scene import DT_S, LIGHT_CODES, LIGHT_UNKNOWN
from service.api.schemas import Agent, PlanRequest, Track

LIGHT_STATES = 4      # one-hot [unknown, red, yellow, green], the model's light-state layout


@dataclass(frozen=True)
class SceneArrays:
    """ego_hist (H, 7) [x, y, heading, speed, length, width, valid]; others_hist (A, H, 6) [x, y, heading,
    speed, length, width] + others_valid (A, H); others_ids (A,); light_ids (L,), light_states (L,) LIGHT_*."""

    ego_hist: np.ndarray
    others_hist: np.ndarray
    others_valid: np.ndarray
    others_ids: np.ndarray
    light_ids: np.ndarray
    light_states: np.ndarray


def _track_array(track: Track) -> tuple[np.ndarray, np.ndarray]:
    """(n, 4) [x, y, heading, speed] and valid (n,)."""
    states = np.stack([track.x, track.y, track.heading, track.speed_mps], axis=-1).astype(np.float64)
    valid = np.ones(len(track.x), bool) if track.valid is None else np.asarray(track.valid, bool)
    return states, valid


def scene_arrays(req: PlanRequest) -> SceneArrays:
    ego_states, ego_valid = _track_array(req.ego.history)
    n = len(ego_valid)
    ego_hist = np.concatenate([ego_states, np.tile([req.ego.length_m, req.ego.width_m], (n, 1)),
                               ego_valid[:, None].astype(np.float64)], axis=1)
    h = max([len(a.history.x) for a in req.agents], default=1)
    a = len(req.agents)
    others = np.zeros((a, h, 6))
    valid = np.zeros((a, h), bool)
    for i, agent in enumerate(req.agents):
        st, va = _track_array(agent.history)
        k = len(va)
        others[i, h - k:, :4] = st
        others[i, :, 4:] = agent.length_m, agent.width_m
        valid[i, h - k:] = va
    ids = np.array([ag.id for ag in req.agents], dtype=np.int64)
    light_ids = np.array(list(req.traffic_lights), dtype=np.int64)
    light_states = np.array([LIGHT_CODES[s] for s in req.traffic_lights.values()], dtype=np.int64)
    return SceneArrays(ego_hist, others, valid, ids, light_ids, light_states)


def _future_of(agent: Agent, horizon: int, forecast: str = "constant_velocity") -> tuple[np.ndarray, np.ndarray]:
    """(T, 4) [x, y, heading, speed] map frame and valid (T,) over the next T steps; past what is given,
    ``forecast`` (``constant_velocity``, or ``turn_rate``: ``core.planning.forecast``)."""
    cur, _ = _track_array(agent.history)
    hist_valid = np.ones(len(cur), bool) if agent.history.valid is None else np.asarray(agent.history.valid)
    out = np.zeros((horizon, 4))
    ok = np.zeros(horizon, bool)
    last, last_step = cur[np.flatnonzero(hist_valid)[-1]], 0
    given = 0
    if agent.future is not None:
        fut, fval = _track_array(agent.future)
        given = min(len(fval), horizon)
        out[:given], ok[:given] = fut[:given], fval[:given]
        seen = np.flatnonzero(fval[:given])
        if len(seen):
            last, last_step = fut[seen[-1]], int(seen[-1]) + 1
    rest = np.arange(given, horizon)
    if len(rest) and forecast == "turn_rate":
        w0 = _last_yaw_rate(cur, hist_valid, fut if given else None, fval[:given] if given else None)
        x0, y0, h0, v0 = (float(v) for v in last[:4])
        ahead = turn_rate_forecast(x0, y0, h0, v0, w0, int(rest[-1] + 1 - last_step), DT_S)
        out[rest], ok[rest] = ahead[rest - last_step], True
    elif len(rest):
        dt = (rest + 1 - last_step) * DT_S
        out[rest, 0] = last[0] + last[3] * np.cos(last[2]) * dt
        out[rest, 1] = last[1] + last[3] * np.sin(last[2]) * dt
        out[rest, 2], out[rest, 3] = last[2], last[3]
        ok[rest] = True
    return out, ok


def _last_yaw_rate(hist: np.ndarray, hist_valid: np.ndarray, fut: np.ndarray | None,
                   fut_valid: np.ndarray | None) -> float:
    """The yaw rate of the last step between two consecutive valid states (history, then the given future);
    0 when the last valid state has no valid one just before it."""
    if fut is None or fut_valid is None:
        states, valid = hist, hist_valid
    else:
        states, valid = np.concatenate([hist, fut[:len(fut_valid)]]), np.concatenate([hist_valid, fut_valid])
    j = np.flatnonzero(valid)
    if len(j) < 2 or j[-1] - j[-2] != 1:
        return 0.0
    return yaw_rate(float(states[j[-2], 2]), float(states[j[-1], 2]), DT_S)


def agent_futures(req: PlanRequest, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Every agent's future over the horizon: states (A, T, 4) [x, y, heading, speed] and valid (A, T);
    past a given future, and for agents without one, ``options.agent_forecast``'s extrapolation."""
    states = np.zeros((len(req.agents), horizon, 4))
    valid = np.zeros((len(req.agents), horizon), bool)
    for i, agent in enumerate(req.agents):
        states[i], valid[i] = _future_of(agent, horizon, req.options.agent_forecast)
    return states, valid


def agent_boxes(req: PlanRequest, states: np.ndarray) -> np.ndarray:
    """(A, T, 5) [x, y, length, width, heading] from future states (A, T, 4)."""
    size = np.array([[a.length_m, a.width_m] for a in req.agents]).reshape(-1, 1, 2)
    size = np.broadcast_to(size, (*states.shape[:2], 2))
    return np.concatenate([states[..., :2], size, states[..., 2:3]], axis=-1)


def model_futures(packed: PackedFeatures, scene: SceneArrays, states: np.ndarray, valid: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The packed agents' futures in the scene frame, as the policy consumes them: (T, N, 7) [x, y, cos h,
    sin h, speed, length, width] and mask (T, N), the row order of ``packed.agent_ids`` (padding: zeros)."""
    horizon = states.shape[1]
    n = len(packed.agent_ids)
    out = np.zeros((horizon, n, 7), np.float32)
    mask = np.zeros((horizon, n), bool)
    row_of = {int(i): r for r, i in enumerate(scene.others_ids.tolist())}
    frame = packed.frame
    for slot, aid in enumerate(packed.agent_ids.tolist()):
        if aid < 0:
            continue
        r = row_of[aid]
        xy = to_frame(states[r, :, :2], frame)
        dh = states[r, :, 2] - frame[2]
        out[:, slot] = np.stack([xy[:, 0], xy[:, 1], np.cos(dh), np.sin(dh), states[r, :, 3],
                                 np.full(horizon, scene.others_hist[r, -1, 4]),
                                 np.full(horizon, scene.others_hist[r, -1, 5])], axis=-1)
        mask[:, slot] = valid[r]
    out[~mask] = 0.0
    return out, mask


def light_one_hot(packed: PackedFeatures, scene: SceneArrays, horizon: int) -> np.ndarray:
    """(T, L, 4) one-hot states of the packed lights, held at their current state over the horizon (a
    client sends only the current state); padding rows are 'unknown', as in training."""
    state_of = {int(i): int(s) for i, s in zip(scene.light_ids, scene.light_states, strict=True)}
    codes = np.array([state_of.get(int(i), LIGHT_UNKNOWN) if i >= 0 else LIGHT_UNKNOWN
                      for i in packed.light_ids], dtype=np.int64)
    one_hot = np.eye(LIGHT_STATES, dtype=np.float32)[codes]
    return np.broadcast_to(one_hot, (horizon, *one_hot.shape)).copy()
