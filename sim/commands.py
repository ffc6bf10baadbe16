"""``activeface humans build | check | preview``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def register(subparsers: Any, bench_subparsers: Any) -> None:
    humans = subparsers.add_parser("humans", help="seeded MakeHuman people for the simulator")
    actions = humans.add_subparsers(dest="humans_action", required=True, metavar="ACTION")

    build = actions.add_parser("build", help="generate COUNT people from SEED into OUT")
    build.add_argument("--count", type=int, default=12)
    build.add_argument("--seed", type=int, required=True)
    build.add_argument("--out", type=Path, required=True)
    build.set_defaults(run=run_build)

    for name, help_text in (
        ("check", "render the people, run the real recognizer, print the metrics"),
        ("preview", "contact sheet (frontal, 45 degrees, back) and distance histogram"),
    ):
        parser = actions.add_parser(name, help=help_text)
        parser.add_argument("dir", type=Path)
        parser.add_argument("--queries", type=int, default=12, help="query renders per person")
        parser.add_argument("--seed", type=int, default=0, help="seed of the query poses/lights")
        parser.add_argument(
            "--cutoff-distance", dest="cutoff_distance", type=float, default=None,
            help="cut-off (default: the simulator's, activeface.recognition)",
        )  # fmt: skip
        if name == "check":
            parser.add_argument("--json", action="store_true", help="print one JSON object")
        else:
            parser.add_argument("--out", type=Path, required=True, help="PNG to write")
        parser.set_defaults(run=run_check if name == "check" else run_preview)


def run_build(args: argparse.Namespace) -> int:
    from activeface.sim.humans import build_people

    dirs = build_people(seed=args.seed, count=args.count, out_root=args.out)
    print(json.dumps({"seed": args.seed, "count": len(dirs), "people": [str(d) for d in dirs]}))
    return 0


def _report(args: argparse.Namespace) -> Any:
    from activeface.recognition import SIMULATED_CUTOFF_DISTANCE
    from activeface.sim.humans_check import check_people, people_dirs

    dirs = people_dirs(args.dir)
    cutoff = args.cutoff_distance or SIMULATED_CUTOFF_DISTANCE
    return dirs, check_people(dirs, cutoff, queries_per_person=args.queries, seed=args.seed)


def run_check(args: argparse.Namespace) -> int:
    _, report = _report(args)
    summary = report.summary()
    if args.json:
        print(json.dumps(summary))
    else:
        for key, value in summary.items():
            print(f"{key}: {value}")
    return 0


def run_preview(args: argparse.Namespace) -> int:
    from activeface.sim.humans_check import write_preview

    dirs, report = _report(args)
    write_preview(dirs, report, args.out)
    print(json.dumps({"preview": str(args.out), **report.summary()}))
    return 0
