"""gen-data and eval end to end: splits by run, determinism, resume after a kill, corruption named."""

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from core.data import DatasetError, DatasetReader, verify
from core.data.generate import generate
from core.data.test_sets import interactive_agents, select

from .conftest import tiny_gen_config

TINY = tiny_gen_config()


def test_generate_splits_by_run_and_is_deterministic(tmp_path):
    m1 = generate(TINY, tmp_path / "a", workers=1)
    m2 = generate(TINY, tmp_path / "b", workers=1)
    assert m1["num_segments"] > 0 and m1["num_segments"] == m2["num_segments"]
    assert m1["dataset_id"] == m2["dataset_id"]
    a, b = DatasetReader(tmp_path / "a"), DatasetReader(tmp_path / "b")
    for i in (0, len(a) - 1):
        assert a[i].segment_id == b[i].segment_id
        assert np.array_equal(a[i].agents.x, b[i].agents.x)
    # one split per run, 10 % test / 10 % val (at least one each from 3 runs up)
    split_of_run: dict[str, set] = {}
    for i, split in enumerate(a.splits()):
        split_of_run.setdefault(a[i].run_id, set()).add(str(split))
    assert all(len(s) == 1 for s in split_of_run.values())
    assert sorted(next(iter(s)) for s in split_of_run.values()) == ["test", "train", "train", "val"]
    verify(tmp_path / "a", deep=True)


def test_interrupted_generation_resumes_without_duplicates(tmp_path):
    calls = {"n": 0}

    def die_after_two(done, total, segments):
        calls["n"] += 1
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        generate(TINY, tmp_path, workers=1, progress=die_after_two)
    assert not (tmp_path / "manifest.json").exists()
    manifest = generate(TINY, tmp_path, workers=1)
    reference = generate(TINY, tmp_path / "ref", workers=1)
    assert manifest["num_segments"] == reference["num_segments"]
    ids = [DatasetReader(tmp_path)[i].segment_id for i in range(manifest["num_segments"])]
    assert len(ids) == len(set(ids))


def test_corrupt_shard_is_detected_and_named(tmp_path):
    generate(TINY, tmp_path, workers=1)
    shard = sorted((tmp_path / "shards").iterdir())[1]
    raw = bytearray(shard.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    shard.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match=shard.stem):
        verify(tmp_path, deep=True)
    assert generate(TINY, tmp_path, workers=1)["num_segments"] > 0      # a rerun moves it aside and redoes it
    assert len(list((tmp_path / "corrupt").iterdir())) == 1
    verify(tmp_path, deep=True)


def test_test_sets_follow_their_definitions(tmp_path):
    cfg = dataclasses.replace(TINY, runs_per_town={"synthetic_grid": 10})
    generate(cfg, tmp_path, workers=1)
    reader = DatasetReader(tmp_path)
    test_idx = set(reader.split_indices("test").tolist())
    unbiased = select(reader, "unbiased")
    assert unbiased and {c.index for c in unbiased} == test_idx
    for c in select(reader, "route_generalization"):
        assert reader[c.index].alternative_routes
    for c in select(reader, "interactive"):
        seg = reader[c.index]
        assert len(c.interactive_agents) == 8 and seg.ego_index not in c.interactive_agents
        assert all(seg.fully_observed[list(c.interactive_agents)])
        assert c.interactive_agents == interactive_agents(seg)
    assert len(select(reader, "unbiased", limit=2)) == 2


@pytest.mark.maps
@pytest.mark.slow
def test_cli_gen_data_small_with_ray_then_eval_playback(tmp_path):
    out = tmp_path / "small"
    run = subprocess.run([sys.executable, "-m", "cli.main", "gen-data", "--config", "small", "--out", str(out),
                          "--workers", "2"], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    manifest = json.loads((out / "manifest.json").read_text())
    counts = manifest["counts"]
    assert counts["split_map"]["unseen_town"] == {"carla_Town10HD": counts["split"]["unseen_town"]}
    assert "carla_Town10HD" not in counts["split_map"]["train"] and "carla_Town10HD" not in counts["split_map"]["val"]
    report_base = tmp_path / "reports" / "playback_unbiased"
    run = subprocess.run([sys.executable, "-m", "cli.main", "eval", "--policy", "playback", "--data", str(out),
                          "--test-set", "unbiased", "--out", str(report_base)], capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    report = json.loads(report_base.with_suffix(".json").read_text())
    assert report["policy"] == "playback" and report["test_set"] == "unbiased" and report["route"] == "logged"
    assert report["n_segments"] == counts["split"]["test"]
    for k in ("success", "route_failure", "collision", "offroad", "progress_ratio"):
        assert set(report["metrics"][k]) >= {"mean", "ci95"}
    assert report["metrics"]["success"]["mean"] >= 90.0
    bad = subprocess.run([sys.executable, "-m", "cli.main", "eval", "--policy", "nonsense", "--data", str(out),
                          "--test-set", "unbiased"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "unknown policy" in bad.stderr


def test_eval_in_parallel_pools_the_same_numbers(tmp_path):
    from core.evaluation import evaluate

    cfg = dataclasses.replace(TINY, runs_per_town={"synthetic_grid": 10})
    generate(cfg, tmp_path, workers=1)
    reader = DatasetReader(tmp_path)
    one = evaluate(reader, "playback", "unbiased", workers=1)
    two = evaluate(reader, "playback", "unbiased", workers=2)
    assert one["metrics"] == two["metrics"] and one["n_segments"] == two["n_segments"] > 0


def test_reader_keeps_only_a_few_shards_open(tmp_path, monkeypatch):
    import core.data.reader as reader_module

    monkeypatch.setattr(reader_module, "MAX_OPEN_SHARDS", 2)
    generate(TINY, tmp_path, workers=1)
    reader = DatasetReader(tmp_path)
    assert len(reader.shards) == 4 and len(reader._files) == 0
    ids = [reader[i].segment_id for i in range(len(reader))]          # touches every shard
    assert len(set(ids)) == len(reader) and len(reader._files) <= 2
    assert len(reader.splits()) == len(reader)


def test_generate_train_and_eval_on_a_memory_filesystem(tmp_path):
    """An fsspec ``memory://`` root end to end: generate, resume, verify, the training batches, an evaluation."""
    import fsspec
    import torch

    from core.evaluation import evaluate
    from training.data import SegmentExamples, StepBatches

    fs = fsspec.filesystem("memory")
    if fs.exists("/datagen"):
        fs.rm("/datagen", recursive=True)
    cfg = dataclasses.replace(TINY, runs_per_town={"synthetic_grid": 10})
    manifest = generate(cfg, "memory://datagen/ds", workers=1)
    local = generate(cfg, tmp_path / "local", workers=1)
    assert manifest["dataset_id"] == local["dataset_id"] and manifest["shards"] == local["shards"]  # same bytes
    assert generate(cfg, "memory://datagen/ds", workers=1)["shards"] == manifest["shards"]          # resumed
    verify("memory://datagen/ds", deep=True)
    reader = DatasetReader("memory://datagen/ds")
    pool = reader.split_indices("train")
    batch = StepBatches(SegmentExamples("memory://datagen/ds", horizon=10), pool, 4, seed=0, steps=2)[1]
    want = StepBatches(SegmentExamples(tmp_path / "local", horizon=10), pool, 4, seed=0, steps=2)[1]
    assert batch.segment_ids == want.segment_ids and torch.equal(batch.expert.pose, want.expert.pose)
    assert torch.equal(batch.expert_actions, want.expert_actions)
    report = evaluate(reader, "playback", "unbiased", workers=1)
    assert report["n_segments"] == len(reader.split_indices("test")) > 0
    assert report["dataset"] == {"root": "memory://datagen/ds", "dataset_id": manifest["dataset_id"]}
    fs.rm("/datagen", recursive=True)
