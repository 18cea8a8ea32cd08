"""Training batches from the Parquet store equal the old store's, field by field: the format-1 fixture read by the
format-1 reader (``core.data.legacy``, the old path: segment -> ``segment_example`` -> ``collate``) against the same
segments converted and read by ``StepBatches`` (grouped order, row groups decoded once; inline and in a DataLoader
worker). The comparison is on bytes (dtype, shape, NaN and -0.0 included), and is shown to fail on a one-ulp
change."""

from __future__ import annotations

import dataclasses
import tarfile
from pathlib import Path

import numpy as np
import pytest
import torch

from core.data.convert import convert
from core.data.legacy import LegacyDataset
from core.maps import load_map
from training.batch import SceneBatch, collate, segment_example
from training.data import SegmentExamples, StepBatches, step_loader

from .test_convert import FIXTURE

HORIZON = 10


def differences(got: object, want: object, where: str = "batch") -> list[str]:
    """Where ``got`` and ``want`` differ: tensors by dtype, shape and bytes; dataclasses field by field."""
    if isinstance(want, torch.Tensor):
        if not isinstance(got, torch.Tensor):
            return [f"{where}: {type(got).__name__}, not a tensor"]
        if got.dtype != want.dtype or got.shape != want.shape:
            return [f"{where}: {got.dtype} {tuple(got.shape)} != {want.dtype} {tuple(want.shape)}"]
        same = got.contiguous().numpy().tobytes() == want.contiguous().numpy().tobytes()
        return [] if same else [f"{where}: values differ"]
    if dataclasses.is_dataclass(want):
        if type(got) is not type(want):
            return [f"{where}: {type(got).__name__} != {type(want).__name__}"]
        return [d for f in dataclasses.fields(want)
                for d in differences(getattr(got, f.name), getattr(want, f.name), f"{where}.{f.name}")]
    return [] if got == want else [f"{where}: {got!r} != {want!r}"]


@pytest.fixture(scope="module")
def stores(tmp_path_factory) -> tuple[Path, Path]:
    tmp = tmp_path_factory.mktemp("stores")
    with tarfile.open(FIXTURE) as t:
        t.extractall(tmp, filter="data")
    convert(tmp / "format1_small", tmp / "new")
    return tmp / "format1_small", tmp / "new"


def old_batch(segments: list, indices: np.ndarray) -> SceneBatch:
    """The old store's path: its segments, packed and collated one by one."""
    maps = {seg.map_id: load_map(seg.map_id) for seg in segments}
    return collate([segment_example(segments[int(i)], maps[segments[int(i)].map_id], HORIZON) for i in indices])


def test_new_store_batches_equal_the_old_store_batches(stores):
    old_root, new_root = stores
    segments = list(LegacyDataset(old_root))
    pool = np.arange(len(segments))
    batches = StepBatches(SegmentExamples(new_root, HORIZON, cache_size=0), pool, batch_size=2, seed=4, steps=4)
    assert batches.sampler is not None                                    # the grouped order, StepBatches' default
    inline = [batches[s] for s in range(batches.steps)]
    for step, batch in enumerate(inline):
        want = old_batch(segments, batches.indices(step))
        assert batch.segment_ids == [segments[int(i)].segment_id for i in batches.indices(step)]
        assert differences(batch, want) == [], step
    in_worker = list(step_loader(batches, 0, workers=1))                  # prebuilt in a worker process
    assert len(in_worker) == len(inline)
    for got, want in zip(in_worker, inline, strict=True):
        assert differences(got, want) == []


def test_the_comparison_can_fail(stores):
    old_root, _ = stores
    segments = list(LegacyDataset(old_root))
    batch = old_batch(segments, np.array([0, 1]))
    changed = old_batch(segments, np.array([0, 1]))
    flat = changed.steps.agents.view(-1)
    k = int(torch.nonzero(flat)[0])
    flat[k] = torch.nextafter(flat[k], torch.tensor(float("inf"), dtype=flat.dtype))      # one ulp
    assert differences(changed, batch) == ["batch.steps.agents: values differ"]
    assert differences(old_batch(segments, np.array([1, 0])), batch) != []
