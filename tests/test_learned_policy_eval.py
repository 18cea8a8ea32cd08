"""A trained run as an evaluation policy beyond Table 1's setting: not told the goal (``--lane-follow`` /
``--policy-route``), and scored in worker processes (``evaluate(workers=)``)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from core.data.generate import generate
from core.errors import PlannerError
from training.train import TrainConfig, train

from .conftest import tiny_gen_config

pytestmark = pytest.mark.usefixtures("torch_single_thread")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("data") / "tiny"
    generate(tiny_gen_config(), root, workers=1)
    return root


def test_a_run_not_told_the_goal_follows_its_lane_whatever_the_goal(dataset, tmp_path):
    """--lane-follow (a variant without route, with the route-frame priors): trained, validated and evaluated on
    the lane-follow route, so its rollout is the same for any goal; told the goal (--policy-route goal) it is
    not; the service cannot serve it; a route variant cannot have it."""
    from core.data import DatasetReader
    from core.maps import load_map
    from core.routing.lane_follow import without_goal
    from export.manifest import ModelError
    from export.package import export_run
    from training.batch import segment_example
    from training.closed_loop import LearnedPolicy
    from training.data import SegmentExamples

    out = tmp_path / "bc_lane"
    cfg = TrainConfig("bc", str(dataset), str(out), steps=1, batch_size=2, horizon=4, eval_every=1, val_segments=2,
                      val_closed_loop=2, lane_follow=True, residual_actions=True, route_frame=True, lane_prior=0.1)
    train(cfg)
    reader = DatasetReader(dataset)
    seg = reader[int(reader.split_indices("test")[0])]
    # training packs the segment along its lane-follow route, not its goal
    index = int(reader.split_indices("test")[0])
    packed = SegmentExamples(dataset, 4, cfg.features(), route_source="lane_follow")[index].packed
    expected = segment_example(without_goal(seg), load_map(seg.map_id), 4, cfg.features()).packed
    np.testing.assert_array_equal(packed.route, expected.route)
    policy = LearnedPolicy(out, seed=0)
    assert policy.route_source == "lane_follow"
    wrong_goal = dataclasses.replace(seg.logged_route, polyline=seg.logged_route.polyline[::-1].copy())
    a = policy([seg], [seg.logged_route])[0]
    b = LearnedPolicy(out, seed=0)([seg], [wrong_goal])[0]
    np.testing.assert_array_equal(a.agents.x, b.agents.x)                    # not told the goal: the same drive
    told = LearnedPolicy(out, seed=0, route_source="goal")
    c = told([seg], [seg.logged_route])[0]
    assert not np.allclose(a.agents.x[seg.ego_index], c.agents.x[seg.ego_index])
    with pytest.raises(ModelError, match="not told the goal"):
        export_run(out, tmp_path / "model")
    with pytest.raises(PlannerError, match="without route"):
        TrainConfig("bc_route", "d", "o", lane_follow=True)


def test_a_trained_run_scores_the_same_in_worker_processes(dataset, tmp_path):
    """evaluate(workers=2) on a trained run: each worker a block of the batches, the noise stream advanced past
    the others' (LearnedPolicy.skip), so every segment's rollout and metrics are one process's, bit for bit."""
    from core.data import DatasetReader
    from core.evaluation import evaluate
    from training.closed_loop import LearnedPolicy

    out = tmp_path / "bc_route"
    train(TrainConfig("bc_route", str(dataset), str(out), steps=1, batch_size=2, horizon=4, eval_every=1,
                      val_segments=2))
    reader = DatasetReader(dataset)
    one = evaluate(reader, "r", "unbiased", batch_policy=LearnedPolicy(out, seed=3), batch_size=2)
    two = evaluate(reader, "r", "unbiased", batch_policy=LearnedPolicy(out, seed=3), batch_size=2, workers=2)
    assert one["n_segments"] >= 5 and two["workers"] == 2                     # at least three batches to split
    assert one["per_segment"] == two["per_segment"] and one["metrics"] == two["metrics"]
    other = evaluate(reader, "r", "unbiased", batch_policy=LearnedPolicy(out, seed=4), batch_size=2)
    assert other["per_segment"] != one["per_segment"]                         # the seed's noise shows in them
