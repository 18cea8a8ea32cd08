"""Run an exported policy (``planner export``) with numpy + onnxruntime: S closed-loop samples in one call.

No torch here, not even transitively (the service imports this). ``PolicyRuntime(model_dir)`` reads
``manifest.json``, checks that the ONNX file exists, that its sha256 is the manifest's and that the
session's input/output names, shapes and dtypes are the manifest's, and raises ``ModelError`` otherwise.

Session settings (chosen, not defaulted): ``intra_op_num_threads = threads`` and one inter-op thread with
sequential execution (the graph is a chain of small ops; parallel branches would only contend for the
same cores); full graph optimisation (``ORT_ENABLE_ALL``: GELU and MatMul+Transpose fusions apply inside
the ``Loop`` body too); idle worker threads do not spin, because the service shares its cores with request
handling and other requests (``bench/export.py`` on the shared 2-core machine: 2 threads spinning were
slower than 2 threads not spinning, and 1 thread was fastest of all; see bench/results/export.md).
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from core.features import PackedFeatures, feature_config_from_dict
from export.manifest import ModelError, io_spec, read_manifest, sha256_bytes

__all__ = ["ModelError", "PolicyRuntime", "RolloutRequest", "RolloutResult"]

_GUMBEL_EPS = 1e-9          # as training.gmm.gumbel_from_uniform


@dataclass(frozen=True)
class RolloutResult:
    """poses (S, T + 1, 3) float64 scene frame [x, y, heading], index 0 = the current pose; actions (S, T, 3)
    AV-frame delta actions [dx_m, dy_m, dheading_rad]; log_probs (S, T) log pi(a_t | s_t); timing_ms."""

    poses: np.ndarray
    actions: np.ndarray
    log_probs: np.ndarray
    timing_ms: dict[str, float]


def session_options(threads: int) -> ort.SessionOptions:
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.log_severity_level = 3
    return so


class PolicyRuntime:
    """``threads``: onnxruntime intra-op threads per run. ``splits``: a rollout's samples are cut into this
    many groups run side by side on the one session (samples are independent given the scene, so the result
    is the same; onnxruntime releases the GIL). The step's ops are too small for intra-op threads to pay
    (bench/results/export.md), but two halves of 32 samples on 2 cores take 33 instead of 51 ms."""

    def __init__(self, model_dir: str | Path, threads: int = 1, splits: int = 1):
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        if splits < 1:
            raise ValueError(f"splits must be >= 1, got {splits}")
        self.model_dir = Path(model_dir)
        self.manifest: dict[str, Any] = read_manifest(self.model_dir)
        m = self.manifest
        entry = m["files"]["model"]
        path = self.model_dir / entry["path"]
        if not path.is_file():
            raise ModelError(f"{path}: model file missing (listed in {self.model_dir / 'manifest.json'})")
        data = path.read_bytes()
        digest = sha256_bytes(data)
        if digest != entry["sha256"] or digest != m["sha256"]:
            raise ModelError(f"{path}: sha256 {digest} does not match the manifest's {entry['sha256']} "
                             "(corrupt or replaced file)")
        try:
            self.session = ort.InferenceSession(data, session_options(threads), providers=["CPUExecutionProvider"])
        except Exception as e:                   # onnxruntime raises its own exception types
            raise ModelError(f"{path}: onnxruntime cannot load it: {e}") from None
        for kind, actual in (("inputs", io_spec(self.session.get_inputs())),
                             ("outputs", io_spec(self.session.get_outputs()))):
            if actual != m[kind]:
                raise ModelError(f"{path}: {kind} {_spec_diff(m[kind], actual)} (manifest vs session)")
        self.feature_config = feature_config_from_dict(m["feature_config"])
        self.name: str = m["name"]
        self.version: str = m["version"]
        self.sha256: str = digest
        self.max_samples: int = int(m["limits"]["max_samples"])
        self.max_horizon_steps: int = int(m["limits"]["max_horizon_steps"])
        self.dt_s: float = float(m["dt_s"])
        self.num_components: int = int(m["num_components"])
        self.uses_route: bool = bool(m["uses_route"])
        self.threads = threads
        self.splits = splits
        self._pool = ThreadPoolExecutor(splits - 1, thread_name_prefix="rollout") if splits > 1 else None
        self._input_names = [i["name"] for i in m["inputs"]]
        self.batched_session = self._load_batched(threads)

    def _load_batched(self, threads: int) -> ort.InferenceSession | None:
        """The B-scene graph (``export.batched_export``), when the manifest lists one (files.batched), checked
        as the model is: sha256, I/O spec (``batched.inputs`` / ``outputs``)."""
        m = self.manifest
        entry = m["files"].get("batched")
        if entry is None:
            return None
        path = self.model_dir / entry["path"]
        if not path.is_file():
            raise ModelError(f"{path}: batched model file missing (listed in {self.model_dir / 'manifest.json'})")
        data = path.read_bytes()
        if sha256_bytes(data) != entry["sha256"]:
            raise ModelError(f"{path}: sha256 {sha256_bytes(data)} does not match the manifest's {entry['sha256']} "
                             "(corrupt or replaced file)")
        try:
            session = ort.InferenceSession(data, session_options(threads), providers=["CPUExecutionProvider"])
        except Exception as e:                   # onnxruntime raises its own exception types
            raise ModelError(f"{path}: onnxruntime cannot load it: {e}") from None
        spec = m.get("batched", {})
        for kind, actual in (("inputs", io_spec(session.get_inputs())), ("outputs", io_spec(session.get_outputs()))):
            if actual != spec.get(kind):
                raise ModelError(f"{path}: batched {kind} {_spec_diff(spec.get(kind) or [], actual)} "
                                 "(manifest vs session)")
        return session

    @staticmethod
    def noise(seed: int, num_samples: int, horizon: int, num_components: int) -> tuple[np.ndarray, np.ndarray]:
        """(gumbel (S, T, K), normal (S, T, 3)) float32 from ``np.random.default_rng(seed)``: one seed, one
        set of samples (Gumbel noise as ``training.gmm.gumbel_from_uniform``)."""
        rng = np.random.default_rng(seed)
        u = np.clip(rng.random((num_samples, horizon, num_components)), _GUMBEL_EPS, 1.0 - _GUMBEL_EPS)
        gumbel = -np.log(-np.log(u))
        normal = rng.standard_normal((num_samples, horizon, 3))
        return gumbel.astype(np.float32), normal.astype(np.float32)

    def feeds(self, packed: PackedFeatures, agents_future: np.ndarray, agents_future_mask: np.ndarray,
              light_states: np.ndarray, gumbel: np.ndarray, normal: np.ndarray) -> dict[str, np.ndarray]:
        """The session's inputs (float32 / bool), shapes checked against the manifest."""
        f32, b = np.float32, np.bool_
        feeds = {
            "ego": packed.ego.astype(f32), "ego_mask": packed.ego_mask.astype(b),
            "agents": packed.agents.astype(f32), "agents_mask": packed.agents_mask.astype(b),
            "roadgraph": packed.roadgraph.astype(f32), "roadgraph_mask": packed.roadgraph_mask.astype(b),
            "lights": packed.lights.astype(f32), "lights_mask": packed.lights_mask.astype(b),
            "route": packed.route.astype(f32), "route_mask": packed.route_mask.astype(b),
            "agents_future": np.asarray(agents_future, f32), "agents_future_mask": np.asarray(agents_future_mask, b),
            "light_states": np.asarray(light_states, f32), "gumbel": np.asarray(gumbel, f32),
            "normal": np.asarray(normal, f32),
        }
        if "signs" in self._input_names:              # sign-prior models
            feeds["signs"], feeds["signs_mask"] = packed.signs.astype(f32), packed.signs_mask.astype(b)
        dims: dict[str, int] = {}
        for spec in self.manifest["inputs"]:
            x = feeds[spec["name"]]
            if x.ndim != len(spec["shape"]):
                raise ValueError(f"{spec['name']}: expected {len(spec['shape'])} dims {spec['shape']}, got {x.shape}")
            for want, got in zip(spec["shape"], x.shape, strict=True):
                if isinstance(want, int):
                    ok = want == got
                else:
                    ok = dims.setdefault(want, got) == got
                if not ok:
                    raise ValueError(f"{spec['name']}: expected shape {spec['shape']}, got {x.shape}"
                                     + (f" ({want} = {dims[want]})" if not isinstance(want, int) else ""))
        return feeds

    def run(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Raw session outputs by name (poses, actions, log_probs and the GMM per step)."""
        names = [o["name"] for o in self.manifest["outputs"]]
        return dict(zip(names, self.session.run(names, feeds), strict=True))

    def rollout_batch(self, requests: list[RolloutRequest]) -> list[RolloutResult]:
        """B scenes in one onnxruntime call of the batched graph (``export.batched_export``), cut into up to
        ``splits`` groups of scenes run side by side; each result equals ``rollout`` of the same request (same
        noise). All requests must share samples and horizon (``RolloutRequest.key``). Without a batched graph
        (older models): one ``rollout`` after the other."""
        if not requests:
            return []
        if len({r.key for r in requests}) != 1:
            raise ValueError(f"a batch needs one (num_samples, horizon), got {sorted({r.key for r in requests})}")
        if self.batched_session is None or len(requests) == 1:
            return [self.rollout(r.packed, r.agents_future, r.agents_future_mask, r.light_states, r.num_samples,
                                 r.horizon, noise=r.noise, seed=r.seed) for r in requests]
        t0 = time.perf_counter()
        feeds = [self.feeds(*self._checked(r)) for r in requests]
        t1 = time.perf_counter()
        names = ["poses", "actions", "log_probs"]
        session = self.batched_session

        def part(idx: np.ndarray) -> list[np.ndarray]:
            batch = {k: np.stack([feeds[i][k] for i in idx]) for k in feeds[0]}
            return session.run(names, batch)

        groups = np.array_split(np.arange(len(requests)), min(self.splits, len(requests)))
        if len(groups) == 1 or self._pool is None:
            out = part(groups[0])
        else:
            futures = [self._pool.submit(part, g) for g in groups[1:]]
            parts = [part(groups[0])] + [f.result() for f in futures]
            out = [np.concatenate([p[i] for p in parts]) for i in range(len(names))]
        t2 = time.perf_counter()
        timing = {"prepare": (t1 - t0) * 1e3, "rollout": (t2 - t1) * 1e3}
        return [RolloutResult(out[0][i].astype(np.float64), out[1][i].astype(np.float64),
                              out[2][i].astype(np.float64), dict(timing)) for i in range(len(requests))]

    def _checked(self, r: RolloutRequest) -> tuple:
        """``rollout``'s checks of one request; the arguments of ``feeds``."""
        num_samples, horizon = r.num_samples, r.horizon
        if not 1 <= num_samples <= self.max_samples:
            raise ValueError(f"num_samples must be in 1..{self.max_samples}, got {num_samples}")
        if not 1 <= horizon <= self.max_horizon_steps:
            raise ValueError(f"horizon must be in 1..{self.max_horizon_steps} steps, got {horizon}")
        for name, arr in (("agents_future", r.agents_future), ("agents_future_mask", r.agents_future_mask),
                          ("light_states", r.light_states)):
            if len(arr) < horizon:
                raise ValueError(f"{name} has {len(arr)} steps, the horizon needs {horizon}")
        noise = r.noise if r.noise is not None else self.noise(r.seed, num_samples, horizon, self.num_components)
        gumbel, normal = noise
        if gumbel.shape != (num_samples, horizon, self.num_components) or normal.shape != (num_samples, horizon, 3):
            raise ValueError(f"noise shapes {gumbel.shape}, {normal.shape}; expected "
                             f"{(num_samples, horizon, self.num_components)}, {(num_samples, horizon, 3)}")
        return (r.packed, r.agents_future[:horizon], r.agents_future_mask[:horizon], r.light_states[:horizon],
                gumbel, normal)

    def rollout(self, packed: PackedFeatures, agents_future: np.ndarray, agents_future_mask: np.ndarray,
                light_states: np.ndarray, num_samples: int, horizon: int,
                noise: tuple[np.ndarray, np.ndarray] | None = None, seed: int = 0) -> RolloutResult:
        """Closed loop: S samples x T steps from the packed AV state.

        Step k (0-based) sees the agents at time current + k (k = 0: ``packed.agents[:, -1]``; k >= 1:
        ``agents_future[k - 1]``, (T', N, 7) scene frame, T' >= T, rows beyond T unused) and
        ``light_states[k]`` ((T', L, 4) one-hot per packed light); the history steps see ``packed.agents``
        and the packed (current) light states. ``noise`` (gumbel (S, T, K), normal (S, T, 3)) or, when
        None, ``noise(seed, ...)``. Equals ``training.model.Policy.rollout`` for the same noise."""
        t0 = time.perf_counter()
        feeds = self.feeds(*self._checked(RolloutRequest(packed, agents_future, agents_future_mask, light_states,
                                                         num_samples, horizon, seed, noise)))
        t1 = time.perf_counter()
        names = ["poses", "actions", "log_probs"]
        groups = np.array_split(np.arange(num_samples), min(self.splits, num_samples))
        if len(groups) == 1 or self._pool is None:
            out = self.session.run(names, feeds)
        else:                                  # the first group on this thread, the others on the pool
            def part(rows: np.ndarray) -> list[np.ndarray]:
                return self.session.run(names, {**feeds, "gumbel": feeds["gumbel"][rows],
                                                "normal": feeds["normal"][rows]})
            futures = [self._pool.submit(part, rows) for rows in groups[1:]]
            parts = [part(groups[0])] + [f.result() for f in futures]
            out = [np.concatenate([p[i] for p in parts]) for i in range(len(names))]
        t2 = time.perf_counter()
        return RolloutResult(out[0].astype(np.float64), out[1].astype(np.float64), out[2].astype(np.float64),
                             {"prepare": (t1 - t0) * 1e3, "rollout": (t2 - t1) * 1e3})


@dataclass(frozen=True)
class RolloutRequest:
    """One scene's rollout in a batch (``PolicyRuntime.rollout_batch``): the arguments of ``rollout``."""

    packed: PackedFeatures
    agents_future: np.ndarray
    agents_future_mask: np.ndarray
    light_states: np.ndarray
    num_samples: int
    horizon: int
    seed: int = 0
    noise: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def key(self) -> tuple[int, int]:
        """Requests batch together when their samples and horizon agree."""
        return self.num_samples, self.horizon


def _spec_diff(want: list[dict], got: list[dict]) -> str:
    w = {s["name"]: s for s in want}
    g = {s["name"]: s for s in got}
    if list(w) != list(g):
        return f"names differ: {list(w)} vs {list(g)}"
    for name in w:
        if w[name] != g[name]:
            return f"{name!r} differs: {w[name]} vs {g[name]}"
    return "differ"
