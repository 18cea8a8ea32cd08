"""Training data: which segments a step trains on, and segment -> ``SceneExample`` -> ``SceneBatch``.

Batches are a pure function of (seed, step): every epoch walks a fresh seeded order of the train pool (every
segment once per epoch, no replacement within one), so

* a resumed run reads exactly the batches an uninterrupted one would, with no sampler state to save;
* a ``torch.utils.data.DataLoader`` may build batches ahead (workers, prefetch) without changing them;
* data-parallel ranks take contiguous slices of the same global batch (``StepBatches(rank=, world=)``);
* recovery perturbations (``training.augment``) are drawn from (seed, step, rank) the same way.

Two orders: ``epoch_indices`` (a uniform permutation) and ``GroupedSampler`` (``StepBatches``' default): the
Parquet store decodes a whole row group (8 segments) to read one segment (~2 ms CPU, ``bench/dataset.py``), so
a uniform order pays that for every segment; the grouped order permutes the row groups, takes them
``WINDOW_GROUPS`` at a time and permutes the segments within each window, so a reader that keeps a window's
groups decoded (``DatasetReader.cache_row_groups``) decodes each once per epoch. A batch of 32 then has ~7 of its
496 pairs from one row group (uniform over 40k segments: ~0.1), and 16 consecutive steps share a window's 512
segments.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch

from core.data.reader import DatasetReader
from core.features import FeatureConfig
from core.maps import load_map
from core.maps.types import RoadMap
from core.routing.lane_follow import without_goal
from training.augment import Dart, Perturbation, dart_example, perturb_example
from training.batch import SceneBatch, SceneExample, collate, segment_example


def epoch_indices(seed: int, step: int, batch_size: int, pool: np.ndarray) -> np.ndarray:
    """(batch_size,) global segment indices of training step ``step`` (0-based): samples
    ``step * batch_size ...`` of the stream "epoch e = permutation_e(pool)", permutation_e from (seed, e)."""
    n = len(pool)
    if n == 0:
        raise ValueError("empty training pool")
    k = step * batch_size + np.arange(batch_size)
    epochs, pos = k // n, k % n
    out = np.empty(batch_size, np.int64)
    for e in np.unique(epochs):
        perm = np.random.default_rng([seed, int(e)]).permutation(n)
        sel = epochs == e
        out[sel] = pool[perm[pos[sel]]]
    return out


WINDOW_GROUPS = 64        # row groups shuffled together (64 x 8 = 512 segments; decoded, ~0.5 MB each)


class GroupedSampler:
    """Row-group-aware epoch order of ``pool``: a pure function of (seed, epoch) like ``epoch_indices``.

    ``groups[i]`` is the row group of ``pool[i]`` (``DatasetReader.row_groups()[pool]``). Epoch e: the distinct
    groups in a permutation from (seed, e), cut into windows of ``window`` groups; the window's pool segments in
    a random order from the same stream; the epoch is the windows one after another."""

    def __init__(self, pool: np.ndarray, groups: np.ndarray, window: int = WINDOW_GROUPS):
        if len(pool) == 0:
            raise ValueError("empty training pool")
        if len(groups) != len(pool) or window < 1:
            raise ValueError(f"{len(groups)} groups for {len(pool)} pool segments, window {window}")
        self.pool, self.window = np.asarray(pool, np.int64), int(window)
        _, self._group_rank = np.unique(np.asarray(groups), return_inverse=True)
        self._num_groups = int(self._group_rank.max()) + 1
        self._epoch: tuple[int, int, np.ndarray] | None = None      # (seed, epoch, order): the last one built

    def epoch_order(self, seed: int, epoch: int) -> np.ndarray:
        """(len(pool),) the pool's segments in epoch ``epoch``'s order."""
        if self._epoch is not None and self._epoch[:2] == (seed, epoch):
            return self._epoch[2]
        rng = np.random.default_rng([seed, epoch, 0x6E0])
        slot = np.empty(self._num_groups, np.int64)
        slot[rng.permutation(self._num_groups)] = np.arange(self._num_groups)
        window_of = slot[self._group_rank] // self.window
        order = self.pool[np.lexsort((rng.random(len(self.pool)), window_of))]
        self._epoch = (seed, epoch, order)
        return order

    def indices(self, seed: int, step: int, batch_size: int) -> np.ndarray:
        """(batch_size,) global segment indices of step ``step``: samples ``step * batch_size ...`` of the stream
        "epoch e = epoch_order(seed, e)"."""
        n = len(self.pool)
        k = step * batch_size + np.arange(batch_size)
        epochs, pos = k // n, k % n
        out = np.empty(batch_size, np.int64)
        for e in np.unique(epochs):
            sel = epochs == e
            out[sel] = self.epoch_order(seed, int(e))[pos[sel]]
        return out

    def cache_groups(self, batch_size: int) -> int:
        """Row groups a reader should keep so that each is decoded once per epoch: a window's, plus a batch's
        worth for the window boundary."""
        return self.window + batch_size


class SegmentExamples:
    """Global segment index -> ``SceneExample`` for one dataset, horizon and feature packing.

    The reader opens lazily (and reopens its files after a fork), so DataLoader workers read their own files; maps
    are loaded once per process and id; up to ``cache_size`` examples stay in memory (LRU; one example of
    the default packing is ~60 kB, so 2048 cost ~120 MB per process)."""

    def __init__(self, root: str | Path, horizon: int, features: FeatureConfig | None = None,
                 cache_size: int = 2048, reader: DatasetReader | None = None, route_source: str = "goal"):
        self.root, self.horizon = os.fspath(root), horizon
        self.route_source = route_source      # lane_follow: packed along the lane-follow route, not the goal
        self.features = features or FeatureConfig()
        self.cache_size = cache_size
        self._reader: DatasetReader | None = reader      # an open reader to share (opening maps every shard)
        self._maps: dict[str, RoadMap] = {}
        self._cache: OrderedDict[int, SceneExample] = OrderedDict()

    @property
    def reader(self) -> DatasetReader:
        if self._reader is None:
            self._reader = DatasetReader(self.root)
        return self._reader

    def __getitem__(self, index: int) -> SceneExample:
        index = int(index)
        if index in self._cache:
            self._cache.move_to_end(index)
            return self._cache[index]
        segment = self.reader[index]
        if self.route_source == "lane_follow":
            segment = without_goal(segment)
        if segment.map_id not in self._maps:
            self._maps[segment.map_id] = load_map(segment.map_id)
        example = segment_example(segment, self._maps[segment.map_id], self.horizon, self.features)
        if self.cache_size > 0:
            self._cache[index] = example
            while len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
        return example

    def batch(self, indices: np.ndarray) -> SceneBatch:
        return collate([self[int(i)] for i in indices])


class StepBatches(torch.utils.data.Dataset):
    """Map-style dataset over training steps: item ``step`` is this rank's slice of that step's global batch
    (``batch_size`` is the global size; each of ``world`` ranks takes ``batch_size // world`` contiguous
    examples)."""

    def __init__(self, examples: SegmentExamples, pool: np.ndarray, batch_size: int, seed: int, steps: int,
                 rank: int = 0, world: int = 1, perturbation: Perturbation | None = None,
                 dart: Dart | None = None, order: str = "grouped"):
        if batch_size % world:
            raise ValueError(f"batch size {batch_size} is not divisible by the world size {world}")
        if order not in ("grouped", "uniform"):
            raise ValueError(f"order must be 'grouped' or 'uniform', got {order!r}")
        self.examples, self.pool, self.batch_size, self.seed, self.steps = examples, pool, batch_size, seed, steps
        self.order = order
        self.sampler: GroupedSampler | None = None
        if order == "grouped":
            reader = examples.reader
            self.sampler = GroupedSampler(pool, reader.row_groups()[pool])
            reader.cache_row_groups = max(reader.cache_row_groups, self.sampler.cache_groups(batch_size))
        self.rank, self.world = rank, world
        self.perturbation = perturbation
        self.dart = dart if dart is not None and dart.probability > 0 else None

    def __len__(self) -> int:
        return self.steps

    def indices(self, step: int) -> np.ndarray:
        per_rank = self.batch_size // self.world
        if self.sampler is not None:
            batch = self.sampler.indices(self.seed, step, self.batch_size)
        else:
            batch = epoch_indices(self.seed, step, self.batch_size, self.pool)
        return batch[self.rank * per_rank:(self.rank + 1) * per_rank]

    def __getitem__(self, step: int) -> SceneBatch:
        indices = self.indices(int(step))
        perturb = self.perturbation if self.perturbation is not None and self.perturbation.probability > 0 else None
        if perturb is None and self.dart is None:
            return self.examples.batch(indices)
        # a pure function of (seed, step, rank) like the indices, so resume and workers see the same batch
        rng = np.random.default_rng([self.seed, int(step), self.rank, 0x5EED])
        out = []
        for i in indices:
            example = self.examples[int(i)]
            changed = perturb_example(example, rng, perturb) if perturb is not None else example
            if self.dart is not None:                   # DART on the examples the perturbation left alone
                driven = dart_example(example, rng, self.dart)
                changed = driven if changed is example else changed
            out.append(changed)
        return collate(out)


def step_loader(batches: StepBatches, start: int, workers: int) -> torch.utils.data.DataLoader:
    """Batches for steps start .. batches.steps - 1 in order; ``workers`` > 0 builds them in worker
    processes ahead of the loop (the batches are the same either way)."""
    return torch.utils.data.DataLoader(batches, batch_size=None, sampler=range(start, batches.steps),
                                       num_workers=workers, prefetch_factor=2 if workers else None,
                                       persistent_workers=False)
