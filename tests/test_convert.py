"""Migration from the format-1 .npy store: ``planner data convert`` on real segments written by that store.

``tests/fixtures/format1_small.tar.xz`` is a format-1 dataset written by ``core/data/storage.py`` as of commit
da45839 (the store this replaced): three real segments of ``planner gen-data --config small`` (Town01 train,
Town03 test, Town10HD unseen_town; lights, alternatives) in two shards. Every field the Parquet store returns is
compared with the .npy files read by plain numpy (an independent decoder of that layout)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import numpy as np
import pytest

from core.data.convert import convert, info
from core.data.legacy import LegacyDataset
from core.data.reader import DatasetReader
from core.data.store import DatasetError, verify

from .test_storage import assert_same_segment

FIXTURE = Path(__file__).parent / "fixtures" / "format1_small.tar.xz"
STATE = ("x", "y", "heading", "speed", "length", "width")


@pytest.fixture()
def old(tmp_path) -> Path:
    with tarfile.open(FIXTURE) as t:
        t.extractall(tmp_path, filter="data")
    return tmp_path / "format1_small"


def numpy_segments(root: Path) -> list[dict]:
    """Every segment of a format-1 root, straight from its .npy files (manifest order, then shard order)."""
    manifest = json.loads((root / "manifest.json").read_text())
    out = []
    for shard in manifest["shards"]:
        d = root / "shards" / shard["name"]
        z = {p.stem: np.load(p) for p in d.glob("*.npy")}
        metas = json.loads((d / "meta.json").read_text())
        for j in range(shard["num_segments"]):
            a, nl = int(z["num_agents"][j]), int(z["num_lights"][j])
            r0, r1 = z["route_offsets"][j], z["route_offsets"][j + 1]
            lo, po = z["lane_offsets"], z["point_offsets"]
            out.append({
                **{name: z["agent_state"][j, c, :a] for c, name in enumerate(STATE)},
                "valid": z["agent_valid"][j, :a], "agent_ids": z["agent_ids"][j, :a],
                "agent_type": z["agent_type"][j, :a], "fully_observed": z["fully_observed"][j, :a],
                "light_ids": z["light_ids"][j, :nl], "light_states": z["light_states"][j, :nl],
                "routes": [(z["lane_ids"][lo[r]:lo[r + 1]], z["points"][po[r]:po[r + 1]]) for r in range(r0, r1)],
                "segment_id": str(z["segment_id"][j]), "map_id": str(z["map_id"][j]), "run_id": str(z["run_id"][j]),
                "split": str(z["split"][j]), "seed": int(z["seed"][j]), "start_step": int(z["start_step"][j]),
                "ego_index": int(z["ego_index"][j]), "meta": metas[j]})
    return out


def same(got: np.ndarray, want: np.ndarray) -> bool:
    return got.dtype == want.dtype and got.shape == want.shape and got.tobytes() == want.tobytes()


def test_convert_keeps_every_field_of_real_segments(old, tmp_path):
    want = numpy_segments(old)
    assert len(want) == 3 and {w["map_id"] for w in want} == {"carla_Town01", "carla_Town03", "carla_Town10HD"}
    manifest = convert(old, tmp_path / "new")
    reader = DatasetReader(tmp_path / "new")
    legacy = LegacyDataset(old)
    assert len(reader) == len(legacy) == 3
    assert reader.dataset_id == legacy.manifest["dataset_id"] == manifest["dataset_id"]
    assert manifest["converted_from"]["dataset_id"] == legacy.manifest["dataset_id"]
    assert list(reader.splits()) == [w["split"] for w in want]
    assert manifest["counts"] == legacy.manifest["counts"]
    assert [s.name for s in reader.shards] == [s.name for s in legacy.shards]     # same global order
    for i, (seg, w, leg) in enumerate(zip(reader, want, legacy, strict=True)):
        assert_same_segment(reader[i], seg)
        assert_same_segment(seg, leg)
        for name in STATE:
            assert same(getattr(seg.agents, name), w[name]), name
        for name in ("agent_ids", "agent_type", "fully_observed", "light_ids", "light_states"):
            assert same(getattr(seg, name), w[name]), name
        assert same(seg.agents.valid, w["valid"])
        routes = [seg.logged_route, *seg.alternative_routes]
        assert len(routes) == len(w["routes"]) >= 2
        for r, (lanes, points) in zip(routes, w["routes"], strict=True):
            assert same(r.lane_ids, lanes) and same(r.polyline, points)
        for name in ("segment_id", "map_id", "run_id", "seed", "start_step", "ego_index", "meta"):
            assert getattr(seg, name) == w[name], name
        assert len(seg.light_ids) > 0
        seg.validate()
    verify(tmp_path / "new")


def test_convert_resumes_and_refuses_a_damaged_source(old, tmp_path):
    first = convert(old, tmp_path / "new")
    again = convert(old, tmp_path / "new")                                    # everything there: nothing rewritten
    assert again["shards"] == first["shards"]
    victim = next((old / "shards").iterdir()) / "agent_state.npy"
    data = bytearray(victim.read_bytes())
    data[-3] ^= 0x10
    victim.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="sha256") as e:
        convert(old, tmp_path / "other")
    assert e.value.shard == victim.parent.name and e.value.file == "agent_state.npy"


def test_a_format1_root_is_pointed_to_convert(old):
    with pytest.raises(DatasetError, match="planner data convert"):
        DatasetReader(old)


def test_cli_data_convert_and_info(old, tmp_path):
    new = tmp_path / "new"
    run = subprocess.run([sys.executable, "-m", "cli.main", "data", "convert", str(old), str(new)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "3 segments" in run.stdout
    run = subprocess.run([sys.executable, "-m", "cli.main", "data", "info", str(new), "--json"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    report = json.loads(run.stdout)
    assert report == info(new) | {"verified": report["verified"]}
    assert report["num_segments"] == 3 and report["verified"]["deep"] is True
    assert report["counts"]["split"] == {"train": 1, "val": 0, "test": 1, "unseen_town": 1}
    text = subprocess.run([sys.executable, "-m", "cli.main", "data", "info", str(new)], capture_output=True,
                          text=True, timeout=300).stdout
    assert "carla_Town10HD" in text and report["dataset_id"] in text and "verified" in text
    shard = next((new / "shards").iterdir())
    data = bytearray(shard.read_bytes())
    data[len(data) // 3] ^= 0x04
    shard.write_bytes(bytes(data))
    bad = subprocess.run([sys.executable, "-m", "cli.main", "data", "info", str(new)], capture_output=True,
                         text=True, timeout=300)
    assert bad.returncode == 2 and shard.stem in bad.stderr
    shutil.rmtree(new)
