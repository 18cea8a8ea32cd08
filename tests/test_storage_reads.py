"""The fast read path: ``core.data.decode`` (Arrow buffers -> numpy) against pyarrow's own ``to_pylist``, on the
synthetic corpus (NaN, -0.0, empty lists, 3 alternatives) and on real segments (the format-1 fixture converted);
``DatasetReader.row_groups`` against the footers; ``training.data.GroupedSampler`` (each segment once per epoch, a
pure function of the step, each row group decoded once per epoch)."""

from __future__ import annotations

import tarfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import core.data.reader as reader_module
from core.data import store
from core.data.convert import convert
from core.data.decode import Block, from_table
from core.data.reader import DatasetReader
from core.scene import SEGMENT_STEPS, Segment

from .test_convert import FIXTURE
from .test_storage import assert_same_array, build, corpus, make_segment, pristine  # noqa: F401 (fixtures)

T = SEGMENT_STEPS
STATES = ("x", "y", "heading", "speed", "length", "width")


def reference(row: dict) -> dict:
    """A row of ``table.to_pylist()`` as the arrays a Segment holds (pyarrow's decoder, not this package's)."""
    def rows(name: str, dtype: type, width: int | None = None) -> np.ndarray:
        a = np.array(row[name], dtype)
        return a.reshape(-1, width) if width is not None else a.reshape(-1)

    return {**{f"agents.{n}": rows(n, np.float32, T) for n in STATES}, "agents.valid": rows("valid", np.bool_, T),
            "agent_ids": rows("agent_ids", np.int64), "agent_type": rows("agent_type", np.int8),
            "fully_observed": rows("fully_observed", np.bool_), "light_ids": rows("light_ids", np.int64),
            "light_states": rows("light_states", np.int8, T),
            "lane_ids": [np.array(r, np.int64).reshape(-1) for r in row["route_lane_ids"]],
            "polylines": [np.array(r, np.float32).reshape(-1, 2) for r in row["route_polylines"]]}


def assert_matches_pylist(segments: list[Segment], table: pa.Table) -> None:
    rows = table.to_pylist()
    assert len(segments) == len(rows)
    for seg, row in zip(segments, rows, strict=True):
        want = reference(row)
        for n in (*STATES, "valid"):
            assert_same_array(getattr(seg.agents, n), want[f"agents.{n}"], f"{row['segment_id']}: {n}")
        for n in ("agent_ids", "agent_type", "fully_observed", "light_ids", "light_states"):
            assert_same_array(getattr(seg, n), want[n], f"{row['segment_id']}: {n}")
        routes = (seg.logged_route, *seg.alternative_routes)
        assert len(routes) == len(want["lane_ids"]) == row["num_routes"]
        for r, lanes, poly in zip(routes, want["lane_ids"], want["polylines"], strict=True):
            assert_same_array(r.lane_ids, lanes, "lane_ids")
            assert_same_array(r.polyline, poly, "polyline")
        assert (seg.segment_id, seg.map_id, seg.run_id, seg.seed, seg.start_step, seg.ego_index) == (
            row["segment_id"], row["map_id"], row["run_id"], row["seed"], row["start_step"], row["ego_index"])
        assert seg.agents.num_agents == row["num_agents"] and len(seg.light_ids) == row["num_lights"]


def shapes_of(table: pa.Table) -> list[pa.Table]:
    """The table whole, sliced at odd offsets (Ray Data batches are slices), and in several chunks."""
    n = table.num_rows
    out = [table, table.slice(1, max(n - 2, 0)), table.slice(n // 2, 1)]
    if n >= 3:
        out.append(pa.concat_tables([table.slice(0, 1), table.slice(2, n - 2), table.slice(1, 1)]))
    return out


def test_decoder_equals_pyarrow_on_the_synthetic_corpus(pristine):   # noqa: F811
    reader = DatasetReader(pristine)
    for k in range(len(reader.shards)):
        for table in shapes_of(reader.shard_table(k)):
            assert_matches_pylist(from_table(table), table)


@pytest.fixture()
def real(tmp_path) -> Path:
    with tarfile.open(FIXTURE) as t:
        t.extractall(tmp_path, filter="data")
    convert(tmp_path / "format1_small", tmp_path / "new")
    return tmp_path / "new"


def test_decoder_equals_pyarrow_on_real_segments(real):
    reader = DatasetReader(real)
    tables = [reader.shard_table(k) for k in range(len(reader.shards))]
    whole = pa.concat_tables(tables)                                      # one table of several chunks
    assert whole.column("x").num_chunks == len(tables) > 1
    for table in (*tables, whole, whole.slice(1, 2)):
        assert_matches_pylist(from_table(table), table)
    assert_matches_pylist([reader[i] for i in range(len(reader))], whole)     # random access, row group by group
    large = whole.cast(pa.schema([f.with_type(pa.large_list(f.type.value_type)) if pa.types.is_list(f.type) else f
                                  for f in whole.schema]))               # another writer's list type
    assert_matches_pylist(from_table(large), whole)
    assert_matches_pylist(from_table(offset_children(tables[0])), tables[0])


def offset_children(table: pa.Table) -> pa.Table:
    """The same rows with every list column's child array starting at an offset (as another writer may build)."""
    cols = []
    for name in table.column_names:
        arr = table.column(name).combine_chunks()
        if pa.types.is_list(arr.type):
            child = arr.values
            shifted = pa.concat_arrays([child.slice(0, 1), child]).slice(1) if len(child) else child
            arr = pa.ListArray.from_arrays(arr.offsets, shifted)
            assert not len(child) or shifted.offset == 1
        cols.append(arr)
    return pa.table(cols, schema=table.schema)


@pytest.fixture()
def grouped(tmp_path, monkeypatch) -> Path:
    """3 shards of 7, 5 and 9 segments in row groups of 2 (so 4 + 3 + 5 = 12 row groups)."""
    monkeypatch.setattr(store, "ROW_GROUP_SEGMENTS", 2)
    rng = np.random.default_rng(5)
    units = {f"Town01/run{u}": [make_segment(rng, f"g{u}-{i}", map_id="Town01", run_id=f"Town01/run{u}",
                                             num_agents=3, num_lights=1) for i in range(n)]
             for u, n in enumerate((7, 5, 9))}
    build(tmp_path / "ds", units, dict.fromkeys(units, "train"))
    return tmp_path / "ds"


def test_row_groups_follow_the_footers(grouped):
    reader = DatasetReader(grouped)
    want, first = [], 0
    for url in reader.shard_urls():
        md = pq.ParquetFile(url).metadata
        for g in range(md.num_row_groups):
            want += [first + g] * md.row_group(g).num_rows
        first += md.num_row_groups
    assert reader.row_groups().tolist() == want and first == 12


def test_grouped_order_covers_the_pool_and_decodes_each_row_group_once(grouped, monkeypatch):
    from training.data import GroupedSampler, SegmentExamples, StepBatches, epoch_indices

    reader = DatasetReader(grouped)
    pool = np.arange(1, len(reader))                                      # a pool need not hold whole groups
    groups = reader.row_groups()[pool]
    sampler = GroupedSampler(pool, groups, window=3)
    n, batch = len(pool), 4
    stream = np.concatenate([sampler.indices(9, s, batch) for s in range(3 * n // batch + 1)])
    for e in range(3):
        epoch = stream[e * n:(e + 1) * n]
        assert sorted(epoch.tolist()) == pool.tolist()                    # every segment once per epoch
        rg = reader.row_groups()[epoch]
        order_of_groups = list(dict.fromkeys(rg.tolist()))              # by first appearance
        assert sorted(order_of_groups) == sorted(set(groups.tolist()))
        for w in range(0, len(order_of_groups), 3):                       # windows of 3 groups, one after another
            span = np.flatnonzero(np.isin(rg, order_of_groups[w:w + 3]))
            assert span.max() - span.min() + 1 == len(span)
    assert not np.array_equal(stream[:n], stream[n:2 * n])               # a fresh order each epoch
    assert np.array_equal(sampler.indices(9, 5, batch), stream[20:24])    # a pure function of the step
    assert np.array_equal(GroupedSampler(pool, groups, window=3).indices(9, 5, batch), stream[20:24])

    decoded = []
    monkeypatch.setattr(reader_module, "Block", lambda table: decoded.append(1) or Block(table))
    reader.cache_row_groups = sampler.cache_groups(batch)
    for i in stream[:n]:
        assert reader[int(i)].segment_id == reader.segment_ids()[int(i)]
    assert len(decoded) == len(set(groups.tolist()))                      # each row group decoded once an epoch

    examples = SegmentExamples(grouped, horizon=10)
    uniform = StepBatches(examples, pool, 4, seed=3, steps=5, order="uniform")
    assert np.array_equal(uniform.indices(2), epoch_indices(3, 2, 4, pool))
    default = StepBatches(examples, pool, 4, seed=3, steps=5, rank=1, world=2)
    assert np.array_equal(default.indices(2), GroupedSampler(pool, groups).indices(3, 2, 4)[2:4])
    assert examples.reader.cache_row_groups >= default.sampler.cache_groups(4)


class _StepIds:
    """Segment ids of a step's batch, read through the reader (in a DataLoader worker: its own files and cache)."""

    def __init__(self, batches):
        self.batches = batches

    def __len__(self) -> int:
        return self.batches.steps

    def __getitem__(self, step: int) -> list[str]:
        reader = self.batches.examples.reader
        return [reader[int(i)].segment_id for i in self.batches.indices(int(step))]


def test_grouped_order_is_the_same_in_a_worker(grouped):
    import torch

    from training.data import SegmentExamples, StepBatches

    batches = StepBatches(SegmentExamples(grouped, horizon=10), np.arange(21), 4, seed=1, steps=8)
    inline = [_StepIds(batches)[s] for s in range(8)]
    loader = torch.utils.data.DataLoader(_StepIds(batches), batch_size=None, num_workers=1)
    assert list(loader) == inline
    ids = DatasetReader(grouped).segment_ids()
    assert inline == [[str(ids[i]) for i in batches.indices(s)] for s in range(8)]
