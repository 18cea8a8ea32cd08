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
    cfg = FeatureConfig(max_agents=4, roadgraph_points=50)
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
