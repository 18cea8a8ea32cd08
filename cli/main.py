"""``planner``: one command line with sub-commands (``planner --help``).

Adding a sub-command takes three steps: write ``configure(parser)`` (its arguments) and ``run(args) -> int``
in a ``cli/`` module (import heavy modules *inside* ``run``: ``planner --help`` and the service must not pay
for numpy/scipy/numba/lanelet2, let alone torch), and add one ``Command`` line to ``COMMANDS``. A multi-word
path such as ``("maps", "fetch")`` nests under a group parser that is created on demand.

Errors: every ``core.errors.PlannerError`` (a problem with the caller's input or environment) and every
``OSError`` (a file that cannot be read or written) is one ``error: ...`` line on stderr and a non-zero
exit code (``EXIT_CODES_HELP``); only bugs print a traceback.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from cli import challenge as _challenge
from cli import data as _data
from cli import drive_report as _drive_report
from cli import evaluation as _evaluation
from cli import learning as _learning
from cli import loadtest as _loadtest
from cli import maps as _maps
from cli import render_plan as _render_plan
from cli import render_segment as _render_segment
from cli import serve as cli_serve
from cli.args import PLANNER_NAMES as PLANNER_NAMES
from cli.coords import join_negative_values
from cli.maps import COST_CHOICES as COST_CHOICES
from core.errors import NoRouteError, PlannerError

EXIT_OK = 0
EXIT_INTERNAL = 1       # a bug: Python prints the traceback
EXIT_USAGE = 2          # argparse's code; also any PlannerError other than NoRouteError, and OSError
EXIT_NO_ROUTE = 3
EXIT_CODES_HELP = (
    "exit codes: 0 ok; 2 bad arguments or a planner error (unknown map, pose off the map, map fetch or "
    "load failure, unreadable/unwritable file); 3 no route from the start to the goal; 1 internal error."
)


@dataclass(frozen=True)
class Command:
    path: tuple[str, ...]                                # ("route",) or ("maps", "fetch")
    help: str
    configure: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


# ---------------------------------------------------------------------------------------------- wiring
COMMANDS: tuple[Command, ...] = (
    Command(("maps", "fetch"), "fetch the CARLA town maps into the cache (idempotent)",
            _maps.configure_fetch, _maps.run_fetch),
    Command(("maps", "list"), "list the known maps with their size and signals",
            _maps.configure_list, _maps.run_list),
    Command(("route",), "route from a start pose to a goal on a map (best route and alternatives)",
            _maps.configure_route, _maps.run_route),
    Command(("render-map",), "draw a map (and optionally routes) to a PNG",
            _maps.configure_render_map, _maps.run_render_map),
    Command(("render",), "draw a dataset segment (agents, lights, routes, failures) to a PNG, optionally a GIF",
            _render_segment.configure, _render_segment.run),
    Command(("render-plan",), "draw a /plan request and its answer (candidates by validity, checks) to a PNG",
            _render_plan.configure, _render_plan.run),
    Command(("gen-data",), "generate expert demonstration segments (resumable, parallel)",
            _data.configure_gen_data, _data.run_gen_data),
    Command(("data", "convert"), "convert a format-1 dataset (.npy shards) to the Parquet store (resumable)",
            _data.configure_convert, _data.run_convert),
    Command(("data", "info"), "a dataset's id, counts per split and town, size; verifies every shard's checksums",
            _data.configure_info, _data.run_info),
    Command(("eval",), "score a policy in closed loop on a test set with the paper's metrics",
            _evaluation.configure_eval, _evaluation.run_eval),
    Command(("drive-report",), "drive the AV on the same segments by log, raw policy, rule planner and served /plan "
            "(learned / rule / hybrid): one table", _drive_report.configure, _drive_report.run),
    Command(("table",), "put evaluation reports of the same segments side by side (e.g. the paper's Table 1)",
            _evaluation.configure_table, _evaluation.run_table),
    Command(("challenge", "data"), "generate the challenge classifier's own dataset (another seed, fewer runs)",
            _challenge.configure_data, _challenge.run_data),
    Command(("challenge", "label"), "roll a reference planner out on the challenge dataset; label collisions and "
            "close calls (+-3 s)", _challenge.configure_label, _challenge.run_label),
    Command(("challenge", "train"), "train the challenge classifier (MLP 1024-1024-512-32, positives upsampled)",
            _challenge.configure_train, _challenge.run_train),
    Command(("challenge", "score"), "score every segment of a test set with the challenge classifier",
            _challenge.configure_score, _challenge.run_score),
    Command(("challenge", "figure"), "success per difficulty subset (Low / All / Medium / High) from eval reports",
            _challenge.configure_figure, _challenge.run_figure),
    Command(("train",), "train a policy variant (BC / MGAIL / MGAIL + BC, with or without route)",
            _learning.configure_train, _learning.run_train),
    Command(("diagnose",), "measure why a trained policy fails in closed loop (copycat, steering, recovery)",
            _learning.configure_diagnose, _learning.run_diagnose),
    Command(("loadtest",), "replay test-set snapshots against POST /plan: latency, errors, plan quality",
            _loadtest.configure, _loadtest.run),
    Command(("export",), "export a trained run to ONNX (model.onnx + manifest.json) for the service",
            _learning.configure_export, _learning.run_export),
    Command(("serve",), "serve the planning API (uvicorn service.main:app; options override PLANNER_* variables)",
            cli_serve.configure_serve, cli_serve.run_serve),
    Command(("api-key",), "make an API key and its hashed PLANNER_API_KEYS entry",
            cli_serve.configure_api_key, cli_serve.run_api_key),
)
GROUP_HELP = {"maps": "fetch and inspect the HD maps",
              "challenge": "the challenge classifier and difficulty subsets (the paper's figure)",
              "data": "inspect and migrate demonstration datasets"}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="planner", description="Hierarchical MGAIL motion planner: maps, routing and tools.",
        epilog=EXIT_CODES_HELP, allow_abbrev=False)
    groups: dict[tuple[str, ...], Any] = {(): parser.add_subparsers(dest="command", metavar="COMMAND",
                                                                     required=True)}
    for cmd in COMMANDS:
        for depth in range(1, len(cmd.path)):
            prefix = cmd.path[:depth]
            if prefix not in groups:
                gp = groups[prefix[:-1]].add_parser(
                    prefix[-1], help=GROUP_HELP.get(prefix[-1]), description=GROUP_HELP.get(prefix[-1]),
                    epilog=EXIT_CODES_HELP, allow_abbrev=False)
                groups[prefix] = gp.add_subparsers(dest="_".join(prefix) + "_command", metavar="COMMAND",
                                                   required=True)
        p = groups[cmd.path[:-1]].add_parser(cmd.path[-1], help=cmd.help, description=cmd.help,
                                              epilog=EXIT_CODES_HELP, allow_abbrev=False)
        cmd.configure(p)
        p.set_defaults(run=cmd.run)
    return parser


def _error(message: str) -> None:
    print(f"error: {message}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(join_negative_values(sys.argv[1:] if argv is None else argv))
    try:
        return int(args.run(args))
    except NoRouteError as e:
        _error(str(e))
        return EXIT_NO_ROUTE
    except PlannerError as e:
        _error(str(e))
        return EXIT_USAGE
    except BrokenPipeError:
        # `planner maps list | head`: the reader left; exit quietly without a second error at shutdown.
        sys.stdout = open(os.devnull, "w")
        return EXIT_OK
    except OSError as e:
        _error(str(e))
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
