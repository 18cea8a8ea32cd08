"""``planner eval`` and ``planner table``: a policy scored in closed loop on a test set (the paper's metrics),
and reports of the same segments side by side."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cli.args import PLANNER_NAMES, dataset_root, positive_float, positive_int
from core.errors import PlannerError


def configure_eval(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", required=True,
                   help="'playback' (the logged expert), 'constant_velocity' (a sanity baseline), 'rule' (the "
                        "PDM-Closed-style rule planner, core.planning.rule), 'service' (the AV driven by POST "
                        "/plan of the service at --url) or a trained run directory (planner train --out)")
    p.add_argument("--data", required=True, type=dataset_root, metavar="DIR",
                   help="dataset root (planner gen-data): a path or an fsspec URL")
    p.add_argument("--test-set", required=True,
                   choices=("unbiased", "route_generalization", "interactive", "unseen_town", "validation"),
                   help="the paper's test sets, unseen_town, or validation (val split: model selection only)")
    p.add_argument("--route", choices=("logged", "novel"), default="logged", help="goal route (default logged)")
    p.add_argument("--agents", choices=("log", "scripted", "learned"), default="log",
                   help="other road users: 'log' playback (default); 'scripted': on the interactive set the 8 "
                        "fully observed agents closest to the AV's logged trajectory are taken over by the "
                        "scripted driver that generated the data (own route and parameters, reacting to the "
                        "AV); 'learned': a learned agent policy (not built yet)")
    p.add_argument("--limit", type=positive_int, metavar="N", help="at most N segments (seeded random draw)")
    p.add_argument("--seed", type=int, default=0, help="seed of the draw (default 0)")
    p.add_argument("--workers", type=positive_int, default=1, metavar="N", help="scoring processes (default 1)")
    p.add_argument("--encoder", choices=("efficient", "naive"), default="efficient",
                   help="a trained run's encoder form: the cached 'efficient' one (default) or the 'naive' "
                        "re-encoding of every group at every step (same parameters; the ablation)")
    p.add_argument("--actions", choices=("sample", "mode"), default="sample",
                   help="a trained run's actions: sampled from the mixture as in the paper (default) or the mean "
                        "of its most likely component (a deterministic reference)")
    p.add_argument("--policy-route", choices=("goal", "lane_follow"),
                   help="a trained run's route: the goal route it is judged by or, not told the goal, its own "
                        "lane ahead and straight on at forks (core.routing.lane_follow: the route-conditioning "
                        "ablation, judged against the same goal route); default: the run's own (goal, or "
                        "lane_follow for a run trained with --lane-follow)")
    p.add_argument("--checkpoint-file", choices=("best", "last"), default="best",
                   help="a trained run's best.pt (closed-loop validation; default) or checkpoint.pt (last step)")
    p.add_argument("--url", metavar="URL", help="--policy service: the service's base URL (planner serve)")
    p.add_argument("--planner", choices=PLANNER_NAMES,
                   help="--policy service: options.planner of every request (default: the service's default)")
    p.add_argument("--replan-hz", type=positive_float, default=5.0, metavar="HZ",
                   help="--policy service: requests per simulated second (default 5; 15 Hz simulation)")
    p.add_argument("--num-samples", type=positive_int, default=32, metavar="N",
                   help="--policy service: options.num_samples (default 32)")
    p.add_argument("--horizon-s", type=positive_float, default=6.0, metavar="S",
                   help="--policy service: options.horizon_s (default 6)")
    p.add_argument("--goal", choices=("route", "point", "lane"), default="route",
                   help="--policy service: what each request says of the goal route: its lanes (default; the "
                        "route it is judged by) or only its end as a point or lane (the service picks a route)")
    p.add_argument("--agent-forecast", choices=("constant_velocity", "turn_rate"),
                   help="--policy service: options.agent_forecast of every request (default: the service's)")
    p.add_argument("--out", type=Path, metavar="reports/NAME", help="write NAME.json and NAME.md")


def _served_policy(args: argparse.Namespace):
    """--policy service: the HTTP client that drives the AV (service.drive) and the name of its row."""
    from service.drive import ServedPolicy, http_planner, replan_steps

    if not args.url:
        raise PlannerError("--policy service needs --url (the base URL of a running service: planner serve)")
    try:
        replan_steps(args.replan_hz)
    except ValueError as exc:
        raise PlannerError(f"--replan-hz: {exc}") from exc
    import httpx

    plan_fn, client = http_planner(args.url)
    try:
        r = client.get("/model")
        model = r.json() if r.status_code == 200 else {}
    except (httpx.HTTPError, ValueError) as exc:
        client.close()
        raise PlannerError(f"--url {args.url}: no service answers there ({type(exc).__name__})") from exc
    policy = ServedPolicy(plan_fn, args.planner, args.replan_hz, args.num_samples, args.horizon_s, args.seed,
                          goal=args.goal, agent_forecast=args.agent_forecast)
    return policy, client, {"url": args.url, "model": {k: model.get(k) for k in ("name", "version", "sha256")},
                            "planner": args.planner or "service default", "replan_hz": args.replan_hz,
                            "num_samples": args.num_samples, "horizon_s": args.horizon_s, "goal": args.goal,
                            "agent_forecast": args.agent_forecast or "service default"}


def run_eval(args: argparse.Namespace) -> int:
    import shlex

    from core.data.reader import DatasetReader
    from core.evaluation import TABLE_HEADER, evaluate, table_row, write_report

    batch_policy = None
    name = args.policy
    served = None
    if args.policy == "service":
        served, client, served_info = _served_policy(args)
        name = f"served {served_info['planner']}"
    elif args.url or args.planner or args.agent_forecast:
        raise PlannerError("--url, --planner and --agent-forecast apply to --policy service only")
    if served is not None:
        try:
            report = evaluate(DatasetReader(args.data), name, args.test_set, route=args.route, limit=args.limit,
                              seed=args.seed, policy=served, agents=args.agents)
        finally:
            client.close()
        report["served"] = {**served_info, **served.summary()}
    elif Path(args.policy).is_dir():          # a trained run (planner train): torch, imported only here
        from training.closed_loop import LearnedPolicy

        batch_policy = LearnedPolicy(args.policy, seed=args.seed, naive=args.encoder == "naive",
                                     checkpoint=args.checkpoint_file, actions=args.actions,
                                     route_source=args.policy_route)
        name = f"{batch_policy.name} (step {batch_policy.step})"
        if batch_policy.naive:
            name += ", naive encoder"
        if batch_policy.actions == "mode":
            name += ", mode actions"
        if batch_policy.route_source == "lane_follow":
            name += ", not told the goal (lane-follow route)"
    elif args.encoder != "efficient" or args.actions != "sample" or args.policy_route is not None:
        raise PlannerError("--encoder, --actions and --policy-route apply to trained runs only")
    if served is None:
        report = evaluate(DatasetReader(args.data), name, args.test_set, route=args.route, limit=args.limit,
                          seed=args.seed, workers=args.workers, batch_policy=batch_policy, agents=args.agents)
    if batch_policy is not None:            # what trained the policy, so the report can be reproduced
        info = batch_policy.run_info
        report["policy_run"] = {"dir": str(args.policy), "step": batch_policy.step,
                                "checkpoint_file": batch_policy.checkpoint_file, "actions": batch_policy.actions,
                                "route_source": batch_policy.route_source,
                                "config": info.get("config"),
                                "dataset_id": info.get("dataset_id"), "git_commit": info.get("git_commit"),
                                "command": info.get("command")}
    print(f"{args.policy} on {args.test_set} ({args.route} route, {args.agents} agents), "
          f"{report['n_segments']} segments, "
          f"{report['seconds']:.1f} s")
    print(TABLE_HEADER)
    print(table_row(report))
    if args.out:
        for path in write_report(report, args.out, shlex.join(["planner", *sys.argv[1:]])):
            print(path)
    return 0


def configure_table(p: argparse.ArgumentParser) -> None:
    p.add_argument("--reports", required=True, nargs="+", type=Path, metavar="R.json",
                   help="evaluation reports (planner eval --out) of the same segments, one row each, in order")
    p.add_argument("--layout", choices=("table1", "table2", "table3"), default="table1",
                   help="table1: one row per report (default); table2: per policy its logged and novel route "
                        "reports side by side (Route Generalization); table3: per policy its reports with log "
                        "and with reactive agents side by side (Interactive)")
    p.add_argument("--title", required=True, help="the table's heading")
    p.add_argument("--notes", type=Path, metavar="FILE", help="markdown to print under the table")
    p.add_argument("--out", required=True, type=Path, metavar="reports/NAME", help="write NAME.json and NAME.md")


def run_table(args: argparse.Namespace) -> int:
    import json
    import shlex

    from core.evaluation import comparison_table
    from core.fileio import atomic_write

    reports = []
    for path in args.reports:
        try:
            reports.append(json.loads(path.read_text()))
        except (OSError, ValueError) as exc:
            raise PlannerError(f"cannot read report {path}: {exc}") from exc
    notes = args.notes.read_text().strip() if args.notes else ""
    table, md = comparison_table(reports, args.title, shlex.join(["planner", *sys.argv[1:]]), notes,
                                 layout=args.layout)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    for path, text in ((args.out.with_suffix(".json"), json.dumps(table, indent=2) + "\n"),
                       (args.out.with_suffix(".md"), md)):
        data = text.encode()
        atomic_write(path, lambda f: f.write(data))   # noqa: B023 (called before the next iteration)
        print(path)
    return 0
