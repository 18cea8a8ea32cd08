"""The vectorised scripted world (``core.sim.world`` + ``core.sim.packed``) against its per-agent form
(``tests/sim_reference.py``, the code before it was vectorised): bit-equal on real town episodes (the data
generator's world: datasets must not change) and on reactive take-overs (``planner eval --agents scripted``)."""

import dataclasses

import numpy as np
import pytest

import core.sim.reactive as reactive
import core.sim.scenario as scenario
from core.data.episodes import EpisodeConfig, _spawn, episode_scenario
from core.data.generate import generate
from core.data.reader import DatasetReader
from core.data.test_sets import interactive_agents
from core.geometry import project_to_polyline
from core.sim.packed import PackedPaths
from core.sim.paths import AgentPath
from core.sim.reactive import ReactiveAgents, project, react_to

from .conftest import tiny_gen_config
from .sim_reference import ReferenceSimulator
from .test_reactive import _braking

STATE = ("s", "wait_s", "stop_sign_cleared", "stopping_for", "yielded")


def _path(rng: np.random.Generator, n: int) -> AgentPath:
    xy = np.cumsum(rng.normal(0.0, 1.0, (n, 2)) + np.array([1.0, 0.2]), axis=0)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    uh = np.unwrap(np.arctan2(*np.gradient(xy, axis=0).T[::-1]))
    return AgentPath(xy=xy, s=s, heading=np.angle(np.exp(1j * uh)), curvature=rng.random(n), lane=np.zeros(n),
                     stops=np.zeros(0), stop_light=np.zeros(0, np.int64), heading_unwrapped=uh)


def test_packed_path_lookups_equal_each_paths_own_interp():
    rng = np.random.default_rng(5)
    paths = [_path(rng, int(m)) if m else None for m in rng.integers(0, 400, 30)]
    packed = PackedPaths(paths)
    rows = np.array([r for r, p in enumerate(paths) if p is not None])
    for _ in range(20):
        s = np.empty((len(rows), 61))
        for k, r in enumerate(rows):
            path = paths[r]
            assert path is not None
            # arbitrary points, the path's own knots (np.interp's exact branch) and both ends and beyond
            s[k] = np.concatenate([rng.uniform(-5, path.length_m + 5, 40), rng.choice(path.s, 17),
                                   [0.0, path.length_m, -1.0, path.length_m + 1.0]])
        xy, h = packed.at(rows, s)
        for k, r in enumerate(rows):
            path = paths[r]
            assert path is not None
            want_xy, want_h = path.at(s[k])
            assert np.array_equal(xy[k], want_xy) and np.array_equal(h[k], want_h)


def test_compiled_projection_equals_project_to_polyline():
    rng = np.random.default_rng(9)
    for _ in range(40):
        line = _path(rng, int(rng.integers(2, 300))).xy
        if rng.random() < 0.2:
            line = np.vstack([line[:5], line[4:]])              # a zero-length segment: the 1e-12 floor
        pts = np.vstack([line[rng.integers(0, len(line), 10)],   # on vertices, on and beside the line
                         line[rng.integers(0, len(line), 50)] + rng.normal(0.0, 2.0, (50, 2)),
                         rng.uniform(line.min(0) - 20, line.max(0) + 20, (40, 2))])
        s, d = project(pts, line)
        want_s, want_d = project_to_polyline(pts, line)
        assert np.array_equal(s, want_s) and np.array_equal(d, want_d)


def _run_both(monkeypatch, module, build):
    """Build the world twice (the second with the reference simulator in ``module``) and step both."""
    new = build()
    monkeypatch.setattr(module, "Simulator", ReferenceSimulator)
    ref = build()
    monkeypatch.undo()
    return new, ref


@pytest.mark.maps
@pytest.mark.slow
@pytest.mark.parametrize("map_id,seed", [("carla_Town03", 7), ("carla_Town07", 2), ("carla_Town04", 11)])
def test_town_episode_is_bit_equal_to_the_per_agent_world(monkeypatch, map_id, seed):
    """Dense traffic for 15 s on a town with lights, stop and yield signs, every agent scripted (gen-data)."""
    config = EpisodeConfig(num_agents=36, num_steps=225)
    new, ref = _run_both(monkeypatch, scenario, lambda: _spawn(map_id, seed, config)[0].sim)
    assert type(ref) is ReferenceSimulator and type(new) is not ReferenceSimulator
    seen = {"stopped for a light": False, "stop sign cleared": False, "yielded": False}
    for _ in range(config.num_steps):
        new.step()
        ref.step()
        for f in STATE:
            assert np.array_equal(getattr(new, f), getattr(ref, f), equal_nan=True), f
        seen["stopped for a light"] |= bool(np.isfinite(ref.stopping_for).any())
        seen["stop sign cleared"] |= bool(np.isfinite(ref.stop_sign_cleared).any())
        seen["yielded"] |= bool(ref.yielded.any())
    a, b = new.trajectories(), ref.trajectories()
    for f in ("x", "y", "heading", "speed", "valid"):
        assert np.array_equal(getattr(a, f), getattr(b, f)), f
    # the rules' branches were exercised (the stop-sign towns, not Town04 by this seed, clear a sign)
    assert seen["stopped for a light"] and seen["yielded"]
    assert seen["stop sign cleared"] or map_id == "carla_Town04"


def test_tiny_dataset_is_the_same_with_the_per_agent_world(monkeypatch, tmp_path):
    """gen-data end to end: every shard's bytes the same whichever world generated it."""
    generate(tiny_gen_config(), tmp_path / "new", workers=1)
    monkeypatch.setattr(scenario, "Simulator", ReferenceSimulator)
    generate(tiny_gen_config(), tmp_path / "ref", workers=1)
    new, ref = sorted((tmp_path / "new" / "shards").iterdir()), sorted((tmp_path / "ref" / "shards").iterdir())
    assert [p.name for p in new] == [p.name for p in ref] and len(new) == 4
    for a, b in zip(new, ref, strict=True):
        assert a.read_bytes() == b.read_bytes(), a.name


@pytest.fixture(scope="module")
def reader(tmp_path_factory) -> DatasetReader:
    root = tmp_path_factory.mktemp("vectorised")
    generate(dataclasses.replace(tiny_gen_config(), density=(18, 22)), root, workers=1)
    return DatasetReader(root)


def test_reactive_take_over_is_bit_equal_to_the_per_agent_world(monkeypatch, reader):
    """The scripted agents facing the logged AV and a hard-braking AV (they react), with the others on log."""
    reacted = 0
    for i in range(0, len(reader), 3):                 # 8 of the 24 segments: the per-agent world is slow
        seg = reader[i]
        rows = interactive_agents(seg) or tuple(r for r in np.flatnonzero(seg.fully_observed)[:5].tolist()
                                                if r != seg.ego_index)
        for av in (seg, _braking(seg)):
            def build(av=av, rows=rows, seg=seg):
                return ReactiveAgents(av, rows, episode_scenario(seg))

            new, ref = _run_both(monkeypatch, reactive, build)
            assert type(ref.sim) is ReferenceSimulator and type(new.sim) is not ReferenceSimulator
            a, b = react_to(av, new), react_to(av, ref)
            for f in ("x", "y", "heading", "speed", "valid"):
                assert np.array_equal(getattr(a.agents, f), getattr(b.agents, f)), (seg.segment_id, f)
            r = list(rows)
            reacted += av is not seg and bool((np.abs(a.agents.x[r] - seg.agents.x[r]) > 0.5).any())
    assert reacted >= 2               # the braking AV changed what scripted agents did (not only replays)
