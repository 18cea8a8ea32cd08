"""``planner loadtest``: test-set snapshots replayed against ``POST /plan`` of one or two targets
(``service.loadtest``): latency, errors and plan quality, written as NAME.json and NAME.md."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cli.args import PLANNER_NAMES, dataset_root, positive_float, positive_int
from core.errors import PlannerError


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--url", required=True, metavar="URL", help="the planning service, e.g. http://127.0.0.1:8000")
    p.add_argument("--model", metavar="NAME",
                   help="the model of --url to send to, by name (options.model; GET /models; default: its default)")
    p.add_argument("--compare", metavar="URL2",
                   help="a second service: the same snapshots go to both, the report puts them side by side")
    p.add_argument("--planner", choices=PLANNER_NAMES,
                   help="options.planner of every request (default: the service's default, rule); comparing "
                        "models needs learned or hybrid")
    p.add_argument("--compare-model", metavar="NAME",
                   help="the second target's model by name: on --compare, or without it on the same service as "
                        "--url (two models of one service side by side)")
    p.add_argument("--data", required=True, type=dataset_root, metavar="DIR",
                   help="dataset root (planner gen-data): a path or an fsspec URL")
    p.add_argument("--test-set", default="unbiased",
                   choices=("unbiased", "route_generalization", "interactive", "unseen_town"),
                   help="where the snapshots come from (default unbiased)")
    p.add_argument("--limit", type=positive_int, default=50, metavar="N",
                   help="distinct snapshots, replayed in a cycle (default 50; only maps the service serves)")
    p.add_argument("--concurrency", type=positive_int, default=1, metavar="C",
                   help="clients (closed loop) or most requests in flight (with --rate) (default 1)")
    p.add_argument("--duration", type=positive_float, default=30.0, metavar="S",
                   help="seconds of sending per service (default 30)")
    p.add_argument("--rate", type=positive_float, metavar="R",
                   help="open loop: R requests/s on a fixed schedule (default: closed loop)")
    p.add_argument("--num-samples", type=positive_int, default=32, metavar="N", help="samples per request (32)")
    p.add_argument("--horizon", type=positive_float, default=6.0, metavar="S", help="plan horizon in s (6)")
    p.add_argument("--timeout", type=positive_float, default=60.0, metavar="S", help="per-request timeout (60 s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the snapshot draw (default 0)")
    p.add_argument("--out", required=True, type=Path, metavar="reports/NAME", help="write NAME.json and NAME.md")


def run(args: argparse.Namespace) -> int:
    import shlex

    from core.data.reader import DatasetReader
    from service import loadtest as lt

    targets = [(args.url, args.model)]
    if args.compare or args.compare_model:
        targets.append((args.compare or args.url, args.compare_model))
    if len(targets) == 2 and targets[0] == targets[1]:
        raise PlannerError("--compare/--compare-model name the same service and model as --url/--model")
    urls = [u for u, _ in targets]
    served = lt.served_maps(args.url)          # None: the service does not say; send everything
    snapshots = lt.load_snapshots(args.data, args.test_set, args.limit, args.seed, maps=served,
                                  num_samples=args.num_samples, horizon_s=args.horizon, planner=args.planner)
    if not snapshots:
        raise PlannerError(f"no {args.test_set} snapshots in {args.data}"
                           + (f" on the maps {args.url} serves ({', '.join(served)})" if served else ""))
    print(f"{len(snapshots)} {args.test_set} snapshots from {args.data}; {args.duration:g} s per service, "
          f"concurrency {args.concurrency}" + (f", {args.rate:g} req/s" if args.rate else ", closed loop"))
    results = []
    for url, model in targets:
        res = lt.run_load(url, snapshots, args.concurrency, args.duration, args.rate, args.timeout, model=model)
        ld = lt.load_summary(res)
        lat = ld["latency_ms"]
        print(f"{url}{f' model {model}' if model else ''}: {ld['requests']} requests, {ld['ok']} ok, "
              f"{ld['achieved_rps']:.2f} req/s, "
              f"p50 {lat['p50']:.1f} ms, p99 {lat['p99']:.1f} ms, errors {ld['errors'] or 'none'}")
        results.append(res)
    settings = {"data": str(args.data), "dataset_id": DatasetReader(args.data).dataset_id, "test_set": args.test_set,
                "limit": args.limit, "seed": args.seed, "concurrency": args.concurrency, "duration_s": args.duration,
                "rate_hz": args.rate, "num_samples": args.num_samples, "horizon_s": args.horizon,
                "timeout_s": args.timeout, "urls": urls,
                "targets": [{"url": u, "model": m} for u, m in targets], "served_maps": served}
    report = lt.build_report(snapshots, results, settings, shlex.join(["planner", *sys.argv[1:]]))
    for path in lt.write_report(report, args.out):
        print(path)
    return 0
