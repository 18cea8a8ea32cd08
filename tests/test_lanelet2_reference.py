"""Our lane topology and distance routing against Lanelet2's own RoutingGraph on the real CARLA towns.

What is compared, and why it is honest:

* Lanelet2's graph is reversed on these files (bounds run against traffic), so its ``following(l)`` is our
  ``predecessors(l)`` and a true-direction route A -> B is Lanelet2's ``shortestPath(B, A)`` reversed
  (``core.maps.lanelet_loader.lanelet2_route_lane_ids``).
* Offsets. Lane waypoints sit at s = i L / k, i < k, so lane A's first waypoint is A's start and lane B's
  last waypoint lies one step L_B / k short of B's end; every edge is one step long (plus the sub-0.1 m
  gap to a successor's start). Our distance to B's last waypoint plus ``L_B - s(last)`` is therefore the
  summed centerline length of the lanes on the route (+ gaps): the same quantity as
  ``lanelet2_route_length_m`` (A's start to B's end). Forgetting that last step (or stopping at B's
  first waypoint without adding B's whole length) is off by one step or one lane length, above the
  tolerances below (checked: dropping the step fails Town01 and Town10HD).
* Metric. Lanelet2's distance cost sums sampled *left-bound* lengths (``approximatedLength2d``), not
  centerline lengths, so where two lane sequences are nearly equally long it may pick the one with the
  longer centerline. Such a pair must still be explained: Lanelet2's sequence is then no longer than ours
  in Lanelet2's own metric. What must never happen is our route being longer than a lane sequence
  Lanelet2 found (a missing link or a wrong cost on our side), or the two disagreeing on reachability.
* Zero-length lanelets (all points equal; Town07 has three: 11507, 11514, 21480) are connectors in
  Lanelet2 (which even links each to itself); our loader drops them and links across them directly
  (gap 0), so routes through them compare like any other (they add 0 m). They are never drawn as
  endpoints.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from core.maps.fetch import TOWNS, default_cache_dir
from core.maps.topology import LINK_TOLERANCE_M

pytestmark = [pytest.mark.maps, pytest.mark.slow]

SEED = 20240607
PAIRS_PER_TOWN = 300
MIN_COMPARED_PAIRS = 100        # pairs reachable in both, per town
SPACING_M = 2.0
SAME_SEQUENCE_TOL_M = LINK_TOLERANCE_M   # identical lane sequences differ only by link gaps (< 0.1 m)
NOT_LONGER_TOL_M = LINK_TOLERANCE_M      # ours may exceed a Lanelet2 route only by link gaps
METRIC_TOL_M = 0.5              # Lanelet2's bound-sampled metric vs centerline lengths on near-ties
MIN_WITHIN_SPACING = 0.90       # fraction of compared pairs agreeing within SPACING_M
MIN_TOPOLOGY_AGREEMENT = 0.95
DEGENERATE_M = 1e-3


def _town_dir(town: str) -> Path:
    return Path(default_cache_dir()) / town


@pytest.fixture(scope="module", params=TOWNS)
def town(request):
    """Everything one town's checks need, built once: maps, graphs, and the sampled route comparisons."""
    import lanelet2

    from core.maps import load_map
    from core.maps.lanelet_loader import lanelet2_route_lane_ids, lanelet2_routing_graph
    from core.routing import GraphConfig, LaneGraph, Router

    name = request.param
    road_map = load_map(name)
    graph = LaneGraph(road_map, GraphConfig(spacing_m=SPACING_M, lane_changes=True))
    router = Router(graph, cost="distance", lane_changes=False)
    lmap, lgraph = lanelet2_routing_graph(_town_dir(name))
    layer = lmap.laneletLayer
    cl_len = {int(ll.id): lanelet2.geometry.length2d(ll) for ll in layer}
    bound_len = {int(ll.id): lanelet2.geometry.approximatedLength2d(ll) for ll in layer}

    lane_ids = np.array(sorted(l.id for l in road_map.lanes.values() if l.length_m > DEGENERATE_M))
    rng = np.random.default_rng(SEED)
    rows = []
    for a, b in rng.choice(lane_ids, size=(PAIRS_PER_TOWN, 2)).tolist():
        s = int(graph.lane_nodes(a)[0])
        t = int(graph.lane_nodes(b)[-1])
        cost, path, _ = router.shortest_path(s, t)
        ours_m = float(cost + road_map.lanes[b].length_m - graph.s[t]) if np.isfinite(cost) else None
        our_seq: list[int] = []
        for lid in graph.lane[path].tolist():
            if not our_seq or our_seq[-1] != lid:
                our_seq.append(lid)
        ll_seq = lanelet2_route_lane_ids(lmap, lgraph, a, b)
        rows.append(
            {
                "pair": (a, b),
                "ours_m": ours_m,
                "our_seq": our_seq,
                "ll_seq": ll_seq,
                "ll_m": None if ll_seq is None else float(sum(cl_len[i] for i in ll_seq)),
            }
        )
    return {
        "name": name, "road_map": road_map, "graph": graph, "router": router, "lmap": lmap,
        "lgraph": lgraph, "bound_len": bound_len, "cl_len": cl_len, "rows": rows,
    }


def test_route_length_helper_matches_lane_sequence(town):
    """``lanelet2_route_length_m`` is the centerline length of the true-direction sequence, end lanes in
    full, and that sequence starts at ``from`` and ends at ``to`` (the reversal is undone)."""
    from core.maps.lanelet_loader import lanelet2_route_length_m

    checked = 0
    for row in town["rows"][:30]:
        a, b = row["pair"]
        got = lanelet2_route_length_m(town["lmap"], town["lgraph"], a, b)
        if row["ll_seq"] is None:
            assert got is None
            continue
        assert row["ll_seq"][0] == a and row["ll_seq"][-1] == b
        assert got == pytest.approx(row["ll_m"], abs=1e-9)
        lanes = town["road_map"].lanes
        # dropped lanes are exactly the zero-length ones
        assert all(i in lanes or town["cl_len"][i] < DEGENERATE_M for i in row["ll_seq"])
        ours_len = sum(lanes[i].length_m for i in row["ll_seq"] if i in lanes)
        assert got == pytest.approx(ours_len, abs=1e-6), "our lane lengths must equal Lanelet2's length2d"
        checked += 1
    assert checked > 0


def _missing_links(road_map, seq: list[int]) -> list[tuple[int, int]]:
    return [(x, y) for x, y in itertools.pairwise(seq) if y not in road_map.lanes[x].successors]


def test_reachability_agrees_with_lanelet2(town):
    rows = town["rows"]
    mismatched = [
        (r["pair"], "ours" if r["ours_m"] is not None else "lanelet2")
        for r in rows
        if (r["ours_m"] is None) != (r["ll_seq"] is None)
    ]
    lacking = sorted(
        {l for r in rows if r["ours_m"] is None and r["ll_seq"] for l in _missing_links(town["road_map"], r["ll_seq"])}
    )
    assert not mismatched, (
        f"{town['name']}: {len(mismatched)} of {len(rows)} lane pairs disagree on reachability "
        f"(pair, who reaches): {mismatched[:10]}; Lanelet2 links on its routes that we lack: {lacking}"
    )


def test_route_lengths_agree_with_lanelet2(town):
    """Distance routes from A's start to B's end: ours never longer than Lanelet2's, equal when the lane
    sequences coincide, within the waypoint spacing for most pairs, and every larger gap explained by
    Lanelet2's bound-length metric."""
    name, bound_len = town["name"], town["bound_len"]
    compared = [r for r in town["rows"] if r["ours_m"] is not None and r["ll_seq"] is not None]
    assert len(compared) >= MIN_COMPARED_PAIRS, f"{name}: only {len(compared)} pairs reachable in both"

    longer, same_seq_off, unexplained, within = [], [], [], 0
    for r in compared:
        d = r["ours_m"] - r["ll_m"]
        within += abs(d) <= SPACING_M
        if d > NOT_LONGER_TOL_M:
            longer.append((r["pair"], round(d, 3), _missing_links(town["road_map"], r["ll_seq"])))
        if r["our_seq"] == r["ll_seq"] and abs(d) > SAME_SEQUENCE_TOL_M:
            same_seq_off.append((r["pair"], round(d, 3)))
        if d < -SPACING_M:
            ll_metric = sum(bound_len[i] for i in r["ll_seq"])
            our_metric = sum(bound_len[i] for i in r["our_seq"])
            if ll_metric > our_metric + METRIC_TOL_M:
                unexplained.append((r["pair"], round(d, 3), round(ll_metric - our_metric, 3)))
    n = len(compared)
    summary = (
        f"{name}: {n} pairs reachable in both; {within} ({within / n:.1%}) agree within {SPACING_M} m; "
        f"{len(longer)} where ours is longer than Lanelet2's route; {len(same_seq_off)} with the same lane "
        f"sequence but different lengths; {len(unexplained)} larger gaps not explained by Lanelet2's metric"
    )
    missing = sorted({l for *_, links in longer for l in links})
    assert not longer, (
        f"{summary}. Ours longer (pair, m, Lanelet2 links we lack): {longer[:6]}; all links we lack: {missing}"
    )
    assert not same_seq_off, f"{summary}. Same sequence, length off (pair, m): {same_seq_off[:10]}"
    assert not unexplained, f"{summary}. Unexplained (pair, m, metric excess m): {unexplained[:10]}"
    assert within / n >= MIN_WITHIN_SPACING, summary


def test_lanelet2_following_is_reverse_of_our_successors(town):
    road_map, lmap, lgraph = town["road_map"], town["lmap"], town["lgraph"]
    ours = {(a, b) for a, lane in road_map.lanes.items() for b in lane.successors}
    # following(l) lists what really precedes l: (f, l) is a true-direction successor pair.
    theirs = {(int(f.id), int(ll.id)) for ll in lmap.laneletLayer for f in lgraph.following(ll, False)}
    both = ours & theirs
    union = ours | theirs
    agreement = len(both) / len(union)
    assert agreement >= MIN_TOPOLOGY_AGREEMENT, (
        f"{town['name']}: {len(both)} of {len(union)} successor pairs ({agreement:.1%}) agree; "
        f"ours only: {sorted(ours - theirs)[:8]}; Lanelet2 only: {sorted(theirs - ours)[:8]}"
    )
    # The reversal itself: Lanelet2 read forwards would agree with almost nothing.
    forwards = {(b, a) for a, b in theirs}
    assert len(ours & forwards) <= 0.05 * len(ours), f"{town['name']}: Lanelet2 is not reversed here"


def test_every_topology_difference_is_explained(town):
    """Stricter than the rate above: our extra links may only skip a sub-tolerance lanelet that
    Lanelet2 keeps (x -> y -> z with y shorter than LINK_TOLERANCE_M gives us x -> z too), and Lanelet2's
    extra links may only touch zero-length lanelets. Anything else is a topology error on one side."""
    road_map, lmap, lgraph, cl_len = town["road_map"], town["lmap"], town["lgraph"], town["cl_len"]
    ours = {(a, b) for a, lane in road_map.lanes.items() for b in lane.successors}
    theirs = {(int(f.id), int(ll.id)) for ll in lmap.laneletLayer for f in lgraph.following(ll, False)}
    their_succ: dict[int, set[int]] = {}
    for x, y in theirs:
        their_succ.setdefault(x, set()).add(y)
    bad_ours = [
        (x, z) for x, z in sorted(ours - theirs)
        if not any(cl_len[y] < LINK_TOLERANCE_M and z in their_succ.get(y, ()) for y in their_succ.get(x, ()))
    ]
    bad_theirs = [
        (x, y) for x, y in sorted(theirs - ours) if min(cl_len[x], cl_len[y]) > DEGENERATE_M
    ]
    assert not bad_ours and not bad_theirs, (
        f"{town['name']}: unexplained successor pairs only we have: {bad_ours[:8]}; "
        f"only Lanelet2 has: {bad_theirs[:8]}"
    )
