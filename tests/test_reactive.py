"""Reactive agents (core.sim.reactive): the 8 chosen agents, the scripted take-over, and an evaluation in it."""

import dataclasses

import numpy as np
import pytest

from core.data.episodes import episode_scenario
from core.data.generate import generate
from core.data.reader import DatasetReader
from core.data.test_sets import interactive_agents
from core.errors import PlannerError
from core.evaluation import evaluate
from core.geometry import boxes_overlap, interpolate_polyline, polyline_arclength
from core.scene import CURRENT_STEP, DT_S, SEGMENT_STEPS, AgentTrajectories, RouteRef, Segment
from core.sim.reactive import ReactiveAgents, react_to

from .conftest import tiny_gen_config


@pytest.fixture(scope="module")
def reader(tmp_path_factory) -> DatasetReader:
    """The tiny synthetic-grid dataset, denser (18-22 agents) so that segments have 8 fully observed others."""
    root = tmp_path_factory.mktemp("reactive")
    generate(dataclasses.replace(tiny_gen_config(), density=(18, 22)), root, workers=1)
    return DatasetReader(root)


def _segment_with(xy: np.ndarray, fully: np.ndarray) -> Segment:
    """Agents (A, T, 2) at given positions, row 0 the AV."""
    a, t = xy.shape[:2]
    valid = np.ones((a, t), bool)
    valid[~fully, 5] = False                      # not fully observed: missing at one step
    agents = AgentTrajectories(x=xy[..., 0], y=xy[..., 1], heading=np.zeros((a, t)), speed=np.zeros((a, t)),
                               length=np.full((a, t), 4.5), width=np.full((a, t), 1.9), valid=valid)
    route = RouteRef(np.array([1]), np.array([[0.0, 0.0], [1.0, 0.0]], np.float32))
    return Segment("s", "synthetic_grid", "r", 0, 0, agents, np.arange(a), np.zeros(a, np.int8), valid.all(1), 0,
                   np.zeros(0, np.int64), np.zeros((0, t), np.int8), route)


def test_interactive_agents_are_the_8_closest_fully_observed_to_the_av_trajectory():
    rng = np.random.default_rng(3)
    for _ in range(20):
        a = int(rng.integers(9, 25))
        xy = rng.uniform(-80, 80, (a, SEGMENT_STEPS, 2)).cumsum(1) * 0.01 + rng.uniform(-80, 80, (a, 1, 2))
        fully = rng.random(a) < 0.7
        fully[0] = True
        seg = _segment_with(xy, fully)
        # reference: every fully observed other agent's closest approach to the AV at the same step, by loops
        closest = {}
        for r in range(1, a):
            if fully[r]:
                closest[r] = min(float(np.hypot(*(xy[r, t] - xy[0, t]))) for t in range(SEGMENT_STEPS))
        chosen = interactive_agents(seg)
        if len(closest) < 8:
            assert chosen == ()
            continue
        assert len(chosen) == 8 and 0 not in chosen and all(fully[list(chosen)])
        assert sorted(chosen) == sorted(sorted(closest, key=lambda r: (closest[r], r))[:8])


def _braking(seg: Segment, decel_mps2: float = 6.0) -> Segment:
    """The AV brakes at ``decel_mps2`` along its logged path from the current step and stays stopped."""
    tr, e, c = seg.agents, seg.ego_index, CURRENT_STEP
    path = np.stack([tr.x[e, c:], tr.y[e, c:]], -1).astype(np.float64)
    v0 = float(tr.speed[e, c])
    t = np.arange(1, tr.num_steps - c) * DT_S
    s = np.where(t < v0 / decel_mps2, v0 * t - 0.5 * decel_mps2 * t**2, v0**2 / (2 * decel_mps2))
    xy, h = interpolate_polyline(path, np.minimum(s, polyline_arclength(path)[-1]))
    x, y, hd, v = (np.array(getattr(tr, f), np.float64) for f in ("x", "y", "heading", "speed"))
    x[e, c + 1:], y[e, c + 1:], hd[e, c + 1:], v[e, c + 1:] = xy[:, 0], xy[:, 1], h, np.maximum(v0 - decel_mps2 * t, 0)
    return dataclasses.replace(seg, agents=dataclasses.replace(tr, x=x, y=y, heading=hd, speed=v))


def _hits(seg: Segment, row: int) -> bool:
    b = seg.agents.boxes()
    return bool(boxes_overlap(b[seg.ego_index, CURRENT_STEP:], b[row, CURRENT_STEP:]).any())


def test_a_scripted_follower_stops_for_an_av_braking_hard_where_its_log_runs_into_it(reader):
    cases = stopped = 0
    for i in range(len(reader)):
        seg = reader[i]
        if seg.agents.speed[seg.ego_index, CURRENT_STEP] < 5.0:
            continue
        braking = _braking(seg)
        for row in np.flatnonzero(seg.fully_observed).tolist():
            # a log follower: it did not touch the logged AV, it runs into the braking one
            if row == seg.ego_index or _hits(seg, row) or not _hits(braking, row):
                continue
            cases += 1
            out = react_to(braking, ReactiveAgents(braking, (row,), episode_scenario(seg)))
            assert not _hits(out, row), f"{seg.segment_id}: scripted agent row {row} hit the braking AV"
            # a close follower (within 25 m) stops behind it; one further back may still be rolling at 9 s
            gap_m = np.hypot(seg.agents.x[row, CURRENT_STEP] - seg.agents.x[seg.ego_index, CURRENT_STEP],
                             seg.agents.y[row, CURRENT_STEP] - seg.agents.y[seg.ego_index, CURRENT_STEP])
            slowest = out.agents.speed[row, CURRENT_STEP:].min()
            assert slowest < 0.2 or gap_m > 25.0
            stopped += slowest < 0.2
            # the AV is where the braking policy put it; everyone else is still on the log
            assert np.array_equal(out.agents.x[seg.ego_index], braking.agents.x[seg.ego_index])
            others = np.flatnonzero(np.arange(seg.agents.num_agents) != row)
            assert np.allclose(out.agents.x[others], braking.agents.x[others])
    assert cases >= 3 and stopped >= cases / 2          # the situation occurs in this dataset (deterministic)


def test_scripted_take_over_with_the_av_on_its_log_reproduces_the_log(reader):
    """The scripted agents are the driver that generated the data, with their own routes and parameters:
    facing the logged AV they mostly drive their log again (differences: yield hysteresis and agents out of
    the AV's sensor range are not in the segment)."""
    ade = []
    for i in range(len(reader)):
        seg = reader[i]
        rows = interactive_agents(seg)
        if not rows:
            continue
        out = react_to(seg, ReactiveAgents(seg, rows, episode_scenario(seg)))
        r = list(rows)
        assert np.array_equal(out.agents.x[:, :CURRENT_STEP + 1], seg.agents.x[:, :CURRENT_STEP + 1].astype(float))
        d = np.hypot(out.agents.x[r, CURRENT_STEP:] - seg.agents.x[r, CURRENT_STEP:],
                     out.agents.y[r, CURRENT_STEP:] - seg.agents.y[r, CURRENT_STEP:])
        ade.extend(d.mean(1).tolist())
    assert len(ade) >= 16
    assert np.median(ade) < 0.05


def test_the_av_cannot_be_a_reactive_agent(reader):
    seg = reader[0]
    with pytest.raises(PlannerError, match="AV"):
        ReactiveAgents(seg, (seg.ego_index,), episode_scenario(seg))


def test_evaluate_with_scripted_agents(reader):
    log = evaluate(reader, "rule", "interactive", agents="log")
    scripted = evaluate(reader, "rule", "interactive", agents="scripted")
    assert scripted["agents"] == "scripted" and log["agents"] == "log"
    assert scripted["n_segments"] == log["n_segments"] >= 2
    assert scripted["cases_sha256"] == log["cases_sha256"]
    play = evaluate(reader, "playback", "interactive", agents="scripted", workers=2)
    assert play["n_segments"] == log["n_segments"]
    # workers take blocks of episodes; the rows come back in the cases' order, the numbers the same
    one = evaluate(reader, "playback", "interactive", agents="scripted")
    assert play["per_segment"] == one["per_segment"] and play["metrics"] == one["metrics"]


@pytest.mark.parametrize("kwargs, message", [
    ({"test_set": "unbiased", "agents": "scripted"}, "interactive"),
    ({"test_set": "interactive", "agents": "learned"}, "not built yet"),
    ({"test_set": "interactive", "agents": "nonsense"}, "unknown agent kind"),
])
def test_agent_kinds_refused_with_a_reason(reader, kwargs, message):
    with pytest.raises(PlannerError, match=message):
        evaluate(reader, "playback", **kwargs)


def test_learned_policy_stepped_in_a_world_equals_its_batched_rollout_and_sees_the_agents(reader, torch_single_thread):
    """The step-by-step rollout inside reactive worlds is the batched rollout when no agent is controlled
    (same noise, same actions), and with controlled agents it is seeded and deterministic."""
    torch = pytest.importorskip("torch")
    from core.features import FeatureConfig
    from training.closed_loop import LearnedPolicy
    from training.model import Policy

    torch.manual_seed(0)
    net = Policy()
    segs = [reader[i] for i in range(len(reader)) if interactive_agents(reader[i])][:3]
    assert len(segs) >= 2
    routes = [s.logged_route for s in segs]

    def run(worlds, seed=0):
        with torch.no_grad():
            return LearnedPolicy.live(net, FeatureConfig(), seed=seed)(segs, routes, worlds)

    plain = run(None)
    empty = run([ReactiveAgents(s, (), episode_scenario(s)) for s in segs])
    for a, b in zip(plain, empty, strict=True):
        np.testing.assert_allclose(a.agents.x[a.ego_index], b.agents.x[b.ego_index], atol=1e-3)
        np.testing.assert_allclose(a.agents.y[a.ego_index], b.agents.y[b.ego_index], atol=1e-3)

    def reactive():
        return run([ReactiveAgents(s, interactive_agents(s), episode_scenario(s)) for s in segs])

    first, again = reactive(), reactive()
    for seg, a, b in zip(segs, first, again, strict=True):
        assert np.array_equal(a.agents.x, b.agents.x)
        rows = list(interactive_agents(seg))
        assert np.all(np.isfinite(a.agents.x[rows])) and a.agents.x.shape == seg.agents.x.shape


def test_stepped_rollout_with_turning_yield_paths_equals_the_batched_one(reader, torch_single_thread):
    """With ``yield_turning`` the stepped rollout encodes each step with the one before (the agents' yaw rates
    need it): without controlled agents it is still the batched rollout."""
    torch = pytest.importorskip("torch")
    import dataclasses

    from core.features import FeatureConfig
    from tests.test_lead import sign_policy
    from training.closed_loop import LearnedPolicy
    from training.model import Policy

    base = sign_policy(zero_head=False)
    net = Policy(dataclasses.replace(base.cfg, yield_prior=True, yield_turning=True)).eval()
    net.load_state_dict(base.state_dict())
    segs = [reader[i] for i in range(len(reader)) if interactive_agents(reader[i])][:3]
    routes = [s.logged_route for s in segs]

    def run(worlds):
        with torch.no_grad():
            return LearnedPolicy.live(net, FeatureConfig(max_signs=8), seed=0)(segs, routes, worlds)

    plain = run(None)
    empty = run([ReactiveAgents(s, (), episode_scenario(s)) for s in segs])
    for a, b in zip(plain, empty, strict=True):
        np.testing.assert_allclose(a.agents.x[a.ego_index], b.agents.x[b.ego_index], atol=1e-3)
        np.testing.assert_allclose(a.agents.y[a.ego_index], b.agents.y[b.ego_index], atol=1e-3)


def test_cli_eval_with_scripted_agents_and_the_learned_kind_refused(reader, tmp_path):
    import json
    import subprocess
    import sys

    base = tmp_path / "play"
    ok = subprocess.run([sys.executable, "-m", "cli.main", "eval", "--policy", "playback", "--data", str(reader.root),
                         "--test-set", "interactive", "--agents", "scripted", "--out", str(base)],
                        capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0, ok.stderr[-2000:]
    report = json.loads(base.with_suffix(".json").read_text())
    assert report["agents"] == "scripted" and "--agents scripted" in report["command"]
    assert "scripted agents" in base.with_suffix(".md").read_text()
    bad = subprocess.run([sys.executable, "-m", "cli.main", "eval", "--policy", "playback", "--data", str(reader.root),
                          "--test-set", "interactive", "--agents", "learned"], capture_output=True, text=True,
                         timeout=300)
    assert bad.returncode == 2 and "not built yet" in bad.stderr
