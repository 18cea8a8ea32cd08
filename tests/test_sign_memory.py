"""The service's stop-sign memory (``core.planning.sign_memory``): the lines the AV's history shows it has
stopped at and cleared, against the prior's own torch rule (``training.lead.sign_scan``) over the same
states, and left out of a real scene's packed signs."""

from __future__ import annotations

import numpy as np
import pytest

from core.planning.sign_memory import cleared_lines
from core.scene import DT_S

LENGTH, WIDTH = 4.6, 2.0
LINE_X = 30.0                         # a stop line across a straight route along +x


def _history(stand_steps: int, bumper_gap_m: float = 1.0, launch_steps: int = 0, accel: float = 1.0) -> np.ndarray:
    """(H, 7) rows: 20 steps braking from 4 m/s to a stop with the bumper ``bumper_gap_m`` (+ the prior's
    0.5 m) before the line, ``stand_steps`` standing, then ``launch_steps`` accelerating at ``accel``."""
    stop_x = LINE_X - bumper_gap_m - 0.5 * LENGTH - 0.5
    v_brake = np.linspace(4.0, 0.0, 21)[1:]
    xs = [stop_x - np.sum(v_brake) * DT_S]
    vs = [4.0]
    for v in v_brake:
        xs.append(xs[-1] + v * DT_S)
        vs.append(v)
    xs[-1], vs[-1] = stop_x, 0.0
    for _ in range(stand_steps):
        xs.append(stop_x)
        vs.append(0.0)
    for _ in range(launch_steps):
        vs.append(vs[-1] + accel * DT_S)
        xs.append(xs[-1] + vs[-1] * DT_S)
    n = len(xs)
    return np.stack([np.array(xs), np.zeros(n), np.zeros(n), np.array(vs), np.full(n, LENGTH), np.full(n, WIDTH),
                     np.ones(n)], -1)


def _route(start_x: float = -50.0) -> np.ndarray:
    return np.stack([np.arange(start_x, 120.0, 2.0), np.zeros(len(np.arange(start_x, 120.0, 2.0)))], -1)


LINES_XY = np.array([[LINE_X, 0.0], [LINE_X, 3.5], [LINE_X + 40.0, 0.0]])    # ahead, the next lane, further on
LINES_DIR = np.array([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]])


def _torch_cleared(hist: np.ndarray, route: np.ndarray) -> np.ndarray:
    """The prior's sign_scan over the same states (scene frame = map frame here): per line, cleared."""
    import torch

    from training.lead import NO_SIGN_CLEARED, initial_sign_state, sign_lines, sign_scan
    from training.route_frame import route_state

    f = torch.float32
    xy = torch.tensor(route, dtype=f)
    dirs = torch.diff(xy, dim=0)
    dirs = torch.cat([dirs, dirs[-1:]]) / dirs.norm(dim=-1, keepdim=True).mean()
    rt = (xy.view(1, 1, 1, -1, 2), dirs.view(1, 1, 1, -1, 2), torch.ones(1, 1, 1, len(xy), dtype=torch.bool))
    pose = torch.tensor(hist[:, [0, 1, 2]], dtype=f).view(1, 1, -1, 3)
    av = route_state(pose, *rt)
    signs = torch.tensor(np.concatenate([LINES_XY, LINES_DIR], -1), dtype=f).view(1, 1, 1, -1, 4)
    lines = sign_lines(av, torch.tensor([LENGTH], dtype=f), rt, signs, torch.ones(1, 1, 1, len(LINES_XY),
                                                                                  dtype=torch.bool))
    dx = np.diff(hist[:, 0]) * np.cos(hist[:-1, 2]) + np.diff(hist[:, 1]) * np.sin(hist[:-1, 2])
    speed = torch.tensor(np.r_[hist[0, 3], dx / DT_S], dtype=f).view(1, 1, -1)
    _, state = sign_scan(lines, speed, initial_sign_state(torch.zeros(1, 1)))
    cleared = float(state[0, 0, 1])
    if cleared == NO_SIGN_CLEARED:
        return np.zeros(len(LINES_XY), bool)
    along = lines.along[0, 0, -1].numpy()
    return lines.on[0, 0].any(0).numpy() & (along <= cleared + 0.1)


@pytest.mark.parametrize("stand,gap,launch", [(10, 1.0, 0), (14, 1.0, 0), (15, 1.0, 0), (16, 1.0, 0), (30, 1.0, 0),
                                              (20, 1.0, 30), (20, 3.0, 0), (20, 1.9, 10), (8, 1.0, 20)])
def test_the_cleared_lines_are_the_priors(stand, gap, launch):
    """The same states through both rules: the same lines cleared (including just short of the second of
    standing, and too far from the line to count)."""
    hist = _history(stand, gap, launch)
    route = _route()
    mine = cleared_lines(hist, LINES_XY, LINES_DIR, route)
    assert mine.tolist() == _torch_cleared(hist, route).tolist()


def test_a_second_standing_clears_the_line_ahead_only():
    route = _route()
    assert cleared_lines(_history(16), LINES_XY, LINES_DIR, route).tolist() == [True, False, False]
    assert not cleared_lines(_history(12), LINES_XY, LINES_DIR, route).any()          # 0.8 s: not yet
    assert not cleared_lines(_history(30, bumper_gap_m=4.0), LINES_XY, LINES_DIR, route).any()   # short of it
    # and stays cleared while the AV drives off past it
    assert cleared_lines(_history(16, launch_steps=40), LINES_XY, LINES_DIR, route).tolist() == [True, False, False]


def test_a_route_that_starts_where_the_av_is_now():
    """A served route begins at the AV's current pose: the history lies behind its start and must still be
    read along it (the route is continued backwards), not all at its first point."""
    hist = _history(16, launch_steps=12)
    route = _route(start_x=float(hist[-1, 0]))
    assert cleared_lines(hist, LINES_XY, LINES_DIR, route).tolist() == [True, False, False]
    assert not cleared_lines(_history(12, launch_steps=12), LINES_XY, LINES_DIR, _route(float(hist[-1, 0]))).any()


def test_an_invalid_row_resets_the_still_time():
    hist = _history(16)
    hist[-8, 6] = 0.0
    assert not cleared_lines(hist, LINES_XY, LINES_DIR, _route()).any()


def test_a_real_scene_packs_no_cleared_line():
    """On a real map's stop line: the service's packing leaves the line out once the history shows the
    AV stood 1 s at it, and keeps it before."""
    import json
    from pathlib import Path

    from core.features import feature_config_from_dict, pack, static_context
    from core.maps import load_map
    from service.planning.pipeline import without_cleared_signs

    root = Path(__file__).resolve().parents[1]
    manifest = json.loads((root / "models" / "default" / "manifest.json").read_text())
    config = feature_config_from_dict(manifest["feature_config"])
    assert config.max_signs > 0
    road_map = load_map("carla_Town07")
    ctx = static_context(road_map, config.roadgraph_step_m)
    line, d = ctx.sign_xy[0], ctx.sign_dir[0]
    h = float(np.arctan2(d[1], d[0]))

    def scene(stand: int):
        local = _history(stand)
        s = local[:, 0] - LINE_X                       # along the line's direction, 0 at the line
        hist = local.copy()
        hist[:, 0], hist[:, 1], hist[:, 2] = line[0] + s * d[0], line[1] + s * d[1], h
        route = line + np.arange(-60.0, 60.0, 2.0)[:, None] * d
        empty = np.zeros((0, 11, 6))
        packed = pack(road_map, hist, empty, np.zeros((0, 11), bool), np.zeros(0, np.int64), np.zeros(0, np.int64),
                      np.zeros(0, np.int64), route, config)
        return packed, without_cleared_signs(packed, hist, route)

    before, kept = scene(10)
    assert before.signs_mask.any() and np.array_equal(kept.signs_mask, before.signs_mask)
    before, after = scene(20)
    dropped = before.signs_mask & ~after.signs_mask
    assert dropped.sum() >= 1 and not (after.signs_mask & ~before.signs_mask).any()
    # the dropped line is the one the AV stood at: at the AV's bumper + 1 m (+ 0.5 m), straight ahead
    ahead = before.signs[dropped]
    assert np.allclose(ahead[:, 0], 1.0 + 0.5 * LENGTH + 0.5, atol=0.05) and np.allclose(ahead[:, 1], 0.0, atol=0.05)
    assert not after.signs[dropped].any()
