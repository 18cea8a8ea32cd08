"""core.render's segment figures: the AV drawn where it is, lights in their state's colour, failure marks
only with failures, a GIF that moves, and ``planner render`` as a subprocess.

The dataset is generated here on the synthetic grid (no CARLA maps needed): 2 runs, 8 segments.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from core.data import DatasetReader
from core.data.episodes import EpisodeConfig
from core.data.generate import GenConfig, generate
from core.render import (
    AV_COLOR,
    BACKGROUND,
    FAILURE_COLOR,
    INTERSECTION_FACE,
    LANE_FACE,
    LIGHT_STATE_COLORS,
    first_failures,
    render_segment,
    render_segment_gif,
)
from core.scene import CURRENT_STEP, LIGHT_GREEN, LIGHT_RED, Segment

REPO = Path(__file__).resolve().parents[1]


def color_mask(img: np.ndarray, hex_color: str, tol: float = 4 / 255) -> np.ndarray:
    rgb = np.array([int(hex_color[i:i + 2], 16) / 255 for i in (1, 3, 5)])
    return np.all(np.abs(img[..., :3] - rgb) <= tol, axis=-1)


def read_png(path: Path) -> np.ndarray:
    import matplotlib.image

    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = matplotlib.image.imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4)
    return img


def map_area(img: np.ndarray) -> tuple[int, int, int, int]:
    """(top, bottom, left, right) pixel bounds of the map axes: the rows and columns mostly in the map's
    surface colours (the background between roads and the lane faces; elsewhere only a stray antialiased
    pixel of text or legend comes close)."""
    surface = color_mask(img, BACKGROUND) | color_mask(img, LANE_FACE) | color_mask(img, INTERSECTION_FACE)
    rows = np.flatnonzero(surface.mean(axis=1) > 0.3)
    cols = np.flatnonzero(surface.mean(axis=0) > 0.3)
    return int(rows.min()), int(rows.max()), int(cols.min()), int(cols.max())


def to_pixel(img: np.ndarray, view, xy) -> tuple[float, float]:
    """(row, col) of map point ``xy`` in a figure of ``view`` = (xmin, ymin, xmax, ymax)."""
    top, bottom, left, right = map_area(img)
    col = left + (xy[0] - view[0]) / (view[2] - view[0]) * (right - left)
    row = top + (view[3] - xy[1]) / (view[3] - view[1]) * (bottom - top)       # image rows run down, y up
    return row, col


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("render_ds")
    generate(GenConfig("tiny", {"synthetic_grid": 2}, EpisodeConfig(num_steps=160, egos_per_window=2,
                                                                     window_stride=9), density=(8, 10)),
             root, workers=1)
    return root


@pytest.fixture(scope="module")
def segment(dataset) -> Segment:
    reader = DatasetReader(dataset)
    assert len(reader) > 1
    return reader[0]


def drifting_rollout(segment: Segment, lateral_m: float = 25.0) -> Segment:
    """The log with the AV sliding sideways (to its left) from the current step on: off the road."""
    ag = segment.agents
    e = segment.ego_index
    drift = np.zeros(ag.num_steps)
    drift[CURRENT_STEP:] = np.linspace(0.0, lateral_m, ag.num_steps - CURRENT_STEP)
    x, y = ag.x.copy(), ag.y.copy()
    x[e] -= np.sin(ag.heading[e]) * drift
    y[e] += np.cos(ag.heading[e]) * drift
    return dataclasses.replace(segment, agents=dataclasses.replace(ag, x=x, y=y))


@pytest.mark.parametrize("step", [CURRENT_STEP, 150])
def test_av_pixels_are_where_the_av_is(segment, tmp_path, step):
    """The AV's face colour is drawn around the AV's map position at ``step`` (and nowhere else in the map)."""
    e = segment.ego_index
    av = np.array([segment.agents.x[e, step], segment.agents.y[e, step]])
    # A fixed view off-centre from the AV, so a flipped or shifted axis would put the AV elsewhere.
    c = av + np.array([12.0, -9.0])
    view = (c[0] - 40.0, c[1] - 40.0, c[0] + 40.0, c[1] + 40.0)
    img = read_png(render_segment(segment, tmp_path / "seg.png", step=step, view=view, dpi=100))
    top, bottom, left, right = map_area(img)
    assert bottom - top > 400 and right - left > 400
    mask = color_mask(img, AV_COLOR)
    mask[:top] = mask[bottom + 1:] = False               # the legend's AV patch is outside the map
    mask[:, :left] = mask[:, right + 1:] = False
    rows, cols = np.nonzero(mask)
    # A 4.5 m x 2 m box at ~9 px/m: several hundred pixels.
    assert len(rows) > 100, len(rows)
    row, col = to_pixel(img, view, av)
    px_per_m = (right - left) / 80.0
    assert abs(np.mean(rows) - row) < 1.5 * px_per_m, (np.mean(rows), row)
    assert abs(np.mean(cols) - col) < 1.5 * px_per_m, (np.mean(cols), col)
    assert np.max(np.hypot(rows - row, cols - col)) < 4.0 * px_per_m       # no AV colour away from the AV


def test_light_markers_take_the_state_at_the_step(segment, tmp_path):
    ids = segment.light_ids
    assert len(ids)
    states = np.full_like(segment.light_states, LIGHT_RED)
    states[:, 60:] = LIGHT_GREEN
    seg = dataclasses.replace(segment, light_states=states)
    # The whole grid, so every light is in view.
    view = (-40.0, -40.0, 400.0, 400.0)
    red = read_png(render_segment(seg, tmp_path / "red.png", step=30, view=view, dpi=80))
    green = read_png(render_segment(seg, tmp_path / "green.png", step=90, view=view, dpi=80))
    r, g = LIGHT_STATE_COLORS[LIGHT_RED], LIGHT_STATE_COLORS[LIGHT_GREEN]
    # Legend entries show both colours; the 48 lights add far more pixels than the legend's two swatches.
    assert color_mask(red, r).sum() > 3 * color_mask(green, r).sum() > 0
    assert color_mask(green, g).sum() > 3 * color_mask(red, g).sum() > 0


def test_failures_are_marked_only_when_there_are_failures(segment, tmp_path):
    from core.evaluation import _map_context
    from core.metrics.closed_loop import segment_checks

    graph, index = _map_context(segment.map_id)
    rollout = drifting_rollout(segment)
    checks = segment_checks(rollout, segment, graph, index)
    failures = first_failures(checks, segment.agents.num_steps)
    kinds = {k for k, _, _ in failures}
    assert {"off-road", "route failure"} <= kinds, failures
    for kind, step, xy in failures:
        assert CURRENT_STEP <= step < segment.agents.num_steps
        e = segment.ego_index
        assert np.allclose(xy, [rollout.agents.x[e, step], rollout.agents.y[e, step]], atol=1e-3), kind
    # The log itself passes every check: no marks, and the same figure with the rollout has them.
    clean = read_png(render_segment(segment, tmp_path / "clean.png", rollout=segment, dpi=80))
    failed = read_png(render_segment(segment, tmp_path / "failed.png", rollout=rollout, dpi=80))
    assert color_mask(clean, FAILURE_COLOR).sum() == 0
    assert color_mask(failed, FAILURE_COLOR).sum() > 50
    # Given checks are used as they are (here: the rollout's, drawn over the log).
    given = read_png(render_segment(segment, tmp_path / "given.png", checks=checks, dpi=80))
    assert color_mask(given, FAILURE_COLOR).sum() > 50


def test_step_out_of_range_is_refused(segment, tmp_path):
    with pytest.raises(ValueError, match="step must be in"):
        render_segment(segment, tmp_path / "x.png", step=segment.agents.num_steps)


def test_gif_has_moving_frames(segment, tmp_path):
    from PIL import Image

    out = render_segment_gif(segment, tmp_path / "seg.gif", every=10, dpi=50)
    assert out.read_bytes()[:6] in (b"GIF87a", b"GIF89a")
    with Image.open(out) as im:
        n_frames = getattr(im, "n_frames", 1)
        assert n_frames == len(range(0, segment.agents.num_steps, 10)) > 1
        im.seek(0)
        first = np.asarray(im.convert("RGB"))
        im.seek(n_frames - 1)
        last = np.asarray(im.convert("RGB"))
    assert first.shape == last.shape
    assert np.any(first != last)          # the agents (and the time text) moved


def planner(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cli.main", "render", *args], capture_output=True, text=True,
                          cwd=REPO, timeout=300, env=os.environ.copy())


def test_cli_render(dataset, segment, tmp_path):
    out = tmp_path / "seg.png"
    proc = planner("--data", str(dataset), "--segment", segment.segment_id, "--out", str(out), "--gif",
                   "--every", "50", "--checks")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == [str(out), str(out.with_suffix(".gif"))]
    read_png(out)
    assert out.with_suffix(".gif").read_bytes()[:3] == b"GIF"
    # A global index works too.
    by_index = tmp_path / "one.png"
    proc = planner("--data", str(dataset), "--segment", "1", "--out", str(by_index), "--step", "0")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == str(by_index)
    read_png(by_index)


def test_cli_unknown_segment_exits_2(dataset, segment, tmp_path):
    n = len(DatasetReader(dataset))
    proc = planner("--data", str(dataset), "--segment", "no-such-segment", "--out", str(tmp_path / "x.png"))
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr
    assert "unknown segment 'no-such-segment'" in proc.stderr
    assert f"{n} segments" in proc.stderr and segment.segment_id in proc.stderr
    assert not (tmp_path / "x.png").exists()
