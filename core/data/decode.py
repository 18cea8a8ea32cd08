"""Arrow record batches of ``core.data.schema``'s rows -> ``Segment`` objects, through the Arrow buffers.

A list column is read as (offsets, flat leaf values): the offsets are the list array's own int32 buffer and the
leaves its innermost child's data buffer as numpy (zero-copy for numbers, one unpacking for booleans); a segment is then
slices of those arrays. Nothing goes through Python lists or ``pyarrow.compute``: pyarrow's ``flatten()``
(a compute kernel, ~0.1 ms a call) and ``np.asarray(pa.Array)`` (~0.4 ms) cost more than the slicing, and a
row group has 14 list columns (``bench/dataset.py`` measures the whole read).

Offsets are indexed as stored (absolute into the child), so a sliced table (a Ray Data batch, ``table.slice``)
decodes like a whole one. Types other than the schema's (``large_list`` from another writer) are cast first.
"""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa

from core.data.schema import SCHEMA, STATE_FIELDS, T
from core.scene import AgentTrajectories, RouteRef, Segment

# what ``Block`` decodes (the counts and the split are for readers outside; a Segment does not carry them)
DECODE_COLUMNS = tuple(f.name for f in SCHEMA if f.name not in ("split", "num_agents", "num_lights", "num_routes"))
_SCALARS = ("segment_id", "map_id", "run_id", "seed", "start_step", "ego_index", "meta")


def _array(table: pa.Table, name: str) -> pa.Array:
    """Column ``name`` as one Arrow array of the schema's type (no copy when it is one chunk of that type)."""
    col = table.column(name)
    arr = col.chunk(0) if col.num_chunks == 1 else col.combine_chunks()
    want = SCHEMA.field(name).type
    if not arr.type.equals(want):
        arr = arr.cast(want)
    if arr.null_count:
        raise ValueError(f"column {name!r} holds nulls")
    return arr


def _offsets(arr: pa.Array) -> np.ndarray:
    """(len + 1,) int64 offsets of a list array into its child, absolute (the array's own slice offset kept)."""
    return np.frombuffer(arr.buffers()[1], np.int32, len(arr) + 1, offset=4 * arr.offset).astype(np.int64)


def _leaves(arr: pa.Array, dtype: type) -> np.ndarray:
    """A primitive Arrow array as numpy from its data buffer, its own slice offset applied (numbers: no copy).

    ``np.frombuffer``, not ``pa.Array.to_numpy``: the first ``to_numpy`` on a freshly read table costs ~0.8 ms
    (measured, pyarrow 26), more than decoding the rest of the row group's arrays."""
    if arr.null_count:
        raise ValueError("null values inside a list")
    n, start = len(arr), arr.offset
    if n == 0:
        return np.zeros(0, dtype)
    data = arr.buffers()[1]
    if pa.types.is_boolean(arr.type):              # bit-packed, least significant bit first
        bits = np.unpackbits(np.frombuffer(data, np.uint8), count=start + n, bitorder="little")
        return bits[start:].view(np.bool_)
    stored = np.dtype(arr.type.to_pandas_dtype())
    return np.frombuffer(data, stored, n, offset=start * stored.itemsize).astype(dtype, copy=False)


class _Column:
    """A list column as rows ``offsets[i]:offsets[i+1]`` of ``values`` ((n,) or (n, width) numpy, no copy).

    ``depth`` 2: list<list<..>>, ``inner`` then holds the inner lists' offsets into ``values``. Offsets are Python
    ints and ``values`` is shaped once per block: a row is then one slice and one copy (numpy scalar indexing
    and a reshape per row cost more than the copy, ``bench/dataset.py``'s profile)."""

    def __init__(self, arr: pa.Array, dtype: type, width: int = 1, depth: int = 1):
        self.offsets: list[int] = _offsets(arr).tolist()
        child = arr.values                       # the whole child: the offsets index it as they are
        self.inner: list[int] | None = None
        if depth == 2:
            self.inner = _offsets(child).tolist()
            child = child.values
        if width > 1:                            # fixed_size_list<.., width>: element e is leaves[(off + e) * w:]
            first, n = child.offset, len(child)
            self.values = _leaves(child.values, dtype)[first * width:(first + n) * width].reshape(n, width)
        else:
            self.values = _leaves(child, dtype)

    def rows(self, i: int) -> np.ndarray:
        return np.array(self.values[self.offsets[i]:self.offsets[i + 1]])

    def nested(self, r: int) -> np.ndarray:
        """Inner list ``r`` (depth 2): its (n,) or (n, width) values."""
        assert self.inner is not None
        return np.array(self.values[self.inner[r]:self.inner[r + 1]])


class Block:
    """A table of the format's rows decoded once into flat numpy columns; ``segment(i)`` is then only slicing
    (a reader caches blocks per row group, so the neighbours of a segment just read cost microseconds)."""

    def __init__(self, table: pa.Table):
        self.num_rows = table.num_rows
        self._states = {name: _Column(_array(table, name), np.float32, T) for name in STATE_FIELDS}
        self._valid = _Column(_array(table, "valid"), np.bool_, T)
        self._light_states = _Column(_array(table, "light_states"), np.int8, T)
        self._flat = {name: _Column(_array(table, name), dt) for name, dt in
                      (("agent_ids", np.int64), ("agent_type", np.int8), ("fully_observed", np.bool_),
                       ("light_ids", np.int64))}
        self._lanes = _Column(_array(table, "route_lane_ids"), np.int64, depth=2)
        self._polys = _Column(_array(table, "route_polylines"), np.float32, 2, depth=2)
        self._scalars = {name: table.column(name).to_pylist() for name in _SCALARS}

    def segment(self, i: int) -> Segment:
        lanes, polys, sc = self._lanes, self._polys, self._scalars
        if not 0 <= i < self.num_rows:
            raise IndexError(f"row {i} of {self.num_rows}")
        r0, r1 = lanes.offsets[i], lanes.offsets[i + 1]
        p0 = polys.offsets[i]
        if r1 - r0 != polys.offsets[i + 1] - p0 or r1 == r0:
            raise ValueError(f"row {i}: route lane ids and polylines disagree, or no logged route")
        routes = [RouteRef(lane_ids=lanes.nested(r), polyline=polys.nested(p0 + r - r0)) for r in range(r0, r1)]
        agents = AgentTrajectories(**{name: c.rows(i) for name, c in self._states.items()}, valid=self._valid.rows(i))
        return Segment(
            segment_id=sc["segment_id"][i], map_id=sc["map_id"][i], run_id=sc["run_id"][i], seed=int(sc["seed"][i]),
            start_step=int(sc["start_step"][i]), agents=agents, agent_ids=self._flat["agent_ids"].rows(i),
            agent_type=self._flat["agent_type"].rows(i), fully_observed=self._flat["fully_observed"].rows(i),
            ego_index=int(sc["ego_index"][i]), light_ids=self._flat["light_ids"].rows(i),
            light_states=self._light_states.rows(i), logged_route=routes[0],
            alternative_routes=tuple(routes[1:]), meta=json.loads(sc["meta"][i]),
        )


def from_table(table: pa.Table) -> list[Segment]:
    """Rows of a ``SCHEMA`` table (any subset of rows, in order) -> ``Segment`` objects."""
    if table.num_rows == 0:
        return []
    block = Block(table)
    return [block.segment(i) for i in range(table.num_rows)]
