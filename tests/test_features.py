"""Feature packing: scene-frame invariance, masks, nearest-first selection."""

import dataclasses

import numpy as np
import pytest

from core.data.episodes import EpisodeConfig, run_episode
from core.features import FeatureConfig, from_frame, pack_segment, to_frame
from core.maps import load_map
from core.maps.types import RoadMap


def transformed_map(m: RoadMap, angle: float, shift: np.ndarray) -> RoadMap:
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]])

    def tf(p):
        return p @ rot.T + shift

    lanes = {lid: dataclasses.replace(l, centerline=tf(l.centerline), left_bound=tf(l.left_bound),
                                      right_bound=tf(l.right_bound)) for lid, l in m.lanes.items()}
    stops = tuple(dataclasses.replace(sl, x=float(tf(np.array([sl.x, sl.y]))[0]),
                                      y=float(tf(np.array([sl.x, sl.y]))[1]), heading=sl.heading + angle)
                  for sl in m.stop_lines)
    return dataclasses.replace(m, map_id=m.map_id + f"_rot{angle:.2f}", lanes=lanes, stop_lines=stops)


def transformed_segment(seg, angle, shift):
    c, s = np.cos(angle), np.sin(angle)
    t = seg.agents
    x = c * t.x - s * t.y + shift[0]
    y = s * t.x + c * t.y + shift[1]
    agents = dataclasses.replace(t, x=x, y=y, heading=t.heading + angle)
    poly = seg.logged_route.polyline @ np.array([[c, -s], [s, c]]).T + shift
    return dataclasses.replace(seg, agents=agents, logged_route=dataclasses.replace(seg.logged_route, polyline=poly))


@pytest.fixture(scope="module")
def segment():
    segs = run_episode("synthetic_grid", 3, EpisodeConfig(num_agents=20, num_steps=160, egos_per_window=4))
    return max(segs, key=lambda s: s.fully_observed.sum())


def test_whole_scene_rotation_and_translation_leave_features_unchanged(segment):
    m = load_map("synthetic_grid")
    cfg = FeatureConfig()
    a = pack_segment(segment, m, cfg)
    angle, shift = 0.9, np.array([-350.0, 1234.0])
    b = pack_segment(transformed_segment(segment, angle, shift), transformed_map(m, angle, shift), cfg)
    for f in ("ego", "agents", "roadgraph", "lights", "route"):
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), atol=2e-3, err_msg=f)
        assert np.array_equal(getattr(a, f + "_mask"), getattr(b, f + "_mask")), f
    assert np.array_equal(a.agent_ids, b.agent_ids) and np.array_equal(a.light_ids, b.light_ids)


def test_scene_frame_round_trip_and_ego_at_origin(segment):
    f = pack_segment(segment, load_map("synthetic_grid"), FeatureConfig())
    assert np.allclose(f.ego[-1, :4], [0, 0, 1, 0], atol=1e-5)         # AV at the origin, facing +x
    pts = np.random.default_rng(0).normal(size=(20, 2)) * 50
    assert np.allclose(from_frame(to_frame(pts, f.frame), f.frame), pts)


def test_masks_padding_and_nearest_agents_first(segment):
    cfg = FeatureConfig(max_agents=4, roadgraph_points=50, roadgraph_corridor_m=0.0)
    f = pack_segment(segment, load_map("synthetic_grid"), cfg)
    assert f.agents.shape == (4, cfg.history, 7) and f.roadgraph.shape == (50, 7)
    assert np.all(f.agents[~f.agents_mask] == 0)
    d = np.hypot(f.agents[:, -1, 0], f.agents[:, -1, 1])[f.agents_mask[:, -1]]
    assert np.all(np.diff(d) >= -1e-4)                                   # nearest first
    rd = np.hypot(f.roadgraph[f.roadgraph_mask, 0], f.roadgraph[f.roadgraph_mask, 1])
    assert rd.max() <= cfg.roadgraph_radius_m
    assert np.allclose(np.hypot(f.route[f.route_mask, 2], f.route[f.route_mask, 3]), 1.0, atol=1e-4)
    # every packed agent is a real other agent, never the AV
    ego_id = int(segment.agent_ids[segment.ego_index])
    assert ego_id not in set(f.agent_ids[f.agent_ids >= 0].tolist())
    assert set(f.agent_ids[f.agent_ids >= 0].tolist()) <= set(segment.agent_ids.tolist())
    assert set(f.light_ids[f.lights_mask].tolist()) <= set(segment.light_ids.tolist())


def _brute_force_radius_selection(segment, road_map, cfg):
    """Reference for the radius-only packing: every map point within the radius, behind-the-AV points at
    twice their distance, the R smallest (ties do not matter for a set comparison away from the cut)."""
    from core.features import static_context

    ctx = static_context(road_map, cfg.roadgraph_step_m)
    f = pack_segment(segment, road_map, cfg)
    local = to_frame(ctx.xy, f.frame)
    d = np.hypot(*(ctx.xy - f.frame[:2]).T)
    score = np.where(local[:, 0] >= 0, d, 2 * d)
    score[d > cfg.roadgraph_radius_m] = np.inf
    return local, np.sort(score)[: cfg.roadgraph_points], f


def test_radius_packing_is_the_nearest_points_by_the_weighted_distance(segment):
    m = load_map("synthetic_grid")
    cfg = FeatureConfig(roadgraph_points=200, roadgraph_corridor_m=0.0)
    _, best, f = _brute_force_radius_selection(segment, m, cfg)
    packed = f.roadgraph[f.roadgraph_mask, :2].astype(np.float64)
    d = np.hypot(packed[:, 0], packed[:, 1])
    score = np.where(packed[:, 0] >= 0, d, 2 * d)
    np.testing.assert_allclose(np.sort(score), best[np.isfinite(best)], atol=2e-3)


@pytest.mark.parametrize("corridor_m", [0.0, 20.0])
def test_corridor_packing_covers_the_route_ahead(segment, corridor_m):
    """With the corridor, every route point ahead (up to the route group's reach) has a packed roadgraph
    point within 3 m, however far it is; the radius-only packing runs out. Half the budget stays nearest the AV."""
    from core.geometry import interpolate_polyline, polyline_arclength, project_to_polyline

    m = load_map("synthetic_grid")
    cfg = FeatureConfig(roadgraph_points=128, roadgraph_corridor_m=corridor_m)
    f = pack_segment(segment, m, cfg)
    poly = segment.logged_route.polyline
    s0 = project_to_polyline(f.frame[None, :2], poly)[0][0]
    s = np.arange(s0, min(polyline_arclength(poly)[-1], s0 + cfg.route_points * cfg.route_step_m), 5.0)
    route_local = to_frame(interpolate_polyline(poly, s)[0], f.frame)
    packed = f.roadgraph[f.roadgraph_mask, :2]
    gap = np.hypot(*(route_local[:, None] - packed[None]).transpose(2, 0, 1)).min(axis=1)
    assert f.roadgraph_mask.sum() == cfg.roadgraph_points
    if corridor_m:
        assert gap.max() <= 3.0, gap.max()
        _, best, _ = _brute_force_radius_selection(segment, m, dataclasses.replace(cfg, roadgraph_points=64))
        first = f.roadgraph[:64, :2].astype(np.float64)                    # the near half comes first
        d = np.hypot(first[:, 0], first[:, 1])
        np.testing.assert_allclose(np.sort(np.where(first[:, 0] >= 0, d, 2 * d)), best, atol=2e-3)
    else:
        assert gap.max() > 3.0                 # 128 points within the radius do not reach the route's end


def test_stored_configs_without_the_corridor_field_mean_the_legacy_packing():
    from core.features import feature_config_from_dict

    legacy = {k: v for k, v in dataclasses.asdict(FeatureConfig()).items() if k != "roadgraph_corridor_m"}
    assert feature_config_from_dict(legacy).roadgraph_corridor_m == 0.0       # models/runs made before it
    assert feature_config_from_dict(dataclasses.asdict(FeatureConfig())) == FeatureConfig()
    assert feature_config_from_dict({**legacy, "unknown_future_field": 1}).roadgraph_points == 512


def test_agent_corridor_packs_the_cars_down_the_route_the_radius_misses():
    """20 cars within 30 m of the AV and three beyond the 60 m radius: 90 m and 130 m down the route (in its
    lane) and 90 m ahead but 6 m beside it. With ``agent_corridor_m`` 2.5 the 12 nearest keep their slots,
    the 4 after them go to the cars within 2.5 m of the route ahead that those leave out (shapely distance,
    nearest along the route first) and the rest to the next nearest; with 0, the 16 nearest."""
    from shapely.geometry import LineString, Point

    from core.features import pack

    rng = np.random.default_rng(3)
    near = np.stack([rng.uniform(-30, 30, 20), rng.choice([-8.0, 8.0], 20) + rng.uniform(-1, 1, 20)], -1)
    far = np.array([[130.0, 0.3], [90.0, -0.5], [90.0, 6.0], [-80.0, 0.0]])
    xy = np.concatenate([near, far])
    n = len(xy)
    others = np.zeros((n, 11, 6))
    others[:, :, 0], others[:, :, 1], others[:, :, 3], others[:, :, 4], others[:, :, 5] = (
        xy[:, None, 0], xy[:, None, 1], 5.0, 4.5, 1.9)
    ego = np.zeros((11, 7))
    ego[:, 3], ego[:, 4], ego[:, 5], ego[:, 6] = 5.0, 4.5, 1.9, 1.0
    route = np.stack([np.linspace(-10, 200, 50), np.zeros(50)], -1)
    ids = np.arange(100, 100 + n)
    road_map = load_map("synthetic_grid")

    def packed(corridor_m):
        cfg = FeatureConfig(agent_corridor_m=corridor_m)
        f = pack(road_map, ego, others, np.ones((n, 11), bool), ids, np.zeros(0, np.int64), np.zeros(0, np.int64),
                 route, cfg)
        return f.agent_ids[f.agents_mask[:, -1]].tolist()

    order = np.argsort(np.hypot(xy[:, 0], xy[:, 1]), kind="stable")
    nearest = [int(ids[i]) for i in order if np.hypot(*xy[i]) <= 60.0]
    assert packed(0.0) == nearest[:16]
    ahead = LineString(route[route[:, 0] >= 0])
    corridor = sorted((i for i in range(n) if xy[i, 0] > 0 and ahead.distance(Point(xy[i])) <= 2.5),
                      key=lambda i: xy[i, 0])
    extra = [int(ids[i]) for i in corridor if int(ids[i]) not in nearest[:12]][:4]
    assert int(ids[20]) in extra and int(ids[21]) in extra and int(ids[22]) not in extra   # the far ones in lane
    assert packed(2.5) == (nearest[:12] + extra + [a for a in nearest[12:] if a not in extra])[:16]
