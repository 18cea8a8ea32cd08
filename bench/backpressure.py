"""A burst of concurrent clients against POST /plan, with and without back-pressure (``service.admission``).

    python bench/backpressure.py --data data/full --clients 64 --duration-s 20 --out bench/results/backpressure.json

Two uvicorn servers in turn, same snapshots, same run (``PLANNER_MAPS=carla_Town03``, ``models/default``,
``PLANNER_MAX_CONCURRENT_PLANS=2``): *unbounded* (``PLANNER_MAX_ADMITTED_PLANS=1024``: every request is
admitted and queues, as before the admission limit) and *bounded* (the default, ``--max-admitted``).
``--clients`` asyncio clients (one connection each, httpx) post real snapshots
(``service.snapshot.plan_request_from_segment``: 32 learned samples x 6 s; ``return_candidates=selected``,
so the clients' JSON parsing stays small next to the server's work on the shared cores) in a closed loop
for ``--duration-s``; a client answered 503 waits its ``Retry-After`` before the next request, as a
well-behaved client does; a request not answered in ``--timeout-s`` counts as a timeout. Reported per
mode: the share of 503s, their latency, the admitted plans' latency and rate, timeouts, other statuses.
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _machine  # bench/_machine.py
from plan import free_port, percentiles, snapshots, wait_ready  # bench/plan.py

ROOT = Path(__file__).resolve().parents[1]


def start(max_admitted: int) -> tuple[subprocess.Popen, str, Path]:
    port = free_port()
    log = Path(tempfile.gettempdir()) / f"backpressure_server_{port}.log"
    env = {**os.environ, "PLANNER_MAPS": "carla_Town03", "PLANNER_ONNX_THREADS": "1",
           "PLANNER_MAX_CONCURRENT_PLANS": "2", "PLANNER_MAX_ADMITTED_PLANS": str(max_admitted),
           "PLANNER_ACCESS_LOG": "false"}
    proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "service.main:app", "--host", "127.0.0.1", "--port",
                             str(port), "--log-level", "warning"], cwd=ROOT, env=env,
                            stdout=log.open("w"), stderr=subprocess.STDOUT)
    return proc, f"http://127.0.0.1:{port}", log


async def closed_loop(url: str, bodies: list[dict], clients: int, duration_s: float, timeout_s: float) -> dict:
    import httpx

    ok_ms: list[float] = []
    refused_ms: list[float] = []
    retry_after: list[int] = []
    timeouts = 0
    other: dict[str, int] = {}
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(base_url=url, timeout=timeout_s, limits=limits) as c:
        await asyncio.gather(*(c.get("/healthz") for _ in range(clients)))          # connections open
        stop_at = time.monotonic() + duration_s

        async def client(k: int) -> None:
            nonlocal timeouts
            i = k
            while time.monotonic() < stop_at:
                t0 = time.perf_counter()
                try:
                    r = await c.post("/plan", json=bodies[i % len(bodies)])
                except httpx.TimeoutException:
                    timeouts += 1
                    continue
                ms = 1e3 * (time.perf_counter() - t0)
                i += clients
                if r.status_code == 200:
                    ok_ms.append(ms)
                elif r.status_code == 503:
                    refused_ms.append(ms)
                    retry_after.append(int(r.headers["retry-after"]))
                    await asyncio.sleep(retry_after[-1])
                else:
                    other[str(r.status_code)] = other.get(str(r.status_code), 0) + 1

        t0 = time.perf_counter()
        await asyncio.gather(*(client(k) for k in range(clients)))
        wall_s = time.perf_counter() - t0
    n = len(ok_ms) + len(refused_ms) + timeouts + sum(other.values())
    return {"requests": n, "ok": len(ok_ms), "refused_503": len(refused_ms), "timeouts": timeouts, "other": other,
            "share_503": round(len(refused_ms) / max(n, 1), 4), "plans_per_s": round(len(ok_ms) / wall_s, 2),
            "ok_ms": percentiles(ok_ms), "refused_ms": percentiles(refused_ms),
            "retry_after_s": percentiles(retry_after), "wall_s": round(wall_s, 1)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True)
    p.add_argument("--clients", type=int, default=64)
    p.add_argument("--duration-s", type=float, default=20.0)
    p.add_argument("--timeout-s", type=float, default=10.0)
    p.add_argument("--max-admitted", type=int, default=16)
    p.add_argument("--segments", type=int, default=16)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()

    bodies = snapshots(args.data, args.segments, 32, 6.0)
    for b in bodies:
        b["options"].update(planner="learned", return_candidates="selected")
    result: dict = {"command": shlex.join(["python", "bench/backpressure.py", *sys.argv[1:]]),
                    "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
                    "machine": _machine.machine_info("onnxruntime", "fastapi", "uvicorn", "httpx"),
                    "clients": args.clients, "duration_s": args.duration_s, "snapshots": len(bodies), "modes": {}}
    for mode, limit in (("unbounded", 1024), ("bounded", args.max_admitted)):
        proc, url, log = start(limit)
        try:
            wait_ready(proc, url, log)
            import httpx

            with httpx.Client(base_url=url, timeout=120) as c:                   # warm-up
                for b in bodies[:4]:
                    assert c.post("/plan", json=b).status_code == 200
            out = asyncio.run(closed_loop(url, bodies, args.clients, args.duration_s, args.timeout_s))
        finally:
            proc.terminate()             # graceful: it finishes what it admitted (unbounded: every queued request)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        result["modes"][mode] = {"max_admitted": limit, **out}
        print(mode, json.dumps(out), flush=True)
    u, b = result["modes"]["unbounded"], result["modes"]["bounded"]
    if u["ok_ms"].get("n") and b["ok_ms"].get("n"):
        result["ratios_bounded_over_unbounded"] = {
            "admitted_p50": round(b["ok_ms"]["p50"] / u["ok_ms"]["p50"], 3),
            "admitted_p99": round(b["ok_ms"]["p99"] / u["ok_ms"]["p99"], 3),
            "plans_per_s": round(b["plans_per_s"] / max(u["plans_per_s"], 1e-9), 3)}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result.get("ratios_bounded_over_unbounded"), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
