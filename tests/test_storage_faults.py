"""The Parquet segment store under faults: a flipped byte, a missing, truncated or foreign file and a manifest
edited by hand are refused and named (reader and ``verify``); a generator killed mid-write resumes to the same
bytes, and only one writer works on a root. The corpus and its fixtures come from tests/test_storage.py."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from core.data.builder import ManifestBuilder, completed_units
from core.data.reader import DatasetReader
from core.data.store import DatasetError, manifest_checksum, shard_name_for_unit, verify, write_shard
from core.errors import PlannerError

from . import test_storage
from .test_storage import CONFIG, VERSION, all_segments, build

# test_storage's fixtures (the corpus, its built dataset, a fresh copy of it per test), built again for this module
corpus, pristine, dataset = test_storage.corpus, test_storage.pristine, test_storage.dataset


def shard_file(root: Path, unit: str) -> Path:
    return root / "shards" / f"{shard_name_for_unit(unit)}.parquet"


# ---------------------------------------------------------------------------------------------------- corruption


def flip(path: Path, at: int, mask: int = 0x01) -> None:
    data = bytearray(path.read_bytes())
    data[at] ^= mask
    path.write_bytes(bytes(data))


def test_flipped_byte_in_a_page_is_named_by_reader_and_verify(dataset):
    name = shard_name_for_unit("Town01/run000")
    path = shard_file(dataset, "Town01/run000")
    assert verify(dataset).num_segments == 16
    md = pq.ParquetFile(path).metadata
    column = md.row_group(0).column(10)                      # x (store.SCHEMA order)
    flip(path, column.data_page_offset + column.total_compressed_size // 2)    # inside the x values' page
    verify(dataset, deep=False)                              # sizes and footers cannot see it
    with pytest.raises(DatasetError) as e:
        verify(dataset, deep=True)
    assert isinstance(e.value, PlannerError)
    assert e.value.shard == name and e.value.file == f"shards/{name}.parquet"
    assert name in str(e.value) and "sha256" in str(e.value)
    reader = DatasetReader(dataset)                          # opens (sizes match) ...
    with pytest.raises(DatasetError) as e:                   # ... but the page CRC refuses the read
        reader[0]
    assert e.value.shard == name and "row group 0" in str(e.value)


@pytest.mark.parametrize("where", ["footer", "magic", "middle"])
def test_flipped_byte_anywhere_is_named(dataset, where):
    path = shard_file(dataset, "Town03/run002")
    size = path.stat().st_size
    flip(path, {"footer": size - 40, "magic": size - 2, "middle": size // 2}[where], 0x20)
    with pytest.raises(DatasetError) as e:
        verify(dataset)
    name = shard_name_for_unit("Town03/run002")
    assert (e.value.shard, e.value.file) == (name, f"shards/{name}.parquet")


def test_missing_and_truncated_files(dataset):
    name = shard_name_for_unit("Town01/run001")
    shard_file(dataset, "Town01/run001").unlink()
    for check in (DatasetReader, verify):
        with pytest.raises(DatasetError, match="missing") as e:
            check(dataset)
        assert (e.value.shard, e.value.file) == (name, f"shards/{name}.parquet")
    edge = shard_file(dataset, "edge")
    edge.write_bytes(edge.read_bytes()[:-100])
    shutil.copy(edge, shard_file(dataset, "Town01/run001"))   # put a file back, of the wrong size
    for check in (DatasetReader, lambda r: verify(r, deep=False), verify):
        with pytest.raises(DatasetError, match="truncated") as e:
            check(dataset)
        assert e.value.shard in (name, shard_name_for_unit("edge"))


def test_manifest_edited_by_hand_is_refused(dataset):
    path = dataset / "manifest.json"
    m = json.loads(path.read_text())
    m["counts"]["split"]["train"] += 1
    path.write_text(json.dumps(m))
    for check in (DatasetReader, verify):
        with pytest.raises(DatasetError, match="manifest checksum mismatch") as e:
            check(dataset)
        assert e.value.file == "manifest.json"


def test_manifest_sha256_mismatch_names_the_shard(dataset):
    # A manifest whose own checksum is consistent but whose record of a file is not: the file is named.
    path = dataset / "manifest.json"
    m = json.loads(path.read_text())
    entry = m["shards"][0]
    entry["sha256"] = "0" * 64
    m["checksum"] = manifest_checksum(m)
    path.write_text(json.dumps(m))
    DatasetReader(dataset)
    with pytest.raises(DatasetError, match="sha256 mismatch") as e:
        verify(dataset)
    assert (e.value.shard, e.value.file) == (entry["name"], entry["file"])


@pytest.mark.parametrize("damage", ["not json", "[]", "drop_key", "bad_shard", "wrong_counts", "format"])
def test_malformed_manifest(dataset, damage):
    path = dataset / "manifest.json"
    m = json.loads(path.read_text())
    if damage == "not json":
        text = path.read_text()[:-10]
    elif damage == "[]":
        text = "[]"
    else:
        if damage == "drop_key":
            del m["shards"]
        elif damage == "bad_shard":
            del m["shards"][1]["sha256"]
        elif damage == "wrong_counts":
            m["num_segments"] += 1
        elif damage == "format":
            m["format_version"] = 1
        m["checksum"] = manifest_checksum(m)
        text = json.dumps(m)
    path.write_text(text)
    with pytest.raises(DatasetError) as e:
        verify(dataset)
    assert e.value.file == "manifest.json"
    if damage == "format":
        assert "planner data convert" in str(e.value)


def test_a_foreign_parquet_file_is_refused(dataset):
    import pyarrow as pa

    path = shard_file(dataset, "edge")
    size = path.stat().st_size
    pq.write_table(pa.table({"segment_id": ["x"]}), path)
    m = json.loads((dataset / "manifest.json").read_text())
    for entry in m["shards"]:
        if entry["unit_id"] == "edge":
            entry["bytes"] = path.stat().st_size
    m["checksum"] = manifest_checksum(m)
    (dataset / "manifest.json").write_text(json.dumps(m))
    assert path.stat().st_size != size
    with pytest.raises(DatasetError, match="footer has no shard record"):
        verify(dataset, deep=False)


# ---------------------------------------------------------------------------------------------------- resume


def simulate_kill(root: Path, corpus, done: list[str], in_flight: str, half_copied: str) -> None:
    """A generator that finished ``done``, was killed while writing ``in_flight`` (half a file in ``_tmp/``), and
    a non-atomic copy left ``half_copied`` under its final name, truncated."""
    units, splits = corpus
    b = ManifestBuilder(root, CONFIG, seed=7, code_version_str=VERSION)
    for unit in done:
        b.add_shard(unit, units[unit], splits[unit])
    write_shard(root / "scratch" / "shards", units[in_flight], "x", splits[in_flight])
    whole = (root / "scratch" / "shards" / "x.parquet").read_bytes()
    (root / "_tmp" / f"{shard_name_for_unit(in_flight)}.parquet.4242").write_bytes(whole[: len(whole) // 2])
    write_shard(root / "scratch" / "shards", units[half_copied], "y", splits[half_copied])
    whole = (root / "scratch" / "shards" / "y.parquet").read_bytes()
    shard_file(root, half_copied).write_bytes(whole[: len(whole) - 300])
    shutil.rmtree(root / "scratch")
    b.close()                                       # the kernel drops a killed process's flock the same way


def test_resume_skips_complete_units_and_cleans_up(tmp_path, corpus):
    units, splits = corpus
    reference = build(tmp_path / "ref", units, splits)

    root = tmp_path / "ds"
    done = ["Town01/run000", "Town03/run002", "Town03/run004"]
    simulate_kill(root, corpus, done, in_flight="Town01/run001", half_copied="edge")
    assert completed_units(root, clean=False) == set(done)
    assert any((root / "_tmp").iterdir())
    assert completed_units(root) == set(done)
    assert not any((root / "_tmp").iterdir())
    assert not shard_file(root, "edge").exists()
    assert len(list((root / "corrupt").iterdir())) == 1

    written = []
    with ManifestBuilder(root, CONFIG, seed=7, code_version_str=VERSION) as b:
        assert b.completed_units == set(done)
        for unit, segs in units.items():
            if b.is_complete(unit):
                continue
            b.add_shard(unit, segs, splits[unit])
            written.append(unit)
        with pytest.raises(DatasetError, match="complete already"):
            b.add_shard(done[0], units[done[0]], splits[done[0]])
        m = b.finalize(expected_units=units)
    assert sorted(written) == sorted(set(units) - set(done))
    assert m["counts"] == reference["counts"] and m["num_segments"] == reference["num_segments"]
    assert m["dataset_id"] == reference["dataset_id"]
    # deterministic shards: the resumed dataset is byte-for-byte the uninterrupted one (sha256 in the records)
    assert m["shards"] == reference["shards"]
    reader = DatasetReader(root)
    ids = [reader[i].segment_id for i in range(len(reader))]
    assert len(ids) == len(set(ids)) == len(all_segments(units))
    verify(root)

    # re-running a finished dataset writes nothing and gives the same manifest counts
    again = build(root, units, splits)
    assert again["counts"] == m["counts"] and again["shards"] == m["shards"]


def test_resume_moves_corrupt_shard_aside_and_redoes_it(dataset, corpus):
    units, splits = corpus
    path = shard_file(dataset, "Town01/run001")
    md = pq.ParquetFile(path).metadata
    column = md.row_group(0).column(12)
    flip(path, column.data_page_offset + column.total_compressed_size // 2, 0xFF)
    assert "Town01/run001" not in completed_units(dataset, clean=False)    # the page CRC (deep resume check)
    m = build(dataset, units, splits)
    assert m["num_segments"] == 16
    verify(dataset)
    assert len(list((dataset / "corrupt").iterdir())) == 1


def test_resume_refuses_other_inputs(dataset, corpus):
    for kwargs in ({"generator_config": {**CONFIG, "runs_per_map": 9}, "seed": 7, "code_version_str": VERSION},
                   {"generator_config": CONFIG, "seed": 8, "code_version_str": VERSION},
                   {"generator_config": CONFIG, "seed": 7, "code_version_str": "other"}):
        with pytest.raises(DatasetError, match="different"):
            ManifestBuilder(dataset, **kwargs)


def test_one_writer_per_root(dataset):
    with ManifestBuilder(dataset, CONFIG, seed=7, code_version_str=VERSION):
        with pytest.raises(DatasetError, match="another generator"):
            ManifestBuilder(dataset, CONFIG, seed=7, code_version_str=VERSION)
        with pytest.raises(DatasetError, match="another generator"):
            completed_units(dataset)
    with ManifestBuilder(dataset, CONFIG, seed=7, code_version_str=VERSION):
        pass


def test_finalize_refuses_duplicates_and_gaps(tmp_path, corpus):
    units, _ = corpus
    with ManifestBuilder(tmp_path, CONFIG, seed=7, code_version_str=VERSION) as b:
        b.add_shard("a", units["Town01/run000"], "train")
        with pytest.raises(DatasetError, match="missing"):
            b.finalize(expected_units=["a", "b"])
        b.add_shard("b", units["Town01/run000"], "train")     # same segment ids under another unit
        with pytest.raises(DatasetError, match="segment id 'seg-00001' also in shard"):
            b.finalize()
    assert not (tmp_path / "manifest.json").exists()
