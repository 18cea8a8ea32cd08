"""Cross-request micro-batching: the batched rollout graph (``export.batched_export``) and
``PolicyRuntime.rollout_batch`` against the one-scene rollout, scene by scene."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from core.data.episodes import EpisodeConfig, run_episode
from core.features import FeatureConfig
from core.maps import load_map
from export.references import runtime_inputs
from training.batch import segment_example
from training.model import Policy

pytestmark = pytest.mark.usefixtures("torch_single_thread")
TOL_M = 1e-5                      # the issue's: batched poses equal the unbatched ones to 1e-5 m
HORIZON, SAMPLES = 30, 4


def prior_policy() -> Policy:
    """The shipped model's parameterisation at a tiny size: residual actions on the lane prior, route-frame
    and lead features, the IDM prior with its sign, curve and yield parts and the light rule (every
    request-static value is batched)."""
    from tests.test_export import TINY_POLICY
    from tests.test_lane_prior import prior_config

    cfg = prior_config(TINY_POLICY)
    cfg = dataclasses.replace(cfg, idm_prior=True, sign_prior=True, curve_prior=True, yield_prior=True,
                              light_dilemma=True, lane_prior_rate=1.5,
                              encoder=dataclasses.replace(cfg.encoder, lead_features=True))
    torch.manual_seed(5)
    policy = Policy(cfg).eval()
    with torch.no_grad():
        policy.head.weight.mul_(5.0)
        policy.encoder.ego.dense1.weight[:, -6:].mul_(20.0)        # make the lead columns matter
    return policy


@pytest.fixture(scope="module")
def scenes() -> list[dict]:
    """Four AVs of synthetic-grid episodes (cars ahead, red lights; seed 3 as tests/test_lead.py)."""
    grid = load_map("synthetic_grid")
    segs = run_episode("synthetic_grid", 3, EpisodeConfig(num_agents=12, num_steps=160, egos_per_window=2))
    segs += run_episode("synthetic_grid", 1, EpisodeConfig(num_agents=12, num_steps=160, egos_per_window=2))
    return [runtime_inputs(segment_example(s, grid, HORIZON, FeatureConfig(max_signs=8))) for s in segs[:4]]


def feeds_of(inputs: dict, noise: tuple[np.ndarray, np.ndarray]) -> dict[str, np.ndarray]:
    p = inputs["packed"]
    out = {k: np.asarray(getattr(p, k)) for k in ("ego", "ego_mask", "agents", "agents_mask", "roadgraph",
                                                  "roadgraph_mask", "lights", "lights_mask", "route", "route_mask")}
    out.update({k: inputs[k] for k in ("agents_future", "agents_future_mask", "light_states")})
    out.update(signs=p.signs, signs_mask=p.signs_mask, gumbel=noise[0], normal=noise[1])
    return {k: (v.astype(np.float32) if v.dtype.kind == "f" else v) for k, v in out.items()}


def test_batched_graph_equals_the_one_scene_graph_per_scene(scenes):
    """B = 4 real scenes of 4 samples each in one call of the batched graph: every scene's poses, actions and
    log-probs equal the one-scene graph's on that scene alone (the same noise), and the scenes differ."""
    import onnxruntime as ort

    from export.onnx_export import export_graphs

    policy = prior_policy()
    graphs = export_graphs(policy, FeatureConfig(max_signs=8), batched=True)
    one = ort.InferenceSession(graphs.model.SerializeToString(), providers=["CPUExecutionProvider"])
    assert graphs.batched is not None
    batched = ort.InferenceSession(graphs.batched.SerializeToString(), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    noises = [(rng.gumbel(size=(SAMPLES, HORIZON, 8)), rng.standard_normal((SAMPLES, HORIZON, 3))) for _ in scenes]
    per_scene = [feeds_of(s, n) for s, n in zip(scenes, noises, strict=True)]
    names = ["poses", "actions", "log_probs"]
    alone = [one.run(names, f) for f in per_scene]
    together = batched.run(names, {k: np.stack([f[k] for f in per_scene]) for k in per_scene[0]})
    assert together[0].shape == (len(scenes), SAMPLES, HORIZON + 1, 3)
    for b, ref in enumerate(alone):
        np.testing.assert_allclose(together[0][b], ref[0], atol=TOL_M, rtol=0)
        np.testing.assert_allclose(together[1][b], ref[1], atol=1e-6, rtol=0)
        np.testing.assert_allclose(together[2][b], ref[2], atol=1e-4, rtol=1e-5)
    assert np.abs(alone[0][0] - alone[1][0]).max() > 1.0            # the scenes are different scenes
    # a batch in another order is the same per scene (no scene reads another's rows)
    order = [2, 0, 3, 1]
    shuffled = batched.run(names, {k: np.stack([per_scene[i][k] for i in order]) for k in per_scene[0]})
    for j, i in enumerate(order):
        np.testing.assert_allclose(shuffled[0][j], together[0][i], atol=TOL_M, rtol=0)


# ---------------------------------------------------------------------------------------------- the runtime


def test_runtime_rollout_batch_equals_rollout_per_request(tmp_path, scenes):
    """``PolicyRuntime.rollout_batch`` on a model directory of ``planner export`` (model.onnx + the batched
    graph in the manifest): each request's result is its ``rollout`` alone, with and without the scene
    groups run side by side; a batch of mixed samples is refused."""
    import json

    from export.package import export_run
    from export.runtime import PolicyRuntime, RolloutRequest

    run = tmp_path / "prior_run"
    run.mkdir()
    policy = prior_policy()
    info = {"config": {"variant": "bc_route", "data": "tiny"}, "dataset_id": "tiny0000", "git_commit": None,
            "command": "test", "model": {"policy": dataclasses.asdict(policy.cfg)},
            "features": dataclasses.asdict(FeatureConfig(max_signs=8))}
    (run / "config.json").write_text(json.dumps(info))
    torch.save({"policy": policy.state_dict(), "step": 1}, run / "checkpoint.pt")
    export_run(run, tmp_path / "model", command="test")
    for splits in (1, 2):
        rt = PolicyRuntime(tmp_path / "model", threads=1, splits=splits)
        assert rt.batched_session is not None
        reqs = [RolloutRequest(s["packed"], s["agents_future"], s["agents_future_mask"], s["light_states"], SAMPLES,
                               HORIZON, seed=seed) for seed, s in enumerate(scenes)]
        together = rt.rollout_batch(reqs)
        for r, got in zip(reqs, together, strict=True):
            alone = rt.rollout(r.packed, r.agents_future, r.agents_future_mask, r.light_states, SAMPLES, HORIZON,
                               seed=r.seed)
            np.testing.assert_allclose(got.poses, alone.poses, atol=TOL_M, rtol=0)
            np.testing.assert_allclose(got.log_probs, alone.log_probs, atol=1e-4, rtol=1e-5)
    with pytest.raises(ValueError, match="one"):
        rt.rollout_batch([reqs[0], dataclasses.replace(reqs[1], num_samples=SAMPLES + 1)])


# ---------------------------------------------------------------------------------------------- the batcher


class FakeRuntime:
    """Records the batch sizes it was called with; a request's poses are filled with its seed; seed 13 fails."""

    def __init__(self):
        self.calls: list[list[int]] = []

    def rollout_batch(self, requests):
        from export.runtime import RolloutResult

        self.calls.append([r.seed for r in requests])
        if any(r.seed == 13 for r in requests):
            raise ValueError("seed 13 is bad")
        return [RolloutResult(np.full((r.num_samples, r.horizon + 1, 3), float(r.seed)),
                              np.zeros((r.num_samples, r.horizon, 3)), np.zeros((r.num_samples, r.horizon)),
                              {"rollout": 1.0}) for r in requests]


def fake_request(seed: int, samples: int = 2):
    from export.runtime import RolloutRequest

    return RolloutRequest(None, np.zeros((3, 1, 7)), np.zeros((3, 1), bool), np.zeros((3, 1, 4)), samples, 3,
                          seed=seed)


def run_async(coro):
    import asyncio

    return asyncio.run(coro)


def test_concurrent_rollouts_share_one_call_and_get_their_own_results():
    from service.batching import Batcher
    from service.core.metrics import Metrics

    async def main():
        metrics = Metrics()
        batcher = Batcher(window_s=30.0, max_batch=5, metrics=metrics)   # full at 5: never waits the window
        await batcher.start()
        rt = FakeRuntime()
        results = await asyncio.gather(*(batcher.submit(rt, fake_request(s)) for s in range(5)))
        await batcher.stop()
        return rt, results, metrics

    import asyncio

    rt, results, metrics = run_async(main())
    assert rt.calls == [[0, 1, 2, 3, 4]]
    assert [float(r.poses[0, 0, 0]) for r in results] == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert all("batch_wait" in r.timing_ms for r in results)
    assert metrics.registry.get_sample_value("planner_batch_size_count") == 1
    assert metrics.registry.get_sample_value("planner_batch_size_sum") == 5
    assert metrics.registry.get_sample_value("planner_batch_queue_wait_seconds_count") == 5


def test_batches_are_capped_and_never_mix_samples_or_horizons():
    import asyncio

    from service.batching import Batcher

    async def main():
        batcher = Batcher(window_s=0.0, max_batch=3)
        await batcher.start()
        rt = FakeRuntime()
        reqs = [fake_request(s, samples=2 if s % 2 else 4) for s in range(10)]
        results = await asyncio.gather(*(batcher.submit(rt, r) for r in reqs))
        await batcher.stop()
        return rt, reqs, results

    rt, reqs, results = run_async(main())
    assert sorted(s for call in rt.calls for s in call) == list(range(10))
    assert max(len(c) for c in rt.calls) <= 3
    for call in rt.calls:
        assert len({reqs[s].num_samples for s in call}) == 1
    assert [r.poses.shape[0] for r in results] == [r.num_samples for r in reqs]


def test_a_failing_request_fails_alone_and_a_stopped_batcher_refuses():
    import asyncio

    from service.batching import Batcher, BatcherStopped

    async def main():
        batcher = Batcher(window_s=30.0, max_batch=3)
        await batcher.start()
        rt = FakeRuntime()
        results = await asyncio.gather(*(batcher.submit(rt, fake_request(s)) for s in (12, 13, 14)),
                                       return_exceptions=True)
        await batcher.stop()
        with pytest.raises(BatcherStopped):
            await batcher.submit(rt, fake_request(1))
        return rt, results

    rt, results = run_async(main())
    assert rt.calls[0] == [12, 13, 14] and sorted(map(tuple, rt.calls[1:])) == [(12,), (13,), (14,)]
    assert isinstance(results[1], ValueError)
    assert [float(results[i].poses[0, 0, 0]) for i in (0, 2)] == [12.0, 14.0]


def test_plan_threads_block_on_the_batcher_running_on_another_loop():
    """The service's way in: plan worker threads call ``Batcher.rollout`` (blocking) while the batcher runs on
    the event loop's thread."""
    import asyncio
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from service.batching import Batcher

    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    batcher = Batcher(window_s=30.0, max_batch=4)
    asyncio.run_coroutine_threadsafe(batcher.start(), loop).result()
    rt = FakeRuntime()
    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(lambda s: batcher.rollout(rt, fake_request(s)), range(4)))
    asyncio.run_coroutine_threadsafe(batcher.stop(), loop).result()
    loop.call_soon_threadsafe(loop.stop)
    thread.join()
    assert sorted(rt.calls[0]) == [0, 1, 2, 3] and len(rt.calls) == 1
    assert [float(r.poses[0, 0, 0]) for r in results] == [0.0, 1.0, 2.0, 3.0]
