"""Load-test client for ``POST /plan`` that also judges the answers (``planner loadtest``).

It replays real test-set snapshots (``core.data.test_sets.select`` + ``service.snapshot.plan_request_from_segment``)
against one service, or the same snapshots against two targets side by side, with an async httpx client. A
target is a service and optionally one of its models (``model``: sent as ``options.model``; every answer
must name it, else it counts as ``wrong_model``), so two models can be compared on two services or on one
service that serves both (``PLANNER_MODELS``). It reports

* load: offered and achieved request rates, latency p50/p90/p99 (ms), errors by HTTP status (or transport
  error), the server's own per-stage ``timing_ms``;
* trajectories, per snapshot (its first successful answer): the selected plan against the logged expert
  (ADE/FDE at 1, 3 and 6 s), the fraction of valid candidates, the fallback rate, the diversity of the
  sampled candidates (mean pairwise distance of their final points), and, replaying the logged scene (every
  other agent on its log, ``core.metrics.checks`` with the segment's boxes and a ``LaneIndex`` of the map),
  whether the selected plan collides or leaves the road. The service verifies against constant-velocity
  extrapolations; the replay checks against what the other agents really did.

Two load models: closed loop (``rate_hz=None``: ``concurrency`` clients, each sends its next request when its
answer arrives; offered rate = requests sent / duration) and open loop (``rate_hz``: requests scheduled at a
fixed rate, at most ``concurrency`` in flight; latency counts from the *scheduled* send time, so a server
that falls behind shows it instead of hiding it by slowing the client down).

numpy, httpx and core only: nothing here imports torch.
"""

from __future__ import annotations

from service.loadtest_client import (
    LoadResult,
    Sample,
    Snapshot,
    load_snapshots,
    run_load,
    served_maps,
    summarize_answer,
    with_model,
)
from service.loadtest_quality import ADE_HORIZONS_S, expert_errors, mean_pairwise_distance, replay_checks
from service.loadtest_quality import snapshot_quality as snapshot_quality
from service.loadtest_report import PERCENTILES as PERCENTILES
from service.loadtest_report import QUALITY_ROWS as QUALITY_ROWS
from service.loadtest_report import (
    build_report,
    latency_stats,
    load_summary,
    pool_quality,
    render_markdown,
    write_report,
)
from service.loadtest_report import first_answers as first_answers

__all__ = [
    "ADE_HORIZONS_S", "LoadResult", "Sample", "Snapshot", "build_report", "expert_errors", "latency_stats",
    "load_snapshots", "load_summary", "mean_pairwise_distance", "pool_quality", "render_markdown", "replay_checks",
    "run_load", "served_maps", "summarize_answer", "with_model", "write_report",
]
