"""The challenge classifier: labels from known collisions and close calls on hand-built segments of the synthetic
grid, the +-3 s window against a brute-force reference, ROC-AUC / PR-AUC against scipy and brute-force pair
counts, the subsets' partition, the t0-only features, and a deterministic MLP for a seed."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.stats

from core.challenge.features import FEATURE_NAMES, segment_features
from core.challenge.labels import WINDOW_STEPS, dilate, segment_labels
from core.challenge.scoring import average_precision, reliability_table, roc_auc, undo_upsampling
from core.challenge.subsets import SUBSETS, cut_points, subset_masks
from core.maps import load_map
from core.scene import CURRENT_STEP, SEGMENT_STEPS
from tests.test_metrics import CAR_L, CAR_W, av_on_lane, make_segment, oncoming

EVAL = SEGMENT_STEPS - CURRENT_STEP


@pytest.fixture(scope="module")
def road_map():
    return load_map("synthetic_grid")


# ---------------------------------------------------------------------------------------------- labels
@pytest.mark.parametrize("k", [CURRENT_STEP, 70, SEGMENT_STEPS - 1])
def test_a_collision_at_step_k_makes_exactly_the_steps_within_3_s_positive(road_map, k):
    av = av_on_lane(road_map)
    only_k = np.arange(SEGMENT_STEPS) == k
    intruder = (av[0] + 3.0, av[1] + 1.0, np.full(SEGMENT_STEPS, 0.5), only_k)   # overlaps the AV at k only
    lab = segment_labels(make_segment(road_map, [av, oncoming(road_map), intruder]))
    e = k - CURRENT_STEP
    assert np.flatnonzero(lab.collision).tolist() == [e]
    assert np.flatnonzero(lab.close_call).tolist() == [e]
    t = np.arange(EVAL)
    assert lab.positive.tolist() == (np.abs(t - e) <= 45).tolist()
    assert WINDOW_STEPS == 45 and lab.label
    assert lab.positive_fraction == pytest.approx((np.abs(t - e) <= 45).mean())


def test_a_close_call_is_a_gap_under_half_a_metre_and_a_wider_gap_is_nothing(road_map):
    av = av_on_lane(road_map)
    k = 100
    only_k = np.arange(SEGMENT_STEPS) == k
    # side by side in the next lane (the AV's heading is 0): centre 2.0 m + gap to the right

    def beside(gap):
        return av[0], av[1] - CAR_W - gap, av[2], only_k
    close = segment_labels(make_segment(road_map, [av, beside(0.3)]))
    assert not close.collision.any() and np.flatnonzero(close.close_call).tolist() == [k - CURRENT_STEP]
    assert close.positive.sum() == 2 * 45 + 1
    for gap in (0.7, 1.5):
        far = segment_labels(make_segment(road_map, [av, beside(gap)]))
        assert not far.close_call.any() and not far.positive.any() and not far.label
    # nose to tail 0.4 m behind a car ahead at every step: every step is a close call, none a collision
    ahead = (av[0] + CAR_L + 0.4, av[1], av[2])
    tail = segment_labels(make_segment(road_map, [av, ahead]))
    assert tail.close_call.all() and not tail.collision.any() and tail.positive.all()


def test_the_logged_oncoming_pass_is_no_event(road_map):
    lab = segment_labels(make_segment(road_map, [av_on_lane(road_map), oncoming(road_map)]))
    assert not lab.collision.any() and not lab.close_call.any() and not lab.label


def test_dilate_equals_a_brute_force_window():
    rng = np.random.default_rng(3)
    for _ in range(200):
        n = int(rng.integers(1, 160))
        events = rng.random(n) < rng.choice([0.0, 0.01, 0.05, 0.3])
        w = int(rng.integers(0, 60))
        ref = np.array([events[max(0, t - w):t + w + 1].any() for t in range(n)])
        assert dilate(events, w).tolist() == ref.tolist()


# ---------------------------------------------------------------------------------------------- scoring
def test_roc_auc_equals_the_pair_count_and_scipy():
    rng = np.random.default_rng(0)
    for _ in range(30):
        n = int(rng.integers(5, 300))
        y = rng.random(n) < 0.2
        if y.all() or not y.any():
            continue
        s = np.round(rng.normal(size=n) + y * rng.random(), 1)          # rounded: ties happen
        pos, neg = s[y], s[~y]
        pairs = ((pos[:, None] > neg[None]) + 0.5 * (pos[:, None] == neg[None])).mean()
        assert roc_auc(s, y) == pytest.approx(pairs, abs=1e-12)
        u = scipy.stats.mannwhitneyu(pos, neg, alternative="two-sided").statistic
        assert roc_auc(s, y) == pytest.approx(u / (len(pos) * len(neg)), abs=1e-12)
    assert np.isnan(roc_auc([0.1, 0.2], [False, False]))


def test_average_precision_equals_its_definition():
    assert average_precision([0.9, 0.8, 0.7, 0.6], [1, 0, 1, 0]) == pytest.approx((1 + 2 / 3) / 2)
    rng = np.random.default_rng(1)
    for _ in range(30):
        n = int(rng.integers(5, 200))
        y = rng.random(n) < 0.3
        if not y.any():
            continue
        s = rng.normal(size=n) + y                                        # no ties
        ref = np.mean([(s[y] >= v).sum() / (s >= v).sum() for v in s[y]])
        assert average_precision(s, y) == pytest.approx(ref, abs=1e-12)
    perfect = np.r_[np.ones(5), np.zeros(20)].astype(bool)
    assert average_precision(np.linspace(1, 0, 25), perfect) == pytest.approx(1.0)


def test_reliability_bins_and_the_upsampling_correction():
    rng = np.random.default_rng(2)
    p = rng.random(5000)
    y = rng.random(5000) < p                                             # calibrated by construction
    rows = reliability_table(p, y, bins=10)
    assert sum(r["n"] for r in rows) == 5000 and len(rows) == 10
    assert all(abs(r["positive_rate"] - r["mean_score"]) < 3 * r["ci95"] + 0.02 for r in rows)
    # odds divided by the factor: 0.5 with factor 9 -> 0.1
    assert undo_upsampling(0.5, 9.0) == pytest.approx(0.1)
    assert np.all(np.diff(undo_upsampling(np.linspace(0.01, 0.99, 50), 4.0)) > 0)      # rank-preserving


# ---------------------------------------------------------------------------------------------- subsets
def test_subsets_partition_as_stated():
    rng = np.random.default_rng(4)
    ref = rng.random(10_000)
    cuts = cut_points(ref)
    m = subset_masks(ref, cuts)
    assert list(m) == list(SUBSETS) and m["All"].all()
    assert not (m["Low"] & m["Medium"]).any() and not (m["Low"] & m["High"]).any()
    assert not (m["Medium"] & m["High"]).any()
    assert [round(m[k].mean(), 2) for k in ("Low", "Medium", "High")] == [0.10, 0.09, 0.03]
    # the same cuts applied to another set: the fractions follow that set's scores
    other = rng.random(5000) ** 2                                        # easier on average
    mo = subset_masks(other, cuts)
    assert mo["Low"].mean() > 0.2 and mo["High"].mean() < 0.03
    assert (other[mo["High"]] > other[mo["Medium"]].max(initial=-1) - 1e-12).all()
    with pytest.raises(ValueError):
        subset_masks(ref, {"low": 0.5, "medium": 0.4, "high": 0.9})


# ---------------------------------------------------------------------------------------------- features
def test_features_see_t0_only(road_map):
    av = av_on_lane(road_map)
    ahead = (av[0] + 12.0, av[1], av[2])
    seg = make_segment(road_map, [av, oncoming(road_map), ahead])
    f = segment_features(seg)
    assert f.shape == (len(FEATURE_NAMES),) and np.all(np.isfinite(f))
    names = dict(zip(FEATURE_NAMES, f.tolist(), strict=True))
    assert names["lead_gap_m"] == pytest.approx(12.0 - CAR_L, abs=1e-4)
    # change everything after t0: the same vector; move the car ahead at t0: a different one
    t = seg.agents
    later = np.arange(SEGMENT_STEPS) > CURRENT_STEP
    moved = dataclasses.replace(t, x=np.where(later, t.x + 7.0, t.x), y=np.where(later, t.y - 3.0, t.y))
    assert np.array_equal(segment_features(dataclasses.replace(seg, agents=moved)), f)
    x = t.x.copy()
    x[2, CURRENT_STEP] += 5.0
    assert not np.array_equal(segment_features(dataclasses.replace(seg, agents=dataclasses.replace(t, x=x))), f)


# ---------------------------------------------------------------------------------------------- pipeline
@pytest.fixture(scope="module")
def tiny_reader(tmp_path_factory):
    from core.data.generate import generate
    from core.data.reader import DatasetReader
    from tests.conftest import tiny_gen_config

    root = tmp_path_factory.mktemp("challenge")
    generate(tiny_gen_config(), root, workers=1)
    return DatasetReader(root)


def test_eval_reports_keep_per_segment_results_in_the_cases_order(tiny_reader):
    from core.data.test_sets import select
    from core.evaluation import evaluate

    one = evaluate(tiny_reader, "constant_velocity", "validation", limit=12)
    two = evaluate(tiny_reader, "constant_velocity", "validation", limit=12, workers=2)
    seg = one["per_segment"]
    assert seg["index"] == [c.index for c in select(tiny_reader, "validation", limit=12)]
    assert two["per_segment"] == seg and one["cases_sha256"] == two["cases_sha256"]
    assert 0 < sum(seg["success"]) < len(seg["success"])          # some fail: the order is tested
    assert one["metrics"]["success"]["mean"] == pytest.approx(100 * np.mean(seg["success"]), abs=1e-3)
    # stall and AV-at-fault collisions are kept too (a served drive's census reads them per segment)
    for name in ("stall", "at_fault_collision", "collision"):
        assert one["metrics"][name]["mean"] == pytest.approx(100 * np.mean(seg[name]), abs=1e-3), name


def test_labelling_a_rollout_set_and_a_deterministic_classifier(tiny_reader, torch_single_thread):
    from core.challenge.labelset import label_dataset
    from core.evaluation import constant_velocity
    from training.challenge import HIDDEN, Args, ChallengeMLP, split_runs, train_classifier

    arrays = label_dataset(tiny_reader, lambda segs, routes: [constant_velocity(s, r) for s, r in
                                                              zip(segs, routes, strict=True)])
    n = len(tiny_reader)
    assert arrays["features"].shape == (n, len(FEATURE_NAMES)) and arrays["positive_steps"].shape == (n, EVAL)
    assert arrays["label"].tolist() == arrays["positive_steps"].any(axis=1).tolist()
    assert (arrays["collision"] <= arrays["close_call"]).all() and (arrays["close_call"] == arrays["label"]).all()
    held = split_runs(arrays["run_id"], 0.25, seed=0)
    assert not set(arrays["run_id"][held]) & set(arrays["run_id"][~held])
    assert ChallengeMLP(5).net[0].out_features == 1024 and HIDDEN == (1024, 1024, 512, 32)
    # a learnable problem on the real features: the label is "an agent within 25 m"; small layers for speed
    y = arrays["features"][:, FEATURE_NAMES.index("n_agents_25m")] > 0
    args = Args(seed=5, epochs=80, hidden=(32, 16), holdout_fraction=0.5)
    m1, r1 = train_classifier(arrays["features"], y, arrays["run_id"], args)
    m2, r2 = train_classifier(arrays["features"], y, arrays["run_id"], args)
    assert all(np.array_equal(a.numpy(), b.numpy()) for a, b in zip(m1.state_dict().values(),
                                                                      m2.state_dict().values(), strict=True))
    assert r1 == r2
    m3, _ = train_classifier(arrays["features"], y, arrays["run_id"], dataclasses.replace(args, seed=6))
    assert not np.array_equal(m3.net[0].weight.detach().numpy(), m1.net[0].weight.detach().numpy())
    assert r1["train"]["roc_auc"] > 0.85 and len(r1["train_loss"]) == 80      # it fits its training runs


def test_the_figure_splits_each_reports_segments_by_subset():
    from core.challenge.figure import panel_rows
    from core.errors import PlannerError

    rng = np.random.default_rng(7)
    index = list(range(100, 400))
    scores = {"test_set": "unbiased", "dataset_id": "d1", "index": index, "score": rng.random(300).tolist()}
    cuts = cut_points(scores["score"])
    drawn = index[:200]
    success = (rng.random(200) < 0.8).astype(int).tolist()
    report = {"policy": "p", "test_set": "unbiased", "route": "logged", "n_segments": 200, "cases_sha256": "x",
              "dataset": {"dataset_id": "d1"},
              "per_segment": {"index": drawn, "success": success, "collision": [1 - s for s in success]}}
    panel = panel_rows(scores, [report], cuts, "logged", "unbiased")
    s = np.array(scores["score"])[:200]
    masks = subset_masks(s, cuts)
    for name in SUBSETS:
        cell = panel["rows"][0]["subsets"][name]
        assert cell["n"] == masks[name].sum()
        assert cell["success"] == pytest.approx(100 * np.mean(np.array(success)[masks[name]]))
    assert panel["subset_sizes"]["All"] == 300 and panel["subset_sizes"]["High"] == 9
    with pytest.raises(PlannerError, match="dataset"):
        panel_rows(scores, [{**report, "dataset": {"dataset_id": "other"}}], cuts, "logged", "unbiased")
    with pytest.raises(PlannerError, match="per-segment"):
        panel_rows(scores, [{**report, "per_segment": None}], cuts, "logged", "unbiased")
