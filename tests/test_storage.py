"""The Parquet segment store: exact round trips, split counts, fsspec, outside readers (corruption and resume:
tests/test_storage_faults.py). The segment builders and the corpus fixtures here are shared by other tests."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from core.data import store
from core.data.builder import ManifestBuilder
from core.data.reader import DatasetReader
from core.data.store import SPLITS, DatasetError, load_manifest, verify, write_shard
from core.scene import SEGMENT_STEPS, AgentTrajectories, RouteRef, Segment

T = SEGMENT_STEPS
CONFIG = {"maps": ["Town01", "Town03"], "runs_per_map": 3, "traffic": {"density": 0.5}}
VERSION = "test-version"


def make_route(rng: np.random.Generator, num_points: int | None = None, num_lanes: int | None = None) -> RouteRef:
    k = int(rng.integers(1, 12)) if num_lanes is None else num_lanes
    p = int(rng.integers(2, 400)) if num_points is None else num_points
    return RouteRef(lane_ids=rng.integers(-(2**40), 2**40, size=k, dtype=np.int64),
                    polyline=(rng.normal(size=(p, 2)) * 300).astype(np.float32))


def make_segment(rng: np.random.Generator, segment_id: str, *, map_id: str = "Town03", run_id: str = "run-0",
                 num_agents: int | None = None, num_lights: int | None = None, num_alternatives: int | None = None,
                 route_points: int | None = None, route_lanes: int | None = None, meta: dict | None = None) -> Segment:
    a = int(rng.integers(1, 30)) if num_agents is None else num_agents
    nl = int(rng.integers(0, 7)) if num_lights is None else num_lights
    n_alt = int(rng.integers(0, 4)) if num_alternatives is None else num_alternatives
    valid = rng.random((a, T)) > 0.3
    fully = rng.random(a) > 0.5
    valid[fully] = True
    ego = int(rng.integers(a))
    valid[ego] = True
    fully[ego] = True
    fully = fully & valid.all(axis=1)

    def state(scale: float) -> np.ndarray:
        v = (rng.normal(size=(a, T)) * scale).astype(np.float32)
        v[~valid] = np.where(rng.random(int((~valid).sum())) > 0.5, np.nan, -0.0)  # junk where invalid
        return v

    agents = AgentTrajectories(x=state(500), y=state(500), heading=state(3), speed=state(10),
                               length=state(5), width=state(2), valid=valid)
    seg = Segment(
        segment_id=segment_id, map_id=map_id, run_id=run_id, seed=int(rng.integers(0, 2**62)),
        start_step=int(rng.integers(0, 10_000)), agents=agents,
        agent_ids=rng.choice(10**12, size=a, replace=False).astype(np.int64),
        agent_type=rng.integers(0, 3, size=a).astype(np.int8), fully_observed=fully, ego_index=ego,
        light_ids=rng.integers(0, 10**6, size=nl).astype(np.int64),
        light_states=rng.integers(0, 4, size=(nl, T)).astype(np.int8),
        logged_route=make_route(rng, route_points, route_lanes),
        alternative_routes=tuple(make_route(rng, route_points, route_lanes) for _ in range(n_alt)),
        meta=meta if meta is not None else {
            "difficulty": float(rng.random()), "tags": ["lane_change", "é✓"], "nested": {"n": int(a), "ok": True},
            "none": None},
    )
    seg.validate()
    return seg


def assert_same_array(got: np.ndarray, want: np.ndarray, what: str) -> None:
    assert isinstance(got, np.ndarray), what
    assert got.dtype == want.dtype, f"{what}: {got.dtype} != {want.dtype}"
    assert got.shape == want.shape, f"{what}: {got.shape} != {want.shape}"
    assert got.tobytes() == want.tobytes(), f"{what}: bytes differ"     # bit-exact, NaN and -0.0 included


def assert_same_segment(got: Segment, want: Segment) -> None:
    for f in dataclasses.fields(Segment):
        g, w = getattr(got, f.name), getattr(want, f.name)
        if isinstance(w, AgentTrajectories):
            for af in dataclasses.fields(AgentTrajectories):
                assert_same_array(getattr(g, af.name), getattr(w, af.name), f"agents.{af.name}")
        elif isinstance(w, np.ndarray):
            assert_same_array(g, w, f.name)
        elif isinstance(w, RouteRef) or f.name == "alternative_routes":
            gs, ws = (g, w) if f.name == "alternative_routes" else ((g,), (w,))
            assert isinstance(g, type(w)) and len(gs) == len(ws), f.name
            for gr, wr in zip(gs, ws, strict=True):
                assert_same_array(gr.lane_ids, wr.lane_ids, f"{f.name}.lane_ids")
                assert_same_array(gr.polyline, wr.polyline, f"{f.name}.polyline")
        else:
            assert type(g) is type(w) and g == w, f"{f.name}: {g!r} != {w!r}"


def build(root: Path, units: dict[str, list[Segment]], splits: dict[str, str | list[str]]) -> dict:
    with ManifestBuilder(root, CONFIG, seed=7, code_version_str=VERSION) as b:
        for unit, segs in units.items():
            if not b.is_complete(unit):
                b.add_shard(unit, segs, splits[unit])
        return b.finalize(expected_units=units)


@pytest.fixture(scope="module")
def corpus() -> tuple[dict[str, list[Segment]], dict[str, str | list[str]]]:
    rng = np.random.default_rng(0)
    units: dict[str, list[Segment]] = {}
    splits: dict[str, str | list[str]] = {}
    n = 0
    for u, (map_id, count, split) in enumerate([("Town01", 4, "train"), ("Town01", 3, "val"), ("Town03", 5, None),
                                                 ("Town10HD", 2, "unseen_town"), ("Town03", 0, "test")]):
        unit = f"{map_id}/run{u:03d}"
        units[unit] = [make_segment(rng, f"seg-{(n := n + 1):05d}", map_id=map_id, run_id=unit) for _ in range(count)]
        splits[unit] = split if split is not None else ["train", "test", "test", "val", "train"]
    # the extremes: no lights, one agent, 3 alternatives, 2-point routes; and no alternatives, many agents
    units["edge"] = [make_segment(rng, "edge-a", num_agents=1, num_lights=0, num_alternatives=3, route_points=2,
                                  route_lanes=1, meta={}),
                     make_segment(rng, "edge-b", num_agents=40, num_lights=9, num_alternatives=0)]
    splits["edge"] = "train"
    return units, splits


@pytest.fixture(scope="module")
def pristine(tmp_path_factory, corpus) -> Path:
    root = tmp_path_factory.mktemp("pristine") / "ds"
    build(root, *corpus)
    return root


@pytest.fixture()
def dataset(tmp_path, pristine) -> Path:
    """A fresh copy of the built dataset for each test to damage (copying is cheaper than the fsynced writes)."""
    shutil.copytree(pristine, tmp_path / "ds")
    return tmp_path / "ds"


def all_segments(units: dict[str, list[Segment]]) -> dict[str, Segment]:
    return {s.segment_id: s for segs in units.values() for s in segs}


# ---------------------------------------------------------------------------------------------------- round trip


def test_round_trip_is_exact(dataset, corpus):
    units, _ = corpus
    want = all_segments(units)
    reader = DatasetReader(dataset)
    assert len(reader) == len(want) == 16
    got_ids = []
    for i in range(len(reader)):
        seg = reader[i]
        got_ids.append(seg.segment_id)
        assert_same_segment(seg, want[seg.segment_id])
        seg.validate()
    assert sorted(got_ids) == sorted(want)
    assert [s.segment_id for s in reader] == got_ids                     # whole-shard reads, same order
    assert reader[-1].segment_id == got_ids[-1]
    assert reader.index_of(got_ids[5]) == 5 and list(reader.segment_ids()) == got_ids
    with pytest.raises(IndexError):
        reader[len(reader)]
    # varied shapes really were exercised
    assert {len(s.alternative_routes) for s in want.values()} == {0, 1, 2, 3}
    assert {len(s.light_ids) for s in want.values()} >= {0, 9}


def test_a_segment_owns_its_arrays(dataset):
    reader = DatasetReader(dataset)
    seg = reader[0]
    stored = seg.agents.x[0, 0].tobytes()
    seg.agents.x[0, 0] = 123.0                                            # writing it is harmless
    seg.light_states[...] = 0
    assert reader[0].agents.x[0, 0].tobytes() == stored


def test_rows_are_not_padded(dataset, corpus):
    """Each per-agent column holds exactly the segment's agents (pyarrow directly, not this package's decoder)."""
    want = all_segments(corpus[0])
    for path in sorted((dataset / "shards").glob("*.parquet")):
        table = pq.read_table(path)
        for row in range(table.num_rows):
            seg = want[table["segment_id"][row].as_py()]
            a = seg.agents.num_agents
            assert table["num_agents"][row].as_py() == a == len(table["x"][row])
            assert len(table["light_states"][row]) == len(seg.light_ids)
            assert len(table["route_polylines"][row]) == 1 + len(seg.alternative_routes)


def test_write_refuses_what_it_cannot_store_exactly(tmp_path):
    rng = np.random.default_rng(1)
    seg = make_segment(rng, "s")
    shards = tmp_path / "shards"
    for meta in ({"t": (1, 2)}, {"v": np.float32(1.5)}, {1: "int key"}, {"x": float("nan")}):
        with pytest.raises(DatasetError, match="meta"):
            write_shard(shards, [dataclasses.replace(seg, meta=meta)], "bad", "train")
    with pytest.raises(DatasetError, match="unknown split"):
        write_shard(shards, [seg], "bad", "training")
    with pytest.raises(DatasetError, match="duplicate segment id"):
        write_shard(shards, [seg, seg], "bad", "train")
    with pytest.raises(DatasetError, match="invalid"):
        bad_valid = seg.agents.valid.copy()
        bad_valid[seg.ego_index, 3] = False
        write_shard(shards, [dataclasses.replace(seg, agents=dataclasses.replace(seg.agents, valid=bad_valid))],
                    "bad", "train")
    with pytest.raises(DatasetError, match="float32"):
        write_shard(shards, [dataclasses.replace(seg, agents=dataclasses.replace(
            seg.agents, x=seg.agents.x.astype(np.float64)))], "bad", "train")
    with pytest.raises(DatasetError, match="bad shard name"):
        write_shard(shards, [seg], "x/y", "train")
    assert not any(tmp_path.iterdir())                    # nothing written by a refused call
    write_shard(shards, [seg], "good", "train")
    with pytest.raises(DatasetError, match="exists already"):
        write_shard(shards, [seg], "good", "train")
    assert [p.name for p in shards.iterdir()] == ["good.parquet"] and not any((tmp_path / "_tmp").iterdir())


# ---------------------------------------------------------------------------------------------------- manifest


def test_manifest_counts_and_splits(dataset, corpus):
    units, splits = corpus
    m, shards = load_manifest(dataset)
    want_split = dict.fromkeys(SPLITS, 0)
    want_map: dict[str, int] = {}
    want_split_map: dict[str, dict[str, int]] = {s: {} for s in SPLITS}
    for unit, segs in units.items():
        sp = splits[unit]
        for i, seg in enumerate(segs):
            s = sp if isinstance(sp, str) else sp[i]
            want_split[s] += 1
            want_map[seg.map_id] = want_map.get(seg.map_id, 0) + 1
            want_split_map[s][seg.map_id] = want_split_map[s].get(seg.map_id, 0) + 1
    assert m["counts"]["split"] == want_split == {"train": 8, "val": 4, "test": 2, "unseen_town": 2}
    assert m["counts"]["map"] == want_map
    assert m["counts"]["split_map"] == want_split_map
    assert m["num_segments"] == 16 and m["format_version"] == store.FORMAT_VERSION
    assert m["generator_config"] == CONFIG and m["seed"] == 7 and m["code_version"] == VERSION
    assert m["dataset_id"] == store.dataset_id_for(CONFIG, 7, VERSION)
    assert m["dataset_id"] != store.dataset_id_for({**CONFIG, "runs_per_map": 4}, 7, VERSION)
    assert m["dataset_id"] != store.dataset_id_for(CONFIG, 8, VERSION)
    assert m["bytes_on_disk"] == sum(f.stat().st_size for f in (dataset / "shards").iterdir())
    by_unit = {s.unit_id: s for s in shards}
    assert by_unit["Town03/run002"].split == "mixed" and by_unit["Town01/run000"].split == "train"
    assert by_unit["Town03/run004"].num_segments == 0 and by_unit["Town03/run004"].split == "empty"
    for entry in m["shards"]:
        path = dataset / entry["file"]
        assert entry["bytes"] == path.stat().st_size
        assert entry["num_row_groups"] == pq.ParquetFile(path).metadata.num_row_groups

    reader = DatasetReader(dataset)
    for split in SPLITS:
        ids = [s.segment_id for s in reader.iter_split(split)]
        want_ids = [seg.segment_id for unit, segs in units.items() for i, seg in enumerate(segs)
                    if (splits[unit] if isinstance(splits[unit], str) else splits[unit][i]) == split]
        assert sorted(ids) == sorted(want_ids) and len(ids) == want_split[split]
    with pytest.raises(DatasetError):
        reader.split_indices("training")


def test_no_manifest_means_not_a_dataset(tmp_path, corpus):
    units, _ = corpus
    with ManifestBuilder(tmp_path, CONFIG, seed=7, code_version_str=VERSION) as b:
        b.add_shard("Town01/run000", units["Town01/run000"], "train")
    with pytest.raises(DatasetError, match="manifest"):
        DatasetReader(tmp_path)


# ---------------------------------------------------------------------------------------------------- fsspec


def test_memory_filesystem_end_to_end(corpus):
    import fsspec

    units, splits = corpus
    root = "memory://test-storage/ds"
    fs = fsspec.filesystem("memory")
    if fs.exists("/test-storage"):
        fs.rm("/test-storage", recursive=True)
    m = build(root, units, splits)                                       # written through fsspec only
    assert fs.exists("/test-storage/ds/manifest.json") and not fs.ls("/test-storage/ds/_tmp")
    assert verify(root).num_segments == m["num_segments"] == 16
    reader = DatasetReader(root)
    want = all_segments(units)
    for i in range(len(reader)):
        assert_same_segment(reader[i], want[reader[i].segment_id])
    assert build(root, units, splits)["shards"] == m["shards"]           # resume over fsspec: nothing rewritten
    table = pq.read_table(fs.open(f"/test-storage/ds/{m['shards'][0]['file']}", "rb"))
    assert table.num_rows == m["shards"][0]["num_segments"]
    fs.rm("/test-storage", recursive=True)
