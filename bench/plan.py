"""Benchmark POST /plan end to end against a real uvicorn server, with a naive torch baseline.

    python bench/plan.py --out bench/results/plan.json [--duration-s 20] [--concurrency 1 8] [--segments 16]
        [--planners learned rule hybrid] [--batching off on] [--data data/full | episodes]

``--batching off on``: the same levels against an unbatched server and a batched one (``PLANNER_BATCHING``,
``--batch-window-ms``, ``--max-batch``, ``--batch-concurrent-plans`` plans computing so that rollouts can
meet), both started first, the modes alternating level by level (off, on; then on, off; ...) so that a
change in the shared machine's load falls on both; the ratios batched / unbatched of p50, p99 and plans
per second reported.
``--data episodes``: no dataset, the snapshots of seeded simulated Town03 episodes (``bench/rollout.py``).

Server: ``uvicorn service.main:app`` in a subprocess (``PLANNER_MAPS=carla_Town03``, ``models/default``,
``PLANNER_ONNX_THREADS=--onnx-threads``), started and loaded before anything is timed. Requests: real
snapshots (``service.snapshot.plan_request_from_segment``) of the first ``--segments`` Town03 segments of
the unbiased test set of ``--data``, 32 samples x 6 s, all candidates returned (the default). Each
concurrency level runs ``--duration-s`` seconds after ``--warmup`` requests for each ``options.planner`` of
``--planners`` (the learned policy, the rule planner, both ranked together), in the same run against the
same server and snapshots, so their latencies are comparable as ratios: C client threads, one
keep-alive httpx client each, cycling through the snapshots. Latency = wall time around ``client.post``
(serialisation, HTTP, the whole pipeline, the response's JSON parse). Per-stage times: the server's
``timing_ms`` (p50 and mean over the requests of the 1-client run).

Baseline, same run, same machine: the checkpoint the model was exported from (``--run``, default the
manifest's ``training.run``; ``training.model.Policy``), torch eager, the *naive* encoder form (everything
re-encoded in the AV frame at every step), a Python loop over the 90 steps (``Policy.rollout``), 32 samples,
``--torch-threads`` threads, on the same packed inputs and noise as the service's rollout of one snapshot (median of
``--baseline-repeats``); the efficient torch form and the ONNX runtime on the same inputs are timed too.
Reported: the baseline over the service's /plan p50 (1 client), and the rollout alone (ONNX vs torch).
The trajectories of all three are compared (max |difference| of the poses).

Writes the JSON to ``--out`` and a markdown summary next to it (``.md``).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shlex
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import _machine  # bench/_machine.py: shared by every benchmark
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
GOAL = {"clients": 1, "max_p50_ms": 40.0, "max_p99_ms": 80.0}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def percentiles(x) -> dict:
    a = np.asarray(x, dtype=np.float64)
    if len(a) == 0:
        return {"n": 0}
    return {"n": len(a), "p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
            "p99": float(np.percentile(a, 99)), "mean": float(a.mean()), "max": float(a.max())}


def snapshots(data: str, count: int, samples: int, horizon_s: float) -> list[dict]:
    if data == "episodes":          # no dataset: seeded simulated Town03 episodes (bench/rollout.py's)
        from rollout import snapshot_bodies

        return snapshot_bodies(count, samples, horizon_s)
    from core.data import test_sets
    from core.data.reader import DatasetReader
    from service.snapshot import plan_request_from_segment

    reader = DatasetReader(data)
    bodies = []
    for case in test_sets.select(reader, "unbiased", limit=2000):
        seg = reader[case.index]
        if seg.map_id == "carla_Town03":
            bodies.append(plan_request_from_segment(seg, num_samples=samples, horizon_s=horizon_s))
            if len(bodies) >= count:
                break
    return bodies


def start_server(onnx_threads: int, max_concurrent: int, extra_env: dict | None = None, tag: str = ""
                 ) -> tuple[subprocess.Popen, str, Path]:
    port = free_port()
    log = ROOT / "bench" / "results" / f".plan_server{'_' + tag if tag else ''}.log"
    env = {**os.environ, "PLANNER_MAPS": "carla_Town03", "PLANNER_ONNX_THREADS": str(onnx_threads),
           "PLANNER_MAX_CONCURRENT_PLANS": str(max_concurrent), **(extra_env or {})}
    proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "service.main:app", "--host", "127.0.0.1", "--port",
                             str(port), "--log-level", "warning"], cwd=ROOT, env=env,
                            stdout=log.open("w"), stderr=subprocess.STDOUT)
    return proc, f"http://127.0.0.1:{port}", log


def wait_ready(proc: subprocess.Popen, url: str, log: Path, timeout_s: float = 300.0) -> None:
    import httpx

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"server exited ({proc.returncode}):\n{log.read_text()}")
        try:
            if httpx.get(url + "/readyz", timeout=5).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise SystemExit(f"server not ready after {timeout_s} s:\n{log.read_text()}")


def load_level(url: str, bodies: list[dict], clients: int, duration_s: float, warmup: int,
               planner: str = "learned") -> dict:
    """C threads posting snapshots for duration_s; latency per request and the server's stage times."""
    import httpx

    bodies = [{**b, "options": {**b["options"], "planner": planner}} for b in bodies]

    with httpx.Client(base_url=url, timeout=120) as c:
        for i in range(warmup):
            assert c.post("/plan", json=bodies[i % len(bodies)]).status_code == 200
    lat, stages, errors, valid_fraction, fallbacks = [], [], [], [], []
    lock = threading.Lock()
    stop_at = time.monotonic() + duration_s

    def worker(k: int) -> None:
        with httpx.Client(base_url=url, timeout=120) as c:
            i = k
            while time.monotonic() < stop_at:
                body = bodies[i % len(bodies)]
                t0 = time.perf_counter()
                r = c.post("/plan", json=body)
                out = r.json()
                ms = 1e3 * (time.perf_counter() - t0)
                with lock:
                    if r.status_code == 200:
                        lat.append(ms)
                        stages.append(out["timing_ms"])
                        valid_fraction.append(out["num_valid"] / (out["num_samples"] + out.get("num_proposals", 0)))
                        fallbacks.append(out["fallback"])
                    else:
                        errors.append(r.status_code)
                i += clients

    t0 = time.perf_counter()
    threads = [threading.Thread(target=worker, args=(k,)) for k in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    names = sorted({k for s in stages for k in s})
    return {"planner": planner, "clients": clients, "requests": len(lat), "errors": errors, "wall_s": wall,
            "throughput_rps": len(lat) / wall, "latency_ms": percentiles(lat),
            "valid_fraction_mean": float(np.mean(valid_fraction)) if valid_fraction else None,
            "fallback_rate": float(np.mean(fallbacks)) if fallbacks else None,
            "stages_ms": {n: {"p50": float(np.median([s[n] for s in stages if n in s])),
                              "mean": float(np.mean([s[n] for s in stages if n in s]))} for n in names}}


def rollout_inputs(body: dict):
    """The service's own path from a request to the rollout's inputs (route, pack, futures, lights)."""
    from core.maps import load_map
    from export.runtime import PolicyRuntime
    from service.api.schemas import PlanRequest
    from service.planning.pipeline import MapBundle, routes_for
    from service.planning.scene import agent_futures, light_one_hot, model_futures, scene_arrays

    runtime = PolicyRuntime(ROOT / "models" / "default", threads=1)
    req = PlanRequest.model_validate(body)
    bundle = MapBundle.build(load_map(req.map_id))
    sc = scene_arrays(req)
    cur = sc.ego_hist[-1]
    route = routes_for(bundle.router, (cur[0], cur[1], cur[2]), req.goal, 1)[0]
    from core.features import pack

    packed = pack(bundle.road_map, sc.ego_hist, sc.others_hist, sc.others_valid, sc.others_ids, sc.light_ids,
                  sc.light_states, route.polyline, runtime.feature_config)
    horizon = req.options.horizon_steps
    states, valid = agent_futures(req, horizon)
    fut, mask = model_futures(packed, sc, states, valid)
    return runtime, packed, fut, mask, light_one_hot(packed, sc, horizon), req.options.num_samples, horizon


def torch_rollout(policy, packed, fut, mask, lights, noise, naive: bool) -> np.ndarray:
    """``Policy.rollout`` (torch eager, per-step Python loop) on the service's inputs: poses (S, T + 1, 3)."""
    import torch

    from training.inputs import StaticInputs, StepInputs, av_track_from_packed

    t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32))  # noqa: E731
    b = lambda a: torch.as_tensor(np.asarray(a, dtype=bool))  # noqa: E731
    horizon = noise[1].shape[1]
    h = packed.ego.shape[0]
    static = StaticInputs(t(packed.roadgraph)[None], b(packed.roadgraph_mask)[None], t(packed.route)[None],
                          b(packed.route_mask)[None], t(packed.lights)[None], b(packed.lights_mask)[None],
                          t(packed.signs)[None], b(packed.signs_mask)[None])
    track = av_track_from_packed(t(packed.ego)[None], b(packed.ego_mask)[None])
    # steps [0, H - 1 + T): the history, then the agents at current + k for rollout step k (k = 0: the
    # packed current state), light states held over the history (as the export does)
    agents = torch.cat([t(packed.agents).transpose(0, 1), t(fut)[: horizon - 1]], 0)
    amask = torch.cat([b(packed.agents_mask).transpose(0, 1), b(mask)[: horizon - 1]], 0)
    light = torch.cat([t(packed.lights)[:, 4:8][None].expand(h - 1, -1, -1), t(lights)[:horizon]], 0)
    with torch.no_grad():
        cache = policy.encode_static(static, naive=naive)
        dyn = policy.encode_dynamic(cache, StepInputs(agents[None], amask[None], light[None]))
        ro = policy.rollout(cache, dyn, track, (t(noise[0])[None], t(noise[1])[None]))
    return ro.poses[0].double().numpy()


def median_ms(fn, repeats: int) -> tuple[float, object]:
    out = fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        ts.append(1e3 * (time.perf_counter() - t0))
    return float(np.median(ts)), out


def baseline(body: dict, run_dir: Path, repeats: int, torch_threads: int) -> dict:
    import torch

    from training.closed_loop import LearnedPolicy

    torch.set_num_threads(torch_threads)
    runtime, packed, fut, mask, lights, samples, horizon = rollout_inputs(body)
    noise = runtime.noise(body["options"]["seed"], samples, horizon, runtime.num_components)
    policy = LearnedPolicy(run_dir).policy
    naive_ms, naive = median_ms(lambda: torch_rollout(policy, packed, fut, mask, lights, noise, True), repeats)
    eff_ms, eff = median_ms(lambda: torch_rollout(policy, packed, fut, mask, lights, noise, False), repeats)
    onnx_ms, res = median_ms(lambda: runtime.rollout(packed, fut, mask, lights, samples, horizon, noise=noise),
                             max(repeats, 5))
    return {"run": str(run_dir.relative_to(ROOT)), "samples": samples, "horizon_steps": horizon,
            "torch_threads": torch_threads, "repeats": repeats,
            "torch_naive_rollout_ms": naive_ms, "torch_efficient_rollout_ms": eff_ms, "onnx_rollout_ms": onnx_ms,
            "max_abs_pose_diff": {"onnx_vs_torch_naive": float(np.abs(res.poses - naive).max()),
                                  "onnx_vs_torch_efficient": float(np.abs(res.poses - eff).max())}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--data", default="data/full")
    p.add_argument("--segments", type=int, default=16)
    p.add_argument("--samples", type=int, default=32)
    p.add_argument("--horizon-s", type=float, default=6.0)
    p.add_argument("--concurrency", type=int, nargs="+", default=[1, 8])
    p.add_argument("--duration-s", type=float, default=20.0)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--planners", nargs="+", choices=("learned", "rule", "hybrid"),
                   default=["learned", "rule", "hybrid"], help="options.planner, each at every concurrency")
    p.add_argument("--onnx-threads", type=int, default=1)
    p.add_argument("--max-concurrent-plans", type=int, default=2)
    p.add_argument("--max-admitted-plans", type=int, default=64, help="above the most clients: latency, not "
                                                                      "load shedding, is measured")
    p.add_argument("--batching", nargs="+", choices=("off", "on"), default=["off"],
                   help="PLANNER_BATCHING, each mode its own server in turn (on: the batcher's settings below)")
    p.add_argument("--batch-window-ms", type=float, default=4.0)
    p.add_argument("--max-batch", type=int, default=8)
    p.add_argument("--batch-concurrent-plans", type=int, default=8,
                   help="PLANNER_MAX_CONCURRENT_PLANS with batching on (a batch holds at most that many)")
    p.add_argument("--torch-threads", type=int, default=1)
    p.add_argument("--baseline-repeats", type=int, default=3)
    p.add_argument("--run", type=Path, help="the torch baseline's run (default: the one models/default was "
                                           "exported from, its manifest's training.run)")
    args = p.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    if args.run is None:
        args.run = Path(json.loads((ROOT / "models" / "default" / "manifest.json").read_text())["training"]["run"])
    args.run = (ROOT / args.run).resolve()

    machine = _machine.machine_info("onnxruntime", "fastapi", "uvicorn", "torch")
    bodies = snapshots(args.data, args.segments, args.samples, args.horizon_s)
    levels = []
    servers = {}                    # one server per mode, all loaded first; the modes alternate level by level
    try:                            # (so a change in the machine's load hits both alike)
        for batching in args.batching:
            env = {"PLANNER_MAX_ADMITTED_PLANS": str(args.max_admitted_plans)}
            concurrent = args.max_concurrent_plans
            if batching == "on":
                env.update(PLANNER_BATCHING="true", PLANNER_BATCH_WINDOW_MS=str(args.batch_window_ms),
                           PLANNER_MAX_BATCH=str(args.max_batch))
                concurrent = args.batch_concurrent_plans
            servers[batching] = (*start_server(args.onnx_threads, concurrent, env, tag=batching), concurrent)
        for proc, url, log, _ in servers.values():
            wait_ready(proc, url, log)
        k = 0
        for planner in args.planners:
            for c in args.concurrency:
                modes = list(servers) if k % 2 == 0 else list(reversed(servers))
                k += 1
                for batching in modes:
                    _, url, _, concurrent = servers[batching]
                    levels.append({"batching": batching, "max_concurrent_plans": concurrent,
                                   **load_level(url, bodies, c, args.duration_s, args.warmup, planner)})
    finally:
        for proc, _, log, _ in servers.values():
            proc.terminate()
            proc.wait(30)
            log.unlink(missing_ok=True)
    order = {m: i for i, m in enumerate(args.batching)}
    levels.sort(key=lambda lv: (order[lv["batching"]], args.planners.index(lv["planner"]),
                                args.concurrency.index(lv["clients"])))
    base = baseline(bodies[0], args.run, args.baseline_repeats, args.torch_threads)
    first = [lv for lv in levels if lv["batching"] == args.batching[0]]
    one = next((lv for lv in first if lv["clients"] == 1 and lv["planner"] == args.planners[0]), first[0])
    p50 = {lv["planner"]: lv["latency_ms"]["p50"] for lv in first if lv["clients"] == one["clients"]}
    out = {
        "command": shlex.join([Path(sys.executable).name, *sys.argv]),
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "machine": {**machine, "loadavg_at_end": list(os.getloadavg())},
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "requests": {"map": "carla_Town03", "test_set": "unbiased", "segments": [b["meta"]["segment_id"]
                                                                                 for b in bodies],
                     "return_candidates": "all"},
        "levels": levels,
        "baseline": base,
        "planner_p50_over_learned": ({k: v / p50["learned"] for k, v in p50.items()} if "learned" in p50 else {}),
        "ratios": {"torch_naive_rollout_over_plan_p50": base["torch_naive_rollout_ms"] / one["latency_ms"]["p50"],
                   "torch_naive_over_onnx_rollout": base["torch_naive_rollout_ms"] / base["onnx_rollout_ms"],
                   "torch_efficient_over_onnx_rollout": base["torch_efficient_rollout_ms"] / base["onnx_rollout_ms"]},
        "goal": {**GOAL, "met": one["latency_ms"]["p50"] <= GOAL["max_p50_ms"]
                 and one["latency_ms"]["p99"] <= GOAL["max_p99_ms"]},
        "batched_over_unbatched": batching_ratios(levels),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    md = render(out)
    args.out.with_suffix(".md").write_text(md)
    print(md)
    return 0


def batching_ratios(levels: list[dict]) -> list[dict]:
    """Per planner and clients: batched / unbatched p50, p99 and plans per second (same run, same snapshots)."""
    out = []
    for on in (lv for lv in levels if lv["batching"] == "on"):
        off = next((lv for lv in levels if lv["batching"] == "off" and lv["planner"] == on["planner"]
                    and lv["clients"] == on["clients"]), None)
        if off is None or not on["requests"] or not off["requests"]:
            continue
        out.append({"planner": on["planner"], "clients": on["clients"],
                    "p50": on["latency_ms"]["p50"] / off["latency_ms"]["p50"],
                    "p99": on["latency_ms"]["p99"] / off["latency_ms"]["p99"],
                    "plans_per_s": on["throughput_rps"] / off["throughput_rps"]})
    return out


def render(out: dict) -> str:
    m = out["machine"]
    lines = [f"# /plan benchmark\n\nCommand: `{out['command']}` ({out['created']}); {m['cpu_affinity']} CPU(s), "
             f"load average {m['loadavg_at_start']} at start, {m['loadavg_at_end']} at end (the machine is "
             f"shared: other processes' load inflates every time here); onnxruntime {m['onnxruntime']}.\n",
             f"Requests: {len(out['requests']['segments'])} Town03 snapshots of the unbiased test set, "
             f"{out['config']['samples']} samples x {out['config']['horizon_s']} s, all candidates returned.\n",
             "| batching | planner | clients | requests | req/s | p50 ms | p90 ms | p99 ms | p50 / learned p50 | "
             "valid % | fallback % | errors |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for lv in out["levels"]:
        q = lv["latency_ms"]
        mode = lv.get("batching", "off")
        base = next((b for b in out["levels"] if b["planner"] == "learned" and b["clients"] == lv["clients"]
                     and b.get("batching", "off") == mode), None)
        ratio = f"{q['p50'] / base['latency_ms']['p50']:.2f}" if base else "-"
        lines.append(f"| {mode} | {lv.get('planner', 'learned')} | {lv['clients']} | {lv['requests']} | "
                     f"{lv['throughput_rps']:.1f} | {q['p50']:.1f} | {q['p90']:.1f} | {q['p99']:.1f} | {ratio} | "
                     f"{100 * lv['valid_fraction_mean']:.0f} | {100 * lv['fallback_rate']:.0f} | {len(lv['errors'])} |")
    if out.get("batched_over_unbatched"):
        c = out["config"]
        lines += ["", f"Batched / unbatched (PLANNER_BATCHING, window {c['batch_window_ms']} ms, at most "
                  f"{c['max_batch']} per batch, {c['batch_concurrent_plans']} plans computing; unbatched: "
                  f"{c['max_concurrent_plans']}), same run and snapshots:", "",
                  "| planner | clients | p50 ratio | p99 ratio | plans/s ratio |", "|---|---:|---:|---:|---:|"]
        lines += [f"| {r['planner']} | {r['clients']} | {r['p50']:.2f} | {r['p99']:.2f} | {r['plans_per_s']:.2f} |"
                  for r in out["batched_over_unbatched"]]
    first_mode = out["levels"][0].get("batching", "off")
    one = next((lv for lv in out["levels"] if lv["clients"] == 1 and lv.get("batching", "off") == first_mode),
               out["levels"][0])
    lines += ["", f"Candidates ({one['planner']}, 1 client): {100 * one['valid_fraction_mean']:.0f} % pass every check "
              f"on average; the fallback is selected in {100 * one['fallback_rate']:.0f} % of the requests.", "",
              f"Per stage, {one['clients']} client (server's timing_ms, p50 / mean ms):", ""]
    per = [lv for lv in out["levels"] if lv["clients"] == one["clients"]]
    lines += ["| stage | " + " | ".join(f"{lv.get('planner', 'learned')} ({lv.get('batching', 'off')})"
                                         for lv in per) + " |",
              "|---" + "|---:" * len(per) + "|"]
    for name in sorted({k for lv in per for k in lv["stages_ms"]}):
        cells = [f"{lv['stages_ms'][name]['p50']:.2f} / {lv['stages_ms'][name]['mean']:.2f}"
                 if name in lv["stages_ms"] else "-" for lv in per]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    b, r = out["baseline"], out["ratios"]
    lines += ["", f"Baseline ({b['run']}, torch eager, {b['torch_threads']} threads, {b['samples']} x "
              f"{b['horizon_steps']} steps, median of {b['repeats']}): naive per-step rollout "
              f"{b['torch_naive_rollout_ms']:.0f} ms, efficient {b['torch_efficient_rollout_ms']:.0f} ms; ONNX "
              f"rollout {b['onnx_rollout_ms']:.0f} ms. Max |pose difference| ONNX vs torch: "
              f"{b['max_abs_pose_diff']['onnx_vs_torch_naive']:.2e} (naive), "
              f"{b['max_abs_pose_diff']['onnx_vs_torch_efficient']:.2e} (efficient).", "",
              f"Naive torch rollout / service /plan p50: {r['torch_naive_rollout_over_plan_p50']:.1f}x; "
              f"naive torch / ONNX rollout: {r['torch_naive_over_onnx_rollout']:.1f}x; efficient torch / ONNX: "
              f"{r['torch_efficient_over_onnx_rollout']:.1f}x.", "",
              f"Goal (p50 <= {GOAL['max_p50_ms']:.0f} ms and p99 <= {GOAL['max_p99_ms']:.0f} ms at 1 client on "
              f"2 cores): {'met' if out['goal']['met'] else 'NOT met'} on this run.", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
