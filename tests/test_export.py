"""ONNX export (export.onnx_export), manifest and runtime (export.runtime) against the torch policy."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from core.data.episodes import EpisodeConfig, run_episode
from core.features import FeatureConfig
from core.maps import load_map
from export.onnx_export import MODEL_INPUTS, example_inputs, export_graphs
from export.package import export_run
from export.references import reference_rollout, runtime_inputs
from export.runtime import ModelError, PolicyRuntime
from training.batch import segment_example
from training.encoder import DynamicCache, EncoderConfig
from training.inputs import StaticInputs, StepInputs, av_track_from_packed
from training.model import Policy, PolicyConfig

REPO = Path(__file__).resolve().parents[1]
HORIZON = 20
SAMPLES = 6
# two latents and two heads of 6: shapes the shipped model (one latent, 4 x 8) does not exercise
TINY_POLICY = PolicyConfig(encoder=EncoderConfig(embed_dim=16, group_hidden=16, latent_dim=24, num_latents=2, heads=2,
                                                 head_dim=6), gru_hidden=24)

pytestmark = pytest.mark.usefixtures("torch_single_thread")


def tiny_policy(seed: int = 3) -> Policy:
    torch.manual_seed(seed)
    policy = Policy(TINY_POLICY).eval()
    with torch.no_grad():                   # spread the GMM so components and scales differ per step
        policy.head.weight.mul_(5.0)
    return policy


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A randomly initialised policy saved as ``planner train`` saves a run (config.json + checkpoint.pt)."""
    run = tmp_path_factory.mktemp("runs") / "tiny_run"
    run.mkdir()
    policy = tiny_policy()
    info = {"config": {"variant": "bc_route", "data": "tiny"}, "dataset_id": "tiny0000", "git_commit": None,
            "command": "test", "model": {"policy": dataclasses.asdict(TINY_POLICY)},
            "features": dataclasses.asdict(FeatureConfig())}
    (run / "config.json").write_text(json.dumps(info))
    torch.save({"policy": policy.state_dict(), "step": 7}, run / "checkpoint.pt")
    return run


@pytest.fixture(scope="module")
def model_dir(run_dir, tmp_path_factory) -> Path:
    report = tmp_path_factory.mktemp("reports") / "tiny_unbiased.json"
    report.write_text(json.dumps({"policy": "tiny_run (step 7)", "test_set": "unbiased", "n_segments": 3,
                                  "metrics": {"collision": {"mean": 1.0, "ci95": 0.5, "n": 3}}, "per_segment": [1]}))
    out = tmp_path_factory.mktemp("models") / "tiny"
    export_run(run_dir, out, name="tiny", version="v1", eval_report=report, command="planner export (test)")
    return out


@pytest.fixture(scope="module")
def runtime(model_dir) -> PolicyRuntime:
    return PolicyRuntime(model_dir, threads=1)


@pytest.fixture(scope="module")
def policy(runtime, run_dir) -> Policy:
    from training.closed_loop import LearnedPolicy

    return LearnedPolicy(run_dir).policy


@pytest.fixture(scope="module")
def scene_inputs():
    """Real packed inputs: a synthetic-grid segment with other agents and lights (``runtime_inputs``)."""
    seg = run_episode("synthetic_grid", 1, EpisodeConfig(num_agents=12, num_steps=160, egos_per_window=2))[0]
    inputs = runtime_inputs(segment_example(seg, load_map("synthetic_grid"), HORIZON, FeatureConfig()))
    assert inputs["packed"].agents_mask.any() and inputs["packed"].lights_mask.any()
    return inputs


def torch_gmm_along(policy: Policy, inputs: dict, poses: np.ndarray, motions: np.ndarray):
    """Policy.step fed the given trajectory (S, T + 1, 3) (teacher forcing on the ONNX states): the GMM
    parameters at every step, (S, T, K) and (S, T, K, 3), from torch eager."""
    packed = inputs["packed"]
    f = {k: torch.as_tensor(getattr(packed, k)) for k in ("ego", "ego_mask", "agents", "agents_mask", "roadgraph",
                                                          "roadgraph_mask", "lights", "lights_mask", "route",
                                                          "route_mask")}
    s, t = poses.shape[0], poses.shape[1] - 1
    h = f["ego"].shape[0]
    with torch.no_grad():
        cache = policy.encode_static(StaticInputs(f["roadgraph"][None], f["roadgraph_mask"][None], f["route"][None],
                                                  f["route_mask"][None], f["lights"][None], f["lights_mask"][None]))
        agents = torch.cat([f["agents"].transpose(0, 1), torch.as_tensor(inputs["agents_future"][: t - 1])])[None]
        mask = torch.cat([f["agents_mask"].transpose(0, 1), torch.as_tensor(inputs["agents_future_mask"][: t - 1])])
        lights = torch.cat([f["lights"][None, :, 4:8].expand(h - 1, -1, -1),
                            torch.as_tensor(inputs["light_states"][:t])])[None]
        dyn: DynamicCache = policy.encode_dynamic(cache, StepInputs(agents, mask[None], lights))
        track = av_track_from_packed(f["ego"][None], f["ego_mask"][None])
        state = policy.warm_up(cache, dyn.steps(0, h - 1), track.steps(0, h - 1)).expand(1, s, -1).contiguous()
        out = []
        for k in range(t):
            gmm, state = policy.step(cache, dyn.steps(h - 1 + k, h + k), torch.as_tensor(poses[None, :, k]).float(),
                                     torch.as_tensor(motions[None, :, k]).float(), track.size, state)
            out.append((gmm.logits[0], gmm.means[0], gmm.log_scales[0]))
    return [torch.stack([o[i] for o in out], 1).numpy() for i in range(3)]


def assert_relative(actual: np.ndarray, expected: np.ndarray, rel: float = 1e-4) -> None:
    """|actual - expected| <= rel * (|expected| + the array's scale): relative error, robust at zeros."""
    scale = np.abs(expected).max()
    err = np.abs(actual - expected) / (np.abs(expected) + scale)
    assert err.max() <= rel, f"relative error {err.max():.2e} > {rel:.0e}"


# ---------------------------------------------------------------------------------------------- export


def run_onnx(model: onnx.ModelProto, x: dict, inputs: tuple[str, ...] = MODEL_INPUTS) -> dict[str, np.ndarray]:
    import onnxruntime as ort

    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == list(inputs)
    feeds = {k: v.numpy() for k, v in x.items()}
    return dict(zip([o.name for o in session.get_outputs()], session.run(None, feeds), strict=True))


def onnx_and_torch_rollouts(policy: Policy, model: onnx.ModelProto, seed: int):
    """The exported rollout and ``Policy.rollout`` on the same random inputs and noise: (ONNX outputs, the
    runtime-style inputs, the torch rollout, the motions along the ONNX poses (S, T + 1, 3))."""
    x = example_inputs(policy, FeatureConfig(), num_samples=SAMPLES, horizon=HORIZON, seed=seed)
    out = run_onnx(model, x)
    inputs = {"packed": _Packed(x), "agents_future": x["agents_future"].numpy(),
              "agents_future_mask": x["agents_future_mask"].numpy(), "light_states": x["light_states"].numpy()}
    ref = reference_rollout(policy, **inputs, noise=(x["gumbel"].numpy(), x["normal"].numpy()))
    motions = np.concatenate([np.broadcast_to(ref.motions[0, :, :1].numpy(), (SAMPLES, 1, 3)), out["actions"]], 1)
    return out, inputs, ref, motions


def test_exported_model_passes_the_checker_and_matches_torch_on_random_inputs(policy, model_dir):
    model = onnx.load(model_dir / "model.onnx")
    onnx.checker.check_model(model, full_check=True)
    out, inputs, ref, motions = onnx_and_torch_rollouts(policy, model, seed=5)
    np.testing.assert_allclose(out["poses"], ref.poses[0].numpy(), atol=1e-4, rtol=0)
    np.testing.assert_allclose(out["actions"], ref.actions[0].numpy(), atol=1e-5, rtol=0)
    np.testing.assert_allclose(out["log_probs"], ref.log_probs[0].numpy(), atol=1e-3, rtol=1e-4)
    for name, expected in zip(("logits", "means", "log_scales"), torch_gmm_along(policy, inputs, out["poses"], motions),
                              strict=True):
        assert_relative(out[name], expected)


@pytest.mark.slow
def test_traced_step_graph_equals_the_fused_one(policy, model_dir):
    """The step traced from the model's code by torch.export (``StepGraph``) and the hand-fused step
    (``export.fused_step``) are the same function."""
    graphs = export_graphs(policy, FeatureConfig(), step="traced")
    for model in (graphs.prepare, graphs.step, graphs.model):
        onnx.checker.check_model(model, full_check=True)
    x = example_inputs(policy, FeatureConfig(), num_samples=SAMPLES, horizon=HORIZON, seed=6)
    traced, fused = run_onnx(graphs.model, x), run_onnx(onnx.load(model_dir / "model.onnx"), x)
    np.testing.assert_allclose(fused["poses"], traced["poses"], atol=1e-4, rtol=0)
    for name in ("logits", "means", "log_scales"):
        assert_relative(fused[name], traced[name])


class _Packed:
    """The packed arrays of ``example_inputs`` under PackedFeatures' attribute names."""

    def __init__(self, x: dict):
        for k, v in x.items():
            setattr(self, k, v.numpy())


def test_runtime_matches_torch_on_a_real_scene(runtime, policy, scene_inputs):
    noise = runtime.noise(11, SAMPLES, HORIZON, runtime.num_components)
    res = runtime.rollout(**scene_inputs, num_samples=SAMPLES, horizon=HORIZON, noise=noise)
    ref = reference_rollout(policy, **scene_inputs, noise=noise)
    assert res.poses.shape == (SAMPLES, HORIZON + 1, 3) and res.poses.dtype == np.float64
    np.testing.assert_allclose(res.poses, ref.poses[0].numpy(), atol=1e-4, rtol=0)
    np.testing.assert_allclose(res.log_probs, ref.log_probs[0].numpy(), atol=1e-3, rtol=1e-4)
    np.testing.assert_array_equal(res.poses[:, 0], np.broadcast_to(res.poses[:1, 0], (SAMPLES, 3)))
    feeds = runtime.feeds(**scene_inputs, gumbel=noise[0], normal=noise[1])
    raw = runtime.run(feeds)
    motions = np.concatenate([np.broadcast_to(ref.motions[0, :, :1].numpy(), (SAMPLES, 1, 3)), raw["actions"]], 1)
    for name, expected in zip(("logits", "means", "log_scales"), torch_gmm_along(policy, scene_inputs, raw["poses"],
                                                                                 motions), strict=True):
        assert_relative(raw[name], expected)
    # the samples differ from one another (the noise reaches them) and move the AV
    assert np.ptp(res.poses[:, -1, :2], axis=0).max() > 1e-3


def test_same_seed_same_rollout_different_seed_different(runtime, scene_inputs):
    a = runtime.rollout(**scene_inputs, num_samples=4, horizon=8, seed=1)
    b = runtime.rollout(**scene_inputs, num_samples=4, horizon=8, seed=1)
    c = runtime.rollout(**scene_inputs, num_samples=4, horizon=8, seed=2)
    np.testing.assert_array_equal(a.poses, b.poses)
    np.testing.assert_array_equal(a.log_probs, b.log_probs)
    assert np.abs(a.poses[:, 1:] - c.poses[:, 1:]).max() > 1e-6
    g1, n1 = PolicyRuntime.noise(1, 4, 8, 8)
    assert g1.dtype == n1.dtype == np.float32 and g1.shape == (4, 8, 8) and n1.shape == (4, 8, 3)


@pytest.mark.parametrize("num_samples", [1, 5])
def test_samples_split_across_runs_give_the_same_rollout(model_dir, runtime, scene_inputs, num_samples):
    split = PolicyRuntime(model_dir, threads=1, splits=3)
    a = runtime.rollout(**scene_inputs, num_samples=num_samples, horizon=8, seed=4)
    b = split.rollout(**scene_inputs, num_samples=num_samples, horizon=8, seed=4)
    # float32 GEMMs over fewer rows may round differently: 1e-5 m, log-probs (~ -5..5) to 1e-4
    for x, y, atol in ((a.poses, b.poses, 1e-5), (a.actions, b.actions, 1e-5), (a.log_probs, b.log_probs, 1e-4)):
        assert x.shape == y.shape
        np.testing.assert_allclose(x, y, rtol=0, atol=atol)


def test_runtime_limits_and_shapes_are_checked(runtime, scene_inputs):
    with pytest.raises(ValueError, match="num_samples"):
        runtime.rollout(**scene_inputs, num_samples=runtime.max_samples + 1, horizon=4)
    with pytest.raises(ValueError, match="horizon"):
        runtime.rollout(**scene_inputs, num_samples=2, horizon=runtime.max_horizon_steps + 1)
    bad = dict(scene_inputs, agents_future=scene_inputs["agents_future"][:, :3])
    with pytest.raises(ValueError, match="agents_future"):
        runtime.rollout(**bad, num_samples=2, horizon=4)


def test_manifest_records_spec_limits_training_and_evaluation(runtime, model_dir):
    m = json.loads((model_dir / "manifest.json").read_text())
    assert (m["name"], m["version"], runtime.name, runtime.version) == ("tiny", "v1", "tiny", "v1")
    assert m["sha256"] == m["files"]["model"]["sha256"] == runtime.sha256
    assert [i["name"] for i in m["inputs"]] == list(MODEL_INPUTS)
    assert m["limits"] == {"max_samples": 128, "max_horizon_steps": 135}
    assert runtime.feature_config == FeatureConfig()
    assert m["training"]["step"] == 7 and m["dataset_id"] == "tiny0000"
    assert m["training"]["model"]["policy"]["gru_hidden"] == 24
    assert m["evaluation"]["metrics"]["collision"]["mean"] == 1.0 and "per_segment" not in m["evaluation"]
    assert m["export"]["command"] == "planner export (test)"
    assert abs(runtime.dt_s - 1 / 15) < 1e-12 and runtime.uses_route and runtime.num_components == 8


# ---------------------------------------------------------------------------------------------- refusals


def test_corrupt_missing_or_mismatched_model_is_refused(model_dir, tmp_path):
    bad = tmp_path / "corrupt"
    shutil.copytree(model_dir, bad)
    data = bytearray((bad / "model.onnx").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (bad / "model.onnx").write_bytes(bytes(data))
    with pytest.raises(ModelError, match=r"model\.onnx: sha256 .* does not match"):
        PolicyRuntime(bad)

    missing = tmp_path / "missing"
    shutil.copytree(model_dir, missing)
    (missing / "model.onnx").unlink()
    with pytest.raises(ModelError, match=r"model\.onnx: model file missing"):
        PolicyRuntime(missing)

    spec = tmp_path / "spec"
    shutil.copytree(model_dir, spec)
    m = json.loads((spec / "manifest.json").read_text())
    m["inputs"][4]["shape"] = [256, 7]                              # roadgraph: not what the graph takes
    (spec / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ModelError, match=r"inputs 'roadgraph' differs"):
        PolicyRuntime(spec)

    (spec / "manifest.json").write_text("{not json")
    with pytest.raises(ModelError, match="unreadable manifest"):
        PolicyRuntime(spec)
    with pytest.raises(ModelError, match="no manifest"):
        PolicyRuntime(tmp_path / "nowhere")


def test_runtime_does_not_import_torch():
    code = ("import sys, export, export.runtime, export.manifest; "
            "bad = [m for m in sys.modules if m == 'torch' or m.startswith('torch.')]; "
            "assert not bad, bad")
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr


@pytest.mark.slow
def test_cli_export_writes_a_loadable_model(run_dir, tmp_path):
    out = tmp_path / "cli_model"
    proc = subprocess.run([sys.executable, "-m", "cli.main", "export", "--checkpoint", str(run_dir), "--out", str(out),
                           "--name", "cli"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    rt = PolicyRuntime(out, threads=1)
    assert rt.name == "cli" and rt.manifest["export"]["command"].startswith("planner export --checkpoint")
    proc = subprocess.run([sys.executable, "-m", "cli.main", "export", "--checkpoint", str(tmp_path), "--out",
                           str(out)], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "not a trained run" in proc.stderr


# ---------------------------------------------------------------------------------------------- shipped model


DEFAULT = REPO / "models" / "default"


@pytest.mark.slow
@pytest.mark.skipif(not (DEFAULT / "manifest.json").exists(), reason="models/default is not exported")
def test_default_model_loads_and_matches_its_run():
    rt = PolicyRuntime(DEFAULT, threads=1)
    seg = run_episode("synthetic_grid", 1, EpisodeConfig(num_agents=12, num_steps=160, egos_per_window=2))[0]
    # packed as the service packs for this model: its own feature config
    scene_inputs = runtime_inputs(segment_example(seg, load_map("synthetic_grid"), HORIZON, rt.feature_config))
    assert rt.manifest["evaluation"] is not None and rt.manifest["training"]["config"]["variant"]
    assert (DEFAULT / "model.onnx").stat().st_size < 8e6
    noise = rt.noise(0, 8, HORIZON, rt.num_components)
    res = rt.rollout(**scene_inputs, num_samples=8, horizon=HORIZON, noise=noise)
    assert np.isfinite(res.poses).all() and np.isfinite(res.log_probs).all()
    run = REPO / rt.manifest["training"]["run"]
    assert (run / "checkpoint.pt").exists(), f"{run} (committed beside models/default) is missing"
    from training.closed_loop import LearnedPolicy

    ref = reference_rollout(LearnedPolicy(run).policy, **scene_inputs, noise=noise)
    np.testing.assert_allclose(res.poses, ref.poses[0].numpy(), atol=1e-4, rtol=0)
    np.testing.assert_allclose(res.log_probs, ref.log_probs[0].numpy(), atol=1e-3, rtol=1e-4)


def test_the_default_models_run_is_committed_not_ignored():
    """The run beside models/default must travel with a clone: a run kept only in the working tree (``/runs/*`` is
    ignored unless .gitignore lets it through) passes the test above here and fails it on CI's clean clone."""
    if not (REPO / ".git").exists() or shutil.which("git") is None:
        pytest.skip("not a git checkout")
    run = json.loads((DEFAULT / "manifest.json").read_text())["training"]["run"]
    for name in ("config.json", "checkpoint.pt", "best.pt"):
        path = f"{run}/{name}"
        if not (REPO / path).exists() and name == "best.pt":
            continue
        ignored = subprocess.run(["git", "-C", str(REPO), "check-ignore", "-q", path], check=False).returncode == 0
        assert not ignored, f"{path} is git-ignored: a clean clone lacks the default model's run (.gitignore)"


@pytest.mark.parametrize(("step", "route_frame", "curvature"),
                         [("fused", True, True), ("fused", True, False), ("fused", False, True),
                          pytest.param("traced", False, True, marks=pytest.mark.slow)])
def test_residual_action_route_frame_policy_exports_with_parity(step, route_frame, curvature):
    """Residual actions (means = previous action + the head's change) and the route-frame ego features
    survive export: the one-graph rollout equals Policy.rollout (torch eager), and its means follow the
    previous action. (The traced step takes no route points: route-frame policies export fused only.) Both
    route-frame geometries: the route polygon and circle (new) and the vertex tangent (older models)."""
    torch.manual_seed(3)
    cfg = dataclasses.replace(TINY_POLICY, residual_actions=True,
                              encoder=dataclasses.replace(TINY_POLICY.encoder, route_frame=route_frame,
                                                          route_frame_curvature=curvature))
    policy = Policy(cfg).eval()
    assert policy.encoder.ego.dense1.in_features == (8 if route_frame else 5)
    with torch.no_grad():
        policy.head.weight.mul_(5.0)
    model = export_graphs(policy, FeatureConfig(), step=step).model
    out, inputs, ref, motions = onnx_and_torch_rollouts(policy, model, seed=7)
    np.testing.assert_allclose(out["poses"], ref.poses[0].numpy(), atol=1e-4, rtol=0)
    np.testing.assert_allclose(out["actions"], ref.actions[0].numpy(), atol=1e-5, rtol=0)
    _, means, _ = torch_gmm_along(policy, inputs, out["poses"], motions)
    assert_relative(out["means"], means)
    absolute = dataclasses.replace(cfg, residual_actions=False)
    plain = Policy(absolute).eval()
    plain.load_state_dict(policy.state_dict())
    plain.action_scale.copy_(policy.action_scale)
    _, plain_means, _ = torch_gmm_along(plain, inputs, out["poses"], motions)
    np.testing.assert_allclose(means - plain_means, np.broadcast_to(motions[:, :-1, None, :], means.shape), atol=1e-5)
