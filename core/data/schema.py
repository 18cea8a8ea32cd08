"""One segment = one Arrow/Parquet row: the schema, and ``Segment`` -> Arrow record batches (back: ``decode``).

``T`` = ``SEGMENT_STEPS`` = 151 steps at 15 Hz, ``A`` = the segment's agents, ``L`` its lights, ``R`` its routes
(the logged route first, then the alternatives). No padding: every per-agent column is a list of exactly ``A``
rows, so a scene pays only for its own agents.

=================  ========================================  ==================================================
column             Arrow type                                meaning
=================  ========================================  ==================================================
segment_id         string                                    unique in the dataset
split              string                                    train / val / test / unseen_town (by run)
map_id, run_id     string                                    town (``carla_Town03``), the episode it comes from
seed, start_step   int64                                     episode seed; first step of the window in it
ego_index          int32                                     the AV's agent row
num_agents         int32                                     A (= every per-agent list's length)
num_lights         int32                                     L
num_routes         int32                                     R >= 1
x, y               list<fixed_size_list<float32, 151>>       (A, T) box centre [m]
heading            list<fixed_size_list<float32, 151>>       (A, T) [rad]
speed              list<fixed_size_list<float32, 151>>       (A, T) signed along heading [m/s]
length, width      list<fixed_size_list<float32, 151>>       (A, T) [m]
valid              list<fixed_size_list<bool, 151>>          (A, T) observed (states are meaningless where False)
agent_ids          list<int64>                               (A,) stable within a run
agent_type         list<int8>                                (A,)
fully_observed     list<bool>                                (A,) valid at every step
light_ids          list<int64>                               (L,) map stop-line ids
light_states       list<fixed_size_list<int8, 151>>          (L, T) LIGHT_* codes
route_lane_ids     list<list<int64>>                         (R, K_r) lane sequence of route r; r = 0 is logged
route_polylines    list<list<fixed_size_list<float32, 2>>>   (R, P_r, 2) route polyline [m]
meta               string                                    the segment's ``meta`` as JSON
=================  ========================================  ==================================================

Floats are float32 (``AgentTrajectories.as_float32`` precision); a float32 segment round-trips bit for bit,
NaN and -0.0 included. Nothing here is specific to this package: pyarrow, pandas, polars, DuckDB or Ray Data
read the columns as they are (see the README's *Dataset* section).
"""

from __future__ import annotations

import json
from collections.abc import Sequence

import numpy as np
import pyarrow as pa

from core.scene import SEGMENT_STEPS, Segment

T = SEGMENT_STEPS
STATE_FIELDS = ("x", "y", "heading", "speed", "length", "width")


def _agent_steps(value: pa.DataType) -> pa.DataType:
    return pa.list_(pa.list_(value, T))


SCHEMA = pa.schema([
    ("segment_id", pa.string()), ("split", pa.string()), ("map_id", pa.string()), ("run_id", pa.string()),
    ("seed", pa.int64()), ("start_step", pa.int64()), ("ego_index", pa.int32()), ("num_agents", pa.int32()),
    ("num_lights", pa.int32()), ("num_routes", pa.int32()),
    *((name, _agent_steps(pa.float32())) for name in STATE_FIELDS),
    ("valid", _agent_steps(pa.bool_())),
    ("agent_ids", pa.list_(pa.int64())), ("agent_type", pa.list_(pa.int8())),
    ("fully_observed", pa.list_(pa.bool_())),
    ("light_ids", pa.list_(pa.int64())), ("light_states", _agent_steps(pa.int8())),
    ("route_lane_ids", pa.list_(pa.list_(pa.int64()))),
    ("route_polylines", pa.list_(pa.list_(pa.list_(pa.float32(), 2)))),
    ("meta", pa.string()),
])


def _offsets(lengths: Sequence[int]) -> np.ndarray:
    out = np.zeros(len(lengths) + 1, np.int32)
    np.cumsum(lengths, out=out[1:])
    return out


def _nested(lengths: Sequence[int], values: pa.Array) -> pa.ListArray:
    return pa.ListArray.from_arrays(pa.array(_offsets(lengths)), values)


def _rows(parts: list[np.ndarray], dtype: type, width: int | None, arrow_type: pa.DataType) -> pa.ListArray:
    """Per-segment (n_i, width) (or (n_i,)) arrays -> list<fixed_size_list<.., width>> (or list<..>)."""
    flat = np.concatenate([np.ascontiguousarray(p, dtype).reshape(-1) for p in parts]) if parts else np.zeros(0, dtype)
    values: pa.Array = pa.array(flat, type=arrow_type)
    if width is not None:
        values = pa.FixedSizeListArray.from_arrays(values, width)
    return _nested([len(p) for p in parts], values)


def to_record_batch(segments: Sequence[Segment], splits: Sequence[str]) -> pa.RecordBatch:
    """Segments (already validated) -> one record batch of ``SCHEMA``, one row each, in order."""
    routes = [(seg.logged_route, *seg.alternative_routes) for seg in segments]
    all_routes = [r for rs in routes for r in rs]
    lane_ids = _rows([np.asarray(r.lane_ids) for r in all_routes], np.int64, None, pa.int64())
    polylines = _rows([np.asarray(r.polyline).reshape(-1, 2) for r in all_routes], np.float32, 2, pa.float32())
    columns: dict[str, pa.Array] = {
        "segment_id": pa.array([s.segment_id for s in segments], pa.string()),
        "split": pa.array(list(splits), pa.string()),
        "map_id": pa.array([s.map_id for s in segments], pa.string()),
        "run_id": pa.array([s.run_id for s in segments], pa.string()),
        "seed": pa.array([int(s.seed) for s in segments], pa.int64()),
        "start_step": pa.array([int(s.start_step) for s in segments], pa.int64()),
        "ego_index": pa.array([int(s.ego_index) for s in segments], pa.int32()),
        "num_agents": pa.array([s.agents.num_agents for s in segments], pa.int32()),
        "num_lights": pa.array([len(s.light_ids) for s in segments], pa.int32()),
        "num_routes": pa.array([len(r) for r in routes], pa.int32()),
        **{name: _rows([getattr(s.agents, name) for s in segments], np.float32, T, pa.float32())
           for name in STATE_FIELDS},
        "valid": _rows([s.agents.valid for s in segments], np.bool_, T, pa.bool_()),
        "agent_ids": _rows([s.agent_ids for s in segments], np.int64, None, pa.int64()),
        "agent_type": _rows([s.agent_type for s in segments], np.int8, None, pa.int8()),
        "fully_observed": _rows([s.fully_observed for s in segments], np.bool_, None, pa.bool_()),
        "light_ids": _rows([s.light_ids for s in segments], np.int64, None, pa.int64()),
        "light_states": _rows([s.light_states for s in segments], np.int8, T, pa.int8()),
        "route_lane_ids": _nested([len(r) for r in routes], lane_ids),
        "route_polylines": _nested([len(r) for r in routes], polylines),
        "meta": pa.array([json.dumps(s.meta, sort_keys=True, allow_nan=False) for s in segments], pa.string()),
    }
    return pa.RecordBatch.from_arrays([columns[f.name] for f in SCHEMA], schema=SCHEMA)


def check_table(table: pa.Table) -> str | None:
    """Why the rows break the format's invariants (list lengths vs counts, ego in range), or None."""
    if not table.schema.equals(SCHEMA):
        return f"schema differs from the format's: {table.schema}"
    na = table.column("num_agents").to_numpy()
    nl = table.column("num_lights").to_numpy()
    nr = table.column("num_routes").to_numpy()
    import pyarrow.compute as pc

    for name in (*STATE_FIELDS, "valid", "agent_ids", "agent_type", "fully_observed"):
        if not np.array_equal(pc.list_value_length(table.column(name)).to_numpy(), na):
            return f"column {name!r}: list lengths disagree with num_agents"
    for name in ("light_ids", "light_states"):
        if not np.array_equal(pc.list_value_length(table.column(name)).to_numpy(), nl):
            return f"column {name!r}: list lengths disagree with num_lights"
    for name in ("route_lane_ids", "route_polylines"):
        if not np.array_equal(pc.list_value_length(table.column(name)).to_numpy(), nr):
            return f"column {name!r}: list lengths disagree with num_routes"
    if np.any(nr < 1):
        return "a segment without its logged route"
    ego = table.column("ego_index").to_numpy()
    if np.any(ego < 0) or np.any(ego >= np.maximum(na, 1)):
        return "ego index outside its segment's agents"
    if any(c.null_count for c in table.columns):
        return "null values"
    return None
