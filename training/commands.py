"""``activeface train`` and ``activeface export``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def register(subparsers: Any, bench_subparsers: Any) -> None:
    from activeface.config import add_command
    from activeface.training import options as o

    add_command(
        subparsers, "train",
        "PPO with the paper's network on a render cache, or a shipped policy's recipe",
        run_train, o.TrainCommand, o.TrainOptions,
    )  # fmt: skip
    add_command(
        subparsers, "export", "a trained run to ONNX (+ int8, model card)", run_export,
        o.ExportOptions,
    )  # fmt: skip

    evaluate = subparsers.add_parser("eval", help="evaluate policies")
    eval_actions = evaluate.add_subparsers(dest="eval_action", required=True, metavar="ACTION")
    for table, help_text in (
        ("table1", "the paper's Table I: setup 1, starts 1-20 m in front"),
        ("table2", "the paper's Table II: setup 2, starts 3/5/7 m x 0-300 degrees"),
    ):
        add_command(eval_actions, table, help_text, run_eval_table, o.EvalCommand, table=table)
    add_command(
        bench_subparsers, "pipeline",
        "sim (lockstep) + edge + server over Zenoh and HTTP, per controller",
        run_bench_pipeline, o.PipelineBenchOptions,
    )  # fmt: skip
    add_command(
        bench_subparsers, "rule-reach",
        "how far the rule agents see: faces found per distance on each camera, and the cost",
        run_bench_rule_reach, o.RuleReachOptions,
    )  # fmt: skip
    add_command(
        bench_subparsers, "check",
        "bench server, pipeline and recognizer against the accepted figures (25 %% worse fails)",
        run_bench_check, o.BenchCheckOptions,
    )  # fmt: skip


def run_train(args: argparse.Namespace) -> int:
    from activeface.config import options_from_args
    from activeface.training.options import TrainCommand, TrainOptions

    command = options_from_args(TrainCommand, args)
    if command.recipe is not None:
        return run_recipe(command.recipe, command.until, args.out, args.steps)
    # Checked before the imports that load the simulator (and print its banner).
    options = options_from_args(TrainOptions, args)
    from activeface.training.train import train

    summary = train(options)
    evaluation = summary["evaluation_held_out"]
    print(
        json.dumps(
            {
                "run": str(options.out),
                "steps": summary["steps"],
                "wall_s": summary["wall_s"],
                "held_out_mean_confidence": evaluation["mean_confidence"],
                "held_out_success_rate": evaluation["success_rate"],
                "held_out_oracle_fraction": evaluation["oracle_fraction"],
            }
        )
    )
    return 0


def run_recipe(name: str, until: str, out: Path | None, steps: int | None) -> int:
    from activeface.errors import CommandError
    from activeface.sim.render_cache import CacheMismatch
    from activeface.training.recipes import RecipeMismatch, RecipePaths, recipe_named, run_recipe

    recipe = recipe_named(name)
    paths = RecipePaths(run=out or Path("runs") / f"recipe-{recipe.name}")
    try:
        record = run_recipe(recipe, paths, until=until, steps=steps)
    except (CacheMismatch, RecipeMismatch) as error:  # another cache or run already there
        raise CommandError(str(error)) from None
    print(json.dumps({"run": str(paths.run), **record}))
    return 0


def run_export(args: argparse.Namespace) -> int:
    from activeface.config import options_from_args
    from activeface.training.export import export_policy
    from activeface.training.options import ExportOptions

    options = options_from_args(ExportOptions, args)
    card = export_policy(options.run_dir, options.out)
    print(json.dumps({"model": str(options.out), "parity": card["parity"], "files": card["files"]}))
    return 0


def run_bench_pipeline(args: argparse.Namespace) -> int:
    from activeface.config import options_from_args
    from activeface.reporting import print_report
    from activeface.training.bench_pipeline import run_pipeline_benchmark
    from activeface.training.options import PipelineBenchOptions

    options = options_from_args(PipelineBenchOptions, args)
    report = run_pipeline_benchmark(
        options.policy, options.humans, options.distances_m, options.max_steps
    )
    print_report(report, as_json=options.json_output)
    return 0


def run_bench_rule_reach(args: argparse.Namespace) -> int:
    from activeface.config import options_from_args
    from activeface.reporting import print_report
    from activeface.training.bench_rule_reach import measure_rule_reach
    from activeface.training.options import RuleReachOptions

    options = options_from_args(RuleReachOptions, args)
    print_report(measure_rule_reach(options), as_json=options.json_output)
    return 0


def run_bench_check(args: argparse.Namespace) -> int:
    from activeface.config import options_from_args
    from activeface.training.bench_check import REGRESSED_EXIT_CODE, check, print_check
    from activeface.training.options import BenchCheckOptions

    options = options_from_args(BenchCheckOptions, args)
    report = check(options.accepted, options.tolerance, options.update)
    if options.json_output:
        print(json.dumps(report))
    else:
        print_check(report, options.accepted)
    return REGRESSED_EXIT_CODE if report.get("regressed") else 0


def run_eval_table(args: argparse.Namespace) -> int:
    from activeface.config import options_from_args
    from activeface.errors import CommandError
    from activeface.training.options import EvalCommand, EvalOptions
    from activeface.training.table_report import write_json, write_markdown, write_plot
    from activeface.training.tables import check_options, evaluate_table

    command = options_from_args(EvalCommand, args)
    options = EvalOptions(**command.model_dump(include=set(EvalOptions.model_fields)))
    try:
        check_options(options)
    except ValueError as error:
        raise CommandError(str(error)) from None
    report = evaluate_table(options, partial=command.json_path)
    if command.json_path is not None:
        write_json(report, command.json_path)
    if command.md_path is not None:
        write_markdown(report, command.md_path)
    if command.plot_path is not None:
        write_plot(report, command.plot_path)
    summary = {
        method: {k: v for k, v in result.items() if k not in ("cells", "episodes")}
        for method, result in report.items()
        if method != "meta"
    }
    print(json.dumps({"table": options.table, "wall_s": report["meta"]["wall_s"], **summary}))
    return 0
