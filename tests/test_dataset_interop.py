"""The dataset read by the field's tools, without this package's code: pyarrow, pandas, Ray Data (local Ray)."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from core.data.builder import ManifestBuilder
from core.data.reader import ray_dataset, segments_from_rows
from core.scene import Segment

from .test_storage import assert_same_segment, make_segment

# Reads a dataset root with json + pyarrow + pandas + numpy only, and prints a digest of every segment's arrays.
OUTSIDE = textwrap.dedent("""
    import hashlib, json, sys
    import numpy as np, pandas as pd, pyarrow.parquet as pq

    root = sys.argv[1]
    manifest = json.load(open(f"{root}/manifest.json"))
    out = {}
    for shard in manifest["shards"]:
        frame = pd.read_parquet(f"{root}/{shard['file']}")            # pandas, through pyarrow
        table = pq.read_table(f"{root}/{shard['file']}")
        assert list(frame.columns) == table.column_names and len(frame) == shard["num_segments"]
        for i, row in frame.iterrows():
            a, t = int(row["num_agents"]), manifest["num_steps"]
            x = np.stack(row["x"]).astype(np.float32)                     # (A, T)
            valid = np.stack(row["valid"]).astype(bool)
            lights = np.stack(row["light_states"]).astype(np.int8) if row["num_lights"] else np.zeros((0, t), np.int8)
            logged = np.stack(row["route_polylines"][0]).astype(np.float32)  # (P, 2), route 0 = the logged one
            lanes = np.asarray(row["route_lane_ids"][0], np.int64)
            assert x.shape == (a, t) and valid.shape == (a, t)
            digest = hashlib.sha256()
            for arr in (x, valid, lights, logged, lanes, np.asarray(row["agent_ids"], np.int64)):
                digest.update(np.ascontiguousarray(arr).tobytes())
            out[row["segment_id"]] = {"digest": digest.hexdigest(), "split": row["split"], "map_id": row["map_id"],
                                      "ego_index": int(row["ego_index"]), "meta": json.loads(row["meta"]),
                                      "alternatives": int(row["num_routes"]) - 1}
    assert not any(m == "core" or m.startswith("core.") for m in sys.modules), "used the package's code"
    print(json.dumps(out))
""")


def digest(seg: Segment) -> str:
    h = hashlib.sha256()
    for arr in (seg.agents.x, seg.agents.valid, seg.light_states, seg.logged_route.polyline,
                seg.logged_route.lane_ids, seg.agent_ids):
        h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> tuple[str, dict[str, tuple[Segment, str]]]:
    rng = np.random.default_rng(3)
    root = tmp_path_factory.mktemp("interop") / "ds"
    want: dict[str, tuple[Segment, str]] = {}
    with ManifestBuilder(root, {"name": "interop"}, 0, "test") as b:
        for u, split in enumerate(("train", "val", "test")):
            segs = [make_segment(rng, f"u{u}-s{i}", map_id=f"Town0{u + 1}", run_id=f"r{u}",
                                 num_lights=int(rng.integers(1, 5))) for i in range(5 + u)]
            b.add_shard(f"unit-{u}", segs, split)
            want.update({s.segment_id: (s, split) for s in segs})
        b.finalize()
    return str(root), want


def test_pandas_and_pyarrow_read_it_without_this_package(small, tmp_path):
    root, want = small
    run = subprocess.run([sys.executable, "-I", "-c", OUTSIDE, root], capture_output=True, text=True, timeout=120,
                         cwd=tmp_path)
    assert run.returncode == 0, run.stderr[-2000:]
    got = json.loads(run.stdout)
    assert set(got) == set(want)
    for sid, (seg, split) in want.items():
        assert got[sid] == {"digest": digest(seg), "split": split, "map_id": seg.map_id, "ego_index": seg.ego_index,
                            "meta": seg.meta, "alternatives": len(seg.alternative_routes)}


@pytest.mark.slow
def test_ray_data_reads_it_on_a_local_ray(small, monkeypatch):
    import ray

    root, want = small
    monkeypatch.setenv("RAY_raylet_start_wait_time_s", "180")     # Ray's 30 s start-up wait fails on a loaded machine
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
    try:
        ds = ray_dataset(root)
        assert ds.count() == len(want)
        assert set(ds.schema().names) >= {"segment_id", "split", "x", "valid", "route_polylines", "meta"}
        seen = set()
        for batch in ds.iter_batches(batch_size=4, batch_format="pyarrow"):
            for seg in segments_from_rows(batch):
                assert_same_segment(seg, want[seg.segment_id][0])
                seen.add(seg.segment_id)
        assert seen == set(want)
        # distributed evaluation's shape: segments decoded and scored on the workers, gathered by the driver
        def score(batch):
            segs = segments_from_rows(batch)
            return {"segment_id": [s.segment_id for s in segs],
                    "ego_mean_speed": [float(s.agents.speed[s.ego_index].mean()) for s in segs]}

        scored = ds.map_batches(score, batch_format="pyarrow", batch_size=3).take_all()
        assert {r["segment_id"]: r["ego_mean_speed"] for r in scored} == pytest.approx(
            {sid: float(s.agents.speed[s.ego_index].mean()) for sid, (s, _) in want.items()})
        per_split = ds.groupby("split").count().take_all()
        assert {r["split"]: r["count()"] for r in per_split} == {"train": 5, "val": 6, "test": 7}
    finally:
        ray.shutdown()
