"""``planner train`` (training/train.py, training/data.py): every variant runs, runs resume exactly, checkpoints
survive interrupted writes, data parallel equals one process. All on a 24-segment synthetic-grid dataset."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from core.data.generate import generate
from core.errors import PlannerError
from training import train as train_mod
from training.data import epoch_indices
from training.train import VARIANTS, TrainConfig, load_checkpoint, save_checkpoint, train

from .conftest import tiny_gen_config

REPO = Path(__file__).resolve().parents[1]
TINY = {"batch_size": 2, "horizon": 4}


pytestmark = pytest.mark.usefixtures("torch_single_thread")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("data") / "tiny"
    generate(tiny_gen_config(), root, workers=1)
    return root


def subprocess_env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}


def cli_train(variant: str, data: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "cli.main", "train", "--variant", variant, "--data", str(data), "--out", str(out),
            "--steps", "3", "--batch-size", "2", "--horizon", "4", "--eval-every", "2", *extra]


# ---------------------------------------------------------------------------------------------- config


def test_cli_literals_match_train_config():
    from cli.learning import TRAIN_DEFAULTS, TRAIN_VARIANTS

    assert TRAIN_VARIANTS == VARIANTS
    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
    assert {k: defaults[k] for k in TRAIN_DEFAULTS} == TRAIN_DEFAULTS


def test_other_commands_do_not_import_torch():
    code = "import sys, cli.main; cli.main.build_parser(); assert 'torch' not in sys.modules, 'torch imported'"
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr


def test_variant_weights_and_route():
    w = {v: TrainConfig(v, "d", "o").loss_weights() for v in VARIANTS}
    for v in ("bc", "bc_route"):
        assert (w[v].bc, w[v].mgail, w[v].discriminator) == (1.0, 0.0, 0.0)
    for v in ("mgail", "mgail_route"):
        assert w[v].bc == 0.0 and w[v].mgail > 0 and w[v].discriminator > 0
    for v in ("mgail_bc", "mgail_bc_route"):
        assert math.isclose(w[v].mgail / w[v].bc, 2.0) and w[v].discriminator > 0
    assert [TrainConfig(v, "d", "o").route for v in VARIANTS] == [False, True] * 3 + [True, True]
    assert w["bc_traj_route"].trajectory > 0 and w["bc_traj_route"].mgail == 0
    traj = w["mgail_bc_traj_route"]
    assert traj.trajectory > 0 and math.isclose(traj.mgail / traj.bc, 2.0)
    assert all(w[v].trajectory == 0 for v in VARIANTS if "_traj" not in v)      # the paper's six keep theirs
    with pytest.raises(PlannerError, match="variant"):
        TrainConfig("gail", "d", "o")
    with pytest.raises(PlannerError, match="horizon"):
        TrainConfig("bc", "d", "o", horizon=136)


def test_epoch_indices_cover_the_pool_once_per_epoch():
    pool = np.arange(10, 17)
    stream = np.concatenate([epoch_indices(3, s, 3, pool) for s in range(7)])           # 21 = 3 epochs of 7
    for e in range(3):
        assert sorted(stream[7 * e:7 * e + 7]) == list(pool)
    assert np.array_equal(epoch_indices(3, 5, 3, pool), stream[15:18])                # a pure function of step
    assert not np.array_equal(stream[:7], stream[7:14])


# ---------------------------------------------------------------------------------------------- smoke


@pytest.mark.slow
def test_every_variant_trains_from_the_command_line(dataset, tmp_path):
    runs = {v: tmp_path / v for v in VARIANTS}

    def bptt(v):                                   # one variant with a truncated backprop window
        return ("--bptt-window", "2") if v == "mgail_route" else ()

    pending = list(runs.items())
    failures = []
    while pending:                                 # two at a time: the machine has two cores
        batch, pending = pending[:2], pending[2:]
        procs = [(v, subprocess.Popen(cli_train(v, dataset, out, *bptt(v)), cwd=REPO, env=subprocess_env(),
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
                 for v, out in batch]
        for v, p in procs:
            _, stderr = p.communicate(timeout=300)
            if p.returncode != 0:
                failures.append((v, p.returncode, stderr[-2000:]))
    assert not failures, failures
    for v, out in runs.items():
        assert {p.name for p in out.iterdir()} == {"metrics.jsonl", "curves.png", "checkpoint.pt", "config.json"}, v
        records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
        assert [r["step"] for r in records] == [0, 1, 2, 3], v
        expected = {"loss", "grad_norm_policy", "seconds"} | ({"bc"} if "bc" in v else set())
        if v.startswith("mgail"):
            expected |= {"discriminator", "mgail", "grad_norm_discriminator"}
        if "_traj" in v:
            expected |= {"trajectory"}
        for r in records[1:]:
            assert expected <= set(r), (v, r)
            assert all(math.isfinite(r[k]) for k in expected), (v, r)
        assert all(math.isfinite(records[i]["val_bc"]) for i in (0, 2, 3)), v
        config = json.loads((out / "config.json").read_text())
        assert config["config"]["variant"] == v and config["config"]["steps"] * config["config"]["batch_size"] == 6
        assert config["dataset_id"] == json.loads((dataset / "manifest.json").read_text())["dataset_id"]
        assert "planner train" in config["command"] and "git_commit" in config
        ckpt = load_checkpoint(out / "checkpoint.pt")
        assert ckpt["step"] == 3 and (ckpt["discriminator"] is not None) == v.startswith("mgail")
        assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ---------------------------------------------------------------------------------------------- resume


def test_resume_equals_an_uninterrupted_run(dataset, tmp_path):
    def cfg(out, steps, **kw):
        return TrainConfig("mgail_bc_route", str(dataset), str(out), steps=steps, eval_every=2, val_segments=2,
                           **TINY, **kw)

    train(cfg(tmp_path / "full", 4), ["test"])
    train(cfg(tmp_path / "split", 2), ["test"])
    with open(tmp_path / "split" / "metrics.jsonl", "a") as f:         # a kill after logging past the checkpoint
        f.write(json.dumps({"step": 3, "loss": 123.0}) + "\n")
    with pytest.raises(PlannerError, match="--resume"):
        train(cfg(tmp_path / "split", 4), ["test"])
    with pytest.raises(PlannerError, match="horizon"):
        train(dataclasses.replace(cfg(tmp_path / "split", 4, resume=True), horizon=5), ["test"])
    train(cfg(tmp_path / "split", 4, resume=True), ["test", "--resume"])

    full, split = (load_checkpoint(tmp_path / d / "checkpoint.pt") for d in ("full", "split"))
    assert full["step"] == split["step"] == 4
    for model in ("policy", "discriminator"):
        for k, v in full[model].items():
            torch.testing.assert_close(split[model][k], v, rtol=0, atol=1e-6, msg=f"{model}.{k}")
    for opt in ("opt_policy", "opt_discriminator"):
        for pid, state in full[opt]["state"].items():
            for k, v in state.items():
                torch.testing.assert_close(split[opt]["state"][pid][k], v, rtol=1e-6, atol=1e-6, msg=f"{opt}.{k}")
    assert torch.equal(full["rng"]["noise"], split["rng"]["noise"])

    def losses(d):
        return [{k: v for k, v in r.items() if k not in ("seconds", "data_seconds", "elapsed_s")}
                for r in train_mod.read_metrics(tmp_path / d / "metrics.jsonl")]

    a, b = losses("full"), losses("split")
    assert [r["step"] for r in b] == [0, 1, 2, 3, 4]
    for ra, rb in zip(a, b, strict=True):
        assert ra.keys() == rb.keys()
        for k in ra:
            assert ra[k] == pytest.approx(rb[k], rel=1e-6, abs=1e-6), (ra["step"], k)
    config = json.loads((tmp_path / "split" / "config.json").read_text())
    assert [r["step"] for r in config["resumes"]] == [2] and config["config"]["steps"] == 4


def test_interrupted_checkpoint_write_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, {"step": 1, "w": torch.arange(3.0)})

    def fail_after_write(src, dst):          # the temp file is complete and fsynced; the rename never happens
        assert Path(src).stat().st_size > 0
        raise KeyboardInterrupt

    monkeypatch.setattr(train_mod.os, "replace", fail_after_write)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, {"step": 2, "w": torch.zeros(1000)})
    monkeypatch.undo()

    def fail_mid_write(obj, f):              # a torn temp file
        f.write(b"PK\x03\x04 half a zip")
        raise OSError("disk full")

    monkeypatch.setattr(train_mod.torch, "save", fail_mid_write)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, {"step": 3})
    monkeypatch.undo()

    ckpt = load_checkpoint(path)
    assert ckpt["step"] == 1 and torch.equal(ckpt["w"], torch.arange(3.0))
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]    # no temp files left behind


# ---------------------------------------------------------------------------------------------- data parallel


@pytest.mark.slow
@pytest.mark.parametrize("balance", [False, True], ids=["plain", "balance_bc"])
def test_two_processes_equal_one_on_the_same_global_batch(dataset, tmp_path, balance):
    # --balance-bc scales BC's gradient by the ratio of two gradient norms: those of the global batch's
    # gradients, not of each rank's half (which once made two processes train something else)
    extra = ("--batch-size", "4", "--steps", "3", "--eval-every", "3") + (("--balance-bc",) if balance else ())
    one = subprocess.run(cli_train("mgail_bc_route", dataset, tmp_path / "one", *extra), cwd=REPO,
                         env=subprocess_env(), capture_output=True, text=True, timeout=300)
    assert one.returncode == 0, one.stderr[-2000:]
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                          *cli_train("mgail_bc_route", dataset, tmp_path / "two", *extra)[1:]],
                         cwd=REPO, env=subprocess_env(), capture_output=True, text=True, timeout=300)
    assert two.returncode == 0, two.stderr[-2000:]
    assert json.loads((tmp_path / "two" / "config.json").read_text())["world_size"] == 2
    a, b = (train_mod.read_metrics(tmp_path / d / "metrics.jsonl") for d in ("one", "two"))
    assert [r["step"] for r in a] == [r["step"] for r in b] == [0, 1, 2, 3]
    for ra, rb in zip(a, b, strict=True):
        for k in ("loss", "bc", "discriminator", "mgail", "grad_norm_policy", "grad_norm_discriminator", "val_bc"):
            if k in ra:
                assert rb[k] == pytest.approx(ra[k], rel=1e-4, abs=1e-5), (ra["step"], k)
    # the weights per tensor, relative to its norm: Adam scales each element's update by its own gradient
    # history, so an element whose gradient is near zero moves by up to the learning rate in a direction the
    # all-reduce's rounding decides (measured: one element of 16k by 7.7e-5 after 3 steps, the tensor's
    # relative difference 1e-5); ranks that did not average their gradients would move every element
    # differently, by about the learning rate each step (estimated: ~1e-3 of a tensor of weights ~0.1)
    ca, cb = (load_checkpoint(tmp_path / d / "checkpoint.pt") for d in ("one", "two"))
    for model in ("policy", "discriminator"):
        for k, v in ca[model].items():
            if not v.is_floating_point():
                assert torch.equal(cb[model][k], v), f"{model}.{k}"
                continue
            rel = float((cb[model][k] - v).norm() / v.norm().clamp(min=1e-12))
            assert rel < 1e-4, (f"{model}.{k}", rel)


def test_trained_run_evaluates_in_closed_loop(dataset, tmp_path):
    """planner eval with a run directory: the AV's future is the policy's, everything else the log's."""
    from core.data import DatasetReader
    from core.evaluation import evaluate
    from core.scene import CURRENT_STEP
    from training.closed_loop import LearnedPolicy

    out = tmp_path / "bc_route"
    train(TrainConfig("bc_route", str(dataset), str(out), steps=2, batch_size=2, horizon=4, eval_every=2,
                      val_segments=2))
    policy = LearnedPolicy(out, seed=0)
    reader = DatasetReader(dataset)
    seg = reader[int(reader.split_indices("test")[0])]
    rolled = policy([seg], [seg.logged_route])[0]
    e, a, b = seg.ego_index, seg.agents, rolled.agents
    others = np.arange(a.num_agents) != e
    assert np.array_equal(a.x[others], b.x[others]) and np.array_equal(a.x[e, :CURRENT_STEP + 1],
                                                                         b.x[e, :CURRENT_STEP + 1])
    assert not np.allclose(a.x[e, CURRENT_STEP + 1:], b.x[e, CURRENT_STEP + 1:])       # the policy drove
    assert np.all(np.isfinite(b.x[e])) and np.all(np.isfinite(b.heading[e]))
    again = LearnedPolicy(out, seed=0)([seg], [seg.logged_route])[0]
    assert np.array_equal(again.agents.x, b.x)                                           # seeded: reproducible
    report = evaluate(reader, "bc_route", "unbiased", batch_policy=LearnedPolicy(out, seed=0), batch_size=4)
    assert report["n_segments"] == len(reader.split_indices("test"))
    assert 0.0 <= report["metrics"]["success"]["mean"] <= 100.0


def test_cli_eval_of_a_trained_run_records_how_it_was_trained(dataset, tmp_path):
    run = tmp_path / "run"
    proc = subprocess.run(cli_train("bc_route", dataset, run), capture_output=True, text=True, timeout=300,
                          env=subprocess_env())
    assert proc.returncode == 0, proc.stderr[-2000:]
    base = tmp_path / "reports" / "bc_route_unbiased"
    proc = subprocess.run([sys.executable, "-m", "cli.main", "eval", "--policy", str(run), "--data", str(dataset),
                           "--test-set", "unbiased", "--out", str(base)], capture_output=True, text=True, timeout=300,
                          env=subprocess_env())
    assert proc.returncode == 0, proc.stderr[-2000:]
    report = json.loads(base.with_suffix(".json").read_text())
    assert report["policy"] == "run (step 3)"
    assert report["policy_run"]["config"]["variant"] == "bc_route" and report["policy_run"]["step"] == 3
    assert report["policy_run"]["dataset_id"] == json.loads((dataset / "manifest.json").read_text())["dataset_id"]
    bad = subprocess.run([sys.executable, "-m", "cli.main", "eval", "--policy", str(tmp_path), "--data", str(dataset),
                          "--test-set", "unbiased"], capture_output=True, text=True, timeout=300, env=subprocess_env())
    assert bad.returncode == 2 and "not a trained run" in bad.stderr


def test_closed_loop_validation_keeps_the_best_checkpoint(dataset, tmp_path):
    """Recovery perturbations and DART, a rollout curriculum, the balanced BC gradient and closed-loop validation:
    best.pt holds the step with the highest validation success (of equals, the progress ratio nearer 100 %, then
    the first), and a run resumes
    exactly with all of them on."""
    out = tmp_path / "traj"
    cfg = TrainConfig("mgail_bc_traj_route", str(dataset), str(out), steps=4, batch_size=2, horizon=20, eval_every=1,
                      val_segments=2, perturb=0.5, dart=0.5, balance_bc=True, curriculum_steps=4,
                      val_closed_loop=3)
    train(cfg)
    records = train_mod.read_metrics(out / "metrics.jsonl")
    val = [(r["step"], r["val_success"]) for r in records if "val_success" in r]
    assert [s for s, _ in val] == [0, 1, 2, 3, 4]
    judged: dict | None = None                     # the trainer's rule: higher success, ties to progress nearer 100 %
    for r in records:
        if "val_success" in r and (judged is None or train_mod.better(r, judged)):
            judged = {"step": r["step"], "success": r["val_success"] or 0.0, "metrics": r}
    assert judged is not None
    best_step = judged["step"]
    best = load_checkpoint(out / "best.pt")
    assert best["step"] == best_step and best["validation"]["test_set"] == "validation"
    assert all(r["grad_norm_bc_raw"] > 0 and r["grad_norm_closed_loop_raw"] > 0 for r in records[1:])
    assert [cfg.rollout_steps(k) for k in range(5)] == [15, 15, 15, 15, 20]
    config = json.loads((out / "config.json").read_text())
    assert config["features"]["roadgraph_corridor_m"] > 0 and config["config"]["perturb"] == 0.5
    assert config["config"]["dart"] == 0.5

    half = tmp_path / "half"
    train(dataclasses.replace(cfg, out=str(half), steps=2))
    train(dataclasses.replace(cfg, out=str(half), resume=True))
    a, b = load_checkpoint(out / "checkpoint.pt"), load_checkpoint(half / "checkpoint.pt")
    for k, v in a["policy"].items():
        torch.testing.assert_close(b["policy"][k], v, rtol=1e-4, atol=1e-5, msg=k)


def test_diagnose_reports_every_probe(dataset, tmp_path):
    from training import diagnose

    out = tmp_path / "bc"
    train(TrainConfig("bc_route", str(dataset), str(out), steps=2, batch_size=2, horizon=4, eval_every=2,
                      val_segments=2))
    report = diagnose.diagnose(out, dataset, "unbiased", limit=6)
    ol = report["open_loop"]
    assert all(math.isfinite(v) for v in ol.values())
    assert 0.0 < ol["top_component_weight"] <= 1.0 and 0.0 <= ol["junk_component_mass"] < 1.0
    for kind in ("sampled", "mode"):
        cl = report["closed_loop"][kind]
        any_fail = [cl["failed_by_s"]["any"][str(t)] for t in diagnose.TIMES_S]
        assert any_fail == sorted(any_fail)                             # cumulative
        for name in ("offroad", "collision", "route_failure"):
            assert all(cl["failed_by_s"][name][str(t)] <= cl["failed_by_s"]["any"][str(t)] for t in diagnose.TIMES_S)
        assert math.isclose(cl["success_pct"], 100.0 - cl["failed_by_s"]["any"]["9"], abs_tol=1e-6)
        c = cl["collisions"]                                            # the same rollouts' first contacts
        assert math.isclose(c["any_pct"], cl["failed_by_s"]["collision"]["9"], abs_tol=1e-6)
        assert math.isclose(c["at_fault_pct"] + c["not_at_fault_pct"], c["any_pct"], abs_tol=0.02)
        assert c["not_at_fault_behind_log_pct"] <= c["not_at_fault_pct"]
        assert c["not_at_fault_slower_than_log_pct"] <= c["not_at_fault_pct"]
        assert c["at_fault_faster_than_log_pct"] <= c["at_fault_pct"]
        assert c["at_fault_unseen_pct"] <= c["at_fault_pct"]
    json_path, md_path = diagnose.write(report, tmp_path / "diagnosis_bc", "planner diagnose ...")
    assert "Recovery" in md_path.read_text() and json.loads(json_path.read_text())["n_segments"] == 6


def test_first_collision_says_whether_the_policy_was_given_the_car():
    """The AV at 10 m/s into a car standing 30 m ahead (its fault), second of two other agents: the car's
    id among the packed ones or not decides ``packed``; without ids there is no such key."""
    from core.metrics.closed_loop import SegmentChecks
    from training.diagnose import first_collision

    t = 60
    x = 10.0 * np.arange(t) / 15.0
    ego = np.stack([x, np.zeros(t), np.full(t, 4.5), np.full(t, 1.9), np.zeros(t)], -1)
    parked = np.tile([30.0, 0.0, 4.5, 1.9, 0.0], (t, 1))
    away = np.tile([0.0, 50.0, 4.5, 1.9, 0.0], (t, 1))
    checks = SegmentChecks(ego, ego, np.stack([away, parked]), np.ones((2, t), bool), np.zeros((2, 2)),
                           frozenset(), None)
    ids = np.array([11, 12])
    hit = first_collision(checks, ids, np.array([12, -1]))
    assert hit is not None and hit["at_fault"] and hit["packed"] and hit["step"] == int(np.ceil((30 - 4.5) * 1.5))
    assert not first_collision(checks, ids, np.array([11, -1]))["packed"]
    assert "packed" not in first_collision(checks)


def test_path_distance_matches_shapely():
    import shapely

    from training.diagnose import _path_distance

    rng = np.random.default_rng(0)
    path = np.cumsum(rng.normal(size=(30, 2)), axis=0)
    pts = rng.normal(size=(50, 2)) * 5
    line = shapely.LineString(path)
    ref = np.array([line.distance(shapely.Point(p)) for p in pts])
    np.testing.assert_allclose(_path_distance(pts, path), ref, atol=1e-9)


def test_ema_policy_is_the_polyak_average_and_is_what_validation_keeps(dataset, tmp_path):
    """--ema d: after one step from a known start the average is d * start + (1 - d) * trained, exactly;
    best.pt holds the average (closed-loop validation judged it), and a resumed run continues it."""
    src = tmp_path / "src"
    base = TrainConfig("bc_traj_route", str(dataset), str(src), steps=1, batch_size=2, horizon=6, eval_every=1,
                       val_segments=2)
    train(base)
    start = load_checkpoint(src / "checkpoint.pt")["policy"]
    out = tmp_path / "ema"
    cfg = dataclasses.replace(base, out=str(out), init_from=str(src / "checkpoint.pt"), ema=0.9, val_closed_loop=2)
    train(cfg)
    ck = load_checkpoint(out / "checkpoint.pt")
    for k, v in ck["policy"].items():
        if torch.is_floating_point(v) and not k.endswith("action_scale"):
            torch.testing.assert_close(ck["ema_policy"][k], 0.9 * start[k] + 0.1 * v, rtol=0, atol=1e-6, msg=k)
    best = load_checkpoint(out / "best.pt")
    same = {k: torch.equal(best["policy"][k], ck["ema_policy"][k]) or torch.equal(best["policy"][k], start[k])
            for k in start}
    assert all(same.values()) and best["ema"] == 0.9
    changed = [k for k, v in ck["policy"].items() if torch.is_floating_point(v) and not torch.equal(v, start[k])]
    assert changed                                                           # the step moved the weights
    whole, half = tmp_path / "whole", tmp_path / "half"
    train(dataclasses.replace(cfg, out=str(whole), steps=2))
    train(dataclasses.replace(cfg, out=str(half), steps=1))
    train(dataclasses.replace(cfg, out=str(half), steps=2, resume=True))
    a, b = load_checkpoint(whole / "checkpoint.pt")["ema_policy"], load_checkpoint(half / "checkpoint.pt")["ema_policy"]
    for k, v in a.items():
        torch.testing.assert_close(b[k], v, rtol=1e-4, atol=1e-5, msg=k)


def test_best_checkpoint_rule_breaks_success_ties_by_the_progress_ratio():
    """best.pt: a higher validation success wins; at equal success the progress ratio nearer 100 % wins
    (a strong prior leaves success flat at step 0 while training corrects its speed)."""
    from training.train import better
    best = {"success": 95.7, "metrics": {"val_success": 95.7, "val_progress_ratio": 152.0}}
    assert better({"val_success": 95.8, "val_progress_ratio": 160.0}, best)
    assert better({"val_success": 95.7, "val_progress_ratio": 96.0}, best)
    assert not better({"val_success": 95.7, "val_progress_ratio": 155.0}, best)
    assert not better({"val_success": 95.5, "val_progress_ratio": 100.0}, best)
    assert not better({"val_success": 95.7, "val_progress_ratio": None}, best)


def test_discriminator_warmup_leaves_the_policy_as_initialised(dataset, tmp_path):
    """--disc-warmup 2 of 3 steps: after 2 steps the policy equals its initialisation exactly while the
    discriminator has moved; the third step moves the policy. --relative-mgail sets the paper's sweep weight."""
    def run(steps, out):
        cfg = TrainConfig("mgail_bc_route", str(dataset), str(tmp_path / out), steps=steps, eval_every=steps,
                          val_segments=2, disc_warmup=2, relative_mgail=0.2, **TINY)
        train(cfg, ["test"])
        return load_checkpoint(tmp_path / out / "checkpoint.pt")

    w = TrainConfig("mgail_bc_route", "d", "o", relative_mgail=0.2).loss_weights()
    assert math.isclose(w.mgail, 0.2) and math.isclose(w.bc, 0.8)
    init = run(1, "init")          # step 1 is a warm-up step: still the initial policy
    warm, after = run(2, "warm"), run(3, "after")
    for k, v in warm["policy"].items():
        assert torch.equal(v, init["policy"][k]), k
    assert any(not torch.equal(v, init["discriminator"][k]) for k, v in warm["discriminator"].items())
    assert any(not torch.equal(v, warm["policy"][k]) for k, v in after["policy"].items())
    with pytest.raises(PlannerError, match="disc_warmup"):
        TrainConfig("bc_route", "d", "o", disc_warmup=5)
    with pytest.raises(PlannerError, match="relative_mgail"):
        TrainConfig("mgail_route", "d", "o", relative_mgail=0.5)

