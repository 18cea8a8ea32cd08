"""onnxruntime's profile of the ONNX rollout (``export.runtime.PolicyRuntime.rollout``): which nodes the time
goes to, on the same real-map snapshots as ``bench/rollout.py``.

    python bench/profile_rollout.py --models models/default /tmp/yf_model --out bench/results/profile_yield.json \
        [--snapshots 4] [--repeats 3] [--top 15]

Per model: one 1-thread session with ``SessionOptions.enable_profiling`` (the runtime's own options otherwise),
one warm-up call per snapshot, then ``--repeats`` calls per snapshot; the profile's node events ("kernel
time" of each node, the ``Loop`` body's nodes included, each once per step) summed per node and per op type,
divided by the number of timed calls: microseconds per rollout (the ``Loop`` node itself left out: its body's
nodes are counted), also per builder scope (``pre/yield``: ``export.yield_nodes.yield_request_nodes``,
``step/yield``: ``yield_nodes`` in the body; models exported before the scopes show none). Nodes inside the
``Loop`` body are marked ``loop`` (their names carry the body builder's ``step/`` prefix); the rest run once
per call. The profiler
adds its own overhead per node event, so read the shares, not the totals, against ``bench/rollout.py``.

Writes the JSON to ``--out`` and a markdown summary next to it (``.md``).
"""

from __future__ import annotations

import argparse
import collections
import datetime as dt
import json
import os
import shlex
import sys
import tempfile
from pathlib import Path

import _machine  # bench/_machine.py: shared by every benchmark
import rollout as rollout_bench  # bench/rollout.py: the snapshots and the model directories

ROOT = Path(__file__).resolve().parents[1]


def profile_model(model: Path, cases: list[dict], repeats: int, tmp: Path) -> dict:
    import onnxruntime as ort

    from export.runtime import PolicyRuntime, session_options

    rt = PolicyRuntime(model, threads=1, splits=1)
    so = session_options(1)
    so.enable_profiling = True
    so.profile_file_prefix = str(tmp / "ort_profile")
    data = (model / rt.manifest["files"]["model"]["path"]).read_bytes()
    session = ort.InferenceSession(data, so, providers=["CPUExecutionProvider"])
    feeds = []
    for c in cases:
        noise = rt.noise(c["seed"], c["num_samples"], c["horizon"], rt.num_components)
        req = rollout_bench_request(c, noise)
        feeds.append(rt.feeds(*rt._checked(req)))
    names = ["poses"]
    for f in feeds:                                  # warm-up, not counted
        session.run(names, f)
    for _ in range(repeats):
        for f in feeds:
            session.run(names, f)
    path = session.end_profiling()
    events = json.loads(Path(path).read_text())
    runs = [e for e in events if e.get("cat") == "Session" and e.get("name") == "model_run"]
    timed = runs[len(feeds):]                       # the warm-up runs first
    start_us = timed[0]["ts"] if timed else 0
    per_node: dict[str, float] = collections.defaultdict(float)
    per_op: dict[str, float] = collections.defaultdict(float)
    per_scope: dict[str, float] = collections.defaultdict(float)
    op_of: dict[str, str] = {}
    for e in events:
        if e.get("cat") != "Node" or not e.get("name", "").endswith("_kernel_time") or e["ts"] < start_us:
            continue
        node = e["name"][: -len("_kernel_time")]
        op = e.get("args", {}).get("op_name", "?")
        if op == "Loop":                 # its body's nodes have their own events: counted there
            continue
        per_node[node] += e["dur"]
        per_scope[scope_of(node)] += e["dur"]
        per_op[op] += e["dur"]
        op_of[node] = op
    calls = max(len(timed), 1)
    total = sum(per_node.values())
    run_us = sum(r["dur"] for r in timed) / calls

    def row(name: str, us: float) -> dict:
        return {"node": name, "op": op_of.get(name, "?"), "loop": name.startswith("step/"),
                "us_per_call": us / calls, "share": us / total if total else 0.0}

    nodes = sorted((row(n, us) for n, us in per_node.items()), key=lambda r: -r["us_per_call"])
    return {"model_dir": str(model), "sha256": rt.sha256, "calls": calls, "run_us_per_call": run_us,
            "node_us_per_call": total / calls,
            "outside_loop_us_per_call": sum(r["us_per_call"] for r in nodes if not r["loop"]),
            "loop_us_per_call": sum(r["us_per_call"] for r in nodes if r["loop"]),
            "scopes": sorted(({"scope": k, "us_per_call": us / calls, "share": us / total if total else 0.0}
                              for k, us in per_scope.items()), key=lambda r: -r["us_per_call"]),
            "nodes": nodes,
            "ops": sorted(({"op": o, "us_per_call": us / calls, "share": us / total if total else 0.0}
                           for o, us in per_op.items()), key=lambda r: -r["us_per_call"])}


def scope_of(node: str) -> str:
    """The builder scopes of a node's name: ``pre/yield/Sub_12`` -> ``pre/yield``; the ``Loop`` body's
    ``step/``, the outer graph's ``pre/`` (the request-static part) and ``post/``; ``prepare`` for the
    torch-exported prepare graph's nodes (no prefix)."""
    parts = node.split("/")
    if parts[0] not in ("pre", "step", "post"):
        return "prepare"
    return "/".join(parts[:2]) if len(parts) > 2 and parts[1] == "yield" else parts[0]


def rollout_bench_request(c: dict, noise):
    from export.runtime import RolloutRequest

    return RolloutRequest(c["packed"], c["agents_future"], c["agents_future_mask"], c["light_states"],
                          c["num_samples"], c["horizon"], noise=noise)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--models", nargs="+", required=True, help="model directories (or git:REV:DIR)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--snapshots", type=int, default=4)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--samples", type=int, default=32)
    p.add_argument("--horizon-s", type=float, default=6.0)
    p.add_argument("--top", type=int, default=15)
    args = p.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from export.runtime import PolicyRuntime

    machine = _machine.machine_info("onnxruntime")
    tmp = Path(tempfile.mkdtemp(prefix="bench_profile_"))
    dirs = [rollout_bench.model_dir(m, tmp) for m in args.models]
    config = PolicyRuntime(dirs[0], threads=1).feature_config
    cases = rollout_bench.rollout_inputs(rollout_bench.snapshot_bodies(args.snapshots, args.samples,
                                                                       args.horizon_s), config)
    per = []
    for spec, d in zip(args.models, dirs, strict=True):
        r = profile_model(d, cases, args.repeats, tmp)
        r["model_dir"] = spec
        per.append(r)
    out = {"command": shlex.join([Path(sys.executable).name, *sys.argv]),
           "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
           "machine": {**machine, "loadavg_at_end": list(os.getloadavg())},
           "config": {k: ([str(x) for x in v] if isinstance(v, list) else str(v) if isinstance(v, Path) else v)
                      for k, v in vars(args).items()},
           "snapshots": [c["segment_id"] for c in cases], "models": per}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    md = render(out, args.top)
    args.out.with_suffix(".md").write_text(md)
    print(md)
    return 0


def render(out: dict, top: int) -> str:
    m, c = out["machine"], out["config"]
    lines = [f"# onnxruntime profile of the ONNX rollout\n\nCommand: `{out['command']}` ({out['created']}); "
             f"{m['cpu_affinity']} CPU(s), load average {m['loadavg_at_start']} at start, {m['loadavg_at_end']} at "
             f"end; onnxruntime {m['onnxruntime']}, 1 thread, profiling on (its overhead is in the totals).\n",
             f"{len(out['snapshots'])} snapshots ({c['samples']} samples x {c['horizon_s']} s), {c['repeats']} "
             "timed calls each; microseconds per rollout call. `loop`: a node of the `Loop` body (summed over the "
             "steps), else once per call.\n"]
    for r in out["models"]:
        lines += [f"## {r['model_dir']} ({r['sha256'][:12]})\n",
                  f"model_run {r['run_us_per_call'] / 1e3:.1f} ms per call; node kernels "
                  f"{r['node_us_per_call'] / 1e3:.1f} ms: outside the Loop "
                  f"{r['outside_loop_us_per_call'] / 1e3:.1f} ms, in it "
                  f"{r['loop_us_per_call'] / 1e3:.1f} ms.\n",
                  "| scope | us / call | share |", "|---|---:|---:|"]
        lines += [f"| {g['scope']} | {g['us_per_call']:.0f} | {100 * g['share']:.1f} % |" for g in r["scopes"]]
        lines += ["", "| node | op | loop | us / call | share |", "|---|---|---|---:|---:|"]
        lines += [f"| {n['node']} | {n['op']} | {'loop' if n['loop'] else ''} | {n['us_per_call']:.0f} | "
                  f"{100 * n['share']:.1f} % |" for n in r["nodes"][:top]]
        lines += ["", "| op type | us / call | share |", "|---|---:|---:|"]
        lines += [f"| {o['op']} | {o['us_per_call']:.0f} | {100 * o['share']:.1f} % |" for o in r["ops"][:top]]
        lines.append("")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
