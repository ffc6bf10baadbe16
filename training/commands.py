"""``activeface train`` and ``activeface export``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def register(subparsers: Any, bench_subparsers: Any) -> None:
    from activeface.training.rows import ALIASES, METHODS

    train = subparsers.add_parser(
        "train",
        help="PPO with the paper's network on a render cache, or a shipped policy's recipe",
    )
    train.add_argument(
        "--recipe",
        choices=["setup1", "setup2"],
        help="people -> cache -> train -> export -> evaluation of a shipped policy, from seeds",
    )
    train.add_argument(
        "--until",
        choices=["people", "cache", "train", "export", "evaluate"],
        default="evaluate",
        help="--recipe: the last stage to run (default: all of them)",
    )
    train.add_argument("--setup", type=int, choices=[1, 2], help="required without --recipe")
    train.add_argument("--steps", type=int, help="total environment steps (a recipe has its own)")
    train.add_argument(
        "--out", type=Path, help="run directory, e.g. runs/s1 (--recipe: runs/recipe-NAME)"
    )
    train.add_argument(
        "--cache", type=Path, help="`sim cache build` output (required without --recipe)"
    )
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--envs", type=int, default=8, help="vectorised envs")
    train.add_argument("--holdout", type=int, default=3, help="people never trained on (last N)")
    train.add_argument("--episode-steps", dest="episode_steps", type=int, default=1000)
    train.add_argument("--n-steps", dest="n_steps", type=int, default=256, help="PPO rollout")
    train.add_argument("--batch-size", dest="batch_size", type=int, default=256)
    train.add_argument("--epochs", type=int, default=4)
    train.add_argument("--ent-coef", dest="ent_coef", type=float, default=0.01)
    train.add_argument("--learning-rate", dest="learning_rate", type=float, default=3e-4)
    train.add_argument("--gamma", type=float, default=0.99, help="discount")
    train.add_argument("--gae-lambda", dest="gae_lambda", type=float, default=0.95)
    train.add_argument("--clip-range", dest="clip_range", type=float, default=0.2)
    train.add_argument(
        "--stay-ends-episode",
        dest="stay_ends_episode",
        action="store_true",
        help="a stay ends the episode (its return is the one recognition committed to)",
    )
    train.add_argument(
        "--warm-start-epochs",
        dest="warm_start_epochs",
        type=int,
        default=0,
        help="behaviour cloning of the oracle's moves before PPO (0: PPO alone)",
    )
    train.add_argument(
        "--warm-start-epoch-poses",
        dest="warm_start_epoch_poses",
        type=int,
        help="poses per warm-start epoch, drawn anew each epoch (default: all)",
    )
    train.add_argument(
        "--warm-start-stay-share",
        dest="warm_start_stay_share",
        type=float,
        default=0.25,
        help="share of the warm-start loss for the poses where staying is optimal",
    )
    train.add_argument(
        "--warm-start-smooth-steps",
        dest="warm_start_smooth_steps",
        type=int,
        default=0,
        help="warm-start targets from rewards averaged over +-N radius steps",
    )
    train.add_argument(
        "--warm-start-augment",
        dest="warm_start_augment",
        action="store_true",
        help="vary the warm start's frames (brightness, contrast, mirroring)",
    )
    train.add_argument(
        "--eval-every",
        dest="eval_every",
        type=int,
        default=50_000,
        help="steps between held-out evaluations (best.zip is the best)",
    )
    train.add_argument("--checkpoint-every", dest="checkpoint_every", type=int, default=100_000)
    train.add_argument("--torch-threads", dest="torch_threads", type=int, default=2)
    train.add_argument("--resume", action="store_true", help="go on from the latest checkpoint")
    train.set_defaults(run=run_train)

    export = subparsers.add_parser("export", help="a trained run to ONNX (+ int8, model card)")
    export.add_argument("run_dir", type=Path, metavar="RUN", help="a `train --out` directory")
    export.add_argument("--out", type=Path, required=True, help="e.g. models/policy-setup1.onnx")
    export.set_defaults(run=run_export)

    evaluate = subparsers.add_parser("eval", help="evaluate policies")
    eval_actions = evaluate.add_subparsers(dest="eval_action", required=True, metavar="ACTION")
    for table, help_text in (
        ("table1", "the paper's Table I: setup 1, starts 1-20 m in front"),
        ("table2", "the paper's Table II: setup 2, starts 3/5/7 m x 0-300 degrees"),
    ):
        parser = eval_actions.add_parser(table, help=help_text)
        parser.add_argument(
            "--policy", type=Path, help="the proposed agent (omitted: baselines only)"
        )
        parser.add_argument(
            "--humans-seed",
            dest="humans_seed",
            type=int,
            default=2,
            help="people seed (never one the policies trained on)",
        )
        parser.add_argument(
            "--humans", type=int, default=None, help="people evaluated (default 4; --quick: 2)"
        )
        parser.add_argument(
            "--gallery", type=int, default=6, help="identities enrolled (>= humans)"
        )
        parser.add_argument(
            "--people-dir",
            dest="people_dir",
            type=Path,
            help="an existing `humans build` root instead of --humans-seed",
        )
        parser.add_argument(
            "--episodes-per-cell",
            dest="episodes_per_cell",
            type=int,
            default=1,
            help="episodes per person and cell (seeded headings and lights)",
        )
        parser.add_argument("--max-steps", dest="max_steps", type=int, default=400)
        parser.add_argument(
            "--stop-confidence",
            dest="stop_confidence",
            type=float,
            help="end an episode at a correct recognition this confident",
        )
        parser.add_argument("--transport", choices=["local", "zenoh"], default="local")
        parser.add_argument("--workers", type=int, default=2, help="processes (local transport)")
        parser.add_argument(
            "--quick",
            action="store_true",
            help="2 people and fewer starts: table1 1/4/7/15 m, table2 3/7 m x 0/120/240 deg",
        )
        parser.add_argument(
            "--methods",
            nargs="+",
            choices=[*METHODS, *ALIASES],
            default=list(METHODS),
            help="rows (rule_based: rule_search; oracle: from a render cache of the scenes)",
        )
        parser.add_argument("--seed", type=int, default=0, help="headings and lights")
        parser.add_argument(
            "--oracle-cache",
            dest="oracle_cache",
            type=Path,
            help="the oracle row's render caches (default: the user cache dir's oracle/)",
        )
        parser.add_argument(
            "--distances-m",
            dest="distances_m",
            type=float,
            nargs="+",
            help="start distances instead of the table's",
        )
        parser.add_argument(
            "--angles-deg",
            dest="angles_deg",
            type=float,
            nargs="+",
            help="table2: start angles instead of the table's",
        )
        parser.add_argument(
            "--json",
            dest="json_path",
            type=Path,
            help="every cell and episode (partial results in it while the run goes on)",
        )
        parser.add_argument("--md", dest="md_path", type=Path, help="markdown table")
        parser.add_argument("--plot", dest="plot_path", type=Path, help="PNG plot")
        parser.set_defaults(run=run_eval_table, table=table)  # fmt: skip

    pipeline = bench_subparsers.add_parser(
        "pipeline", help="sim (lockstep) + edge + server over Zenoh and HTTP, per controller"
    )
    pipeline.add_argument("--policy", type=Path, default=Path("models/policy-setup1.onnx"))
    pipeline.add_argument("--humans", type=Path, help="people root (default: one built person)")
    pipeline.add_argument(
        "--distances-m", dest="distances_m", type=float, nargs="+", default=[2.0, 4.0]
    )
    pipeline.add_argument("--max-steps", dest="max_steps", type=int, default=60)
    pipeline.add_argument("--json", action="store_true", help="print one JSON object")
    pipeline.set_defaults(run=run_bench_pipeline)


def run_train(args: argparse.Namespace) -> int:
    from activeface.errors import CommandError

    if args.recipe is not None:
        return run_recipe(args)
    missing = [flag for flag in ("setup", "steps", "out", "cache") if getattr(args, flag) is None]
    if missing:  # before the imports that load the simulator (and print its banner)
        raise CommandError("train needs --recipe, or " + ", ".join(f"--{flag}" for flag in missing))
    from activeface.training.train import TrainOptions, train

    options = TrainOptions(
        setup=args.setup,
        steps=args.steps,
        out=args.out,
        cache=args.cache,
        seed=args.seed,
        envs=args.envs,
        holdout=args.holdout,
        episode_steps=args.episode_steps,
        n_steps=args.n_steps,
        batch_size=args.batch_size,
        epochs=args.epochs,
        ent_coef=args.ent_coef,
        learning_rate=args.learning_rate,
        gamma=args.gamma,
        gae_lambda=args.gae_lambda,
        clip_range=args.clip_range,
        stay_ends_episode=args.stay_ends_episode,
        warm_start_epochs=args.warm_start_epochs,
        warm_start_epoch_poses=args.warm_start_epoch_poses,
        warm_start_stay_share=args.warm_start_stay_share,
        warm_start_smooth_steps=args.warm_start_smooth_steps,
        warm_start_augment=args.warm_start_augment,
        eval_every=args.eval_every,
        checkpoint_every=args.checkpoint_every,
        torch_threads=args.torch_threads,
        resume=args.resume,
    )
    summary = train(options)
    evaluation = summary["evaluation_held_out"]
    print(
        json.dumps(
            {
                "run": str(args.out),
                "steps": summary["steps"],
                "wall_s": summary["wall_s"],
                "held_out_mean_confidence": evaluation["mean_confidence"],
                "held_out_success_rate": evaluation["success_rate"],
                "held_out_oracle_fraction": evaluation["oracle_fraction"],
            }
        )
    )
    return 0


def run_recipe(args: argparse.Namespace) -> int:
    from activeface.errors import CommandError
    from activeface.sim.render_cache import CacheMismatch
    from activeface.training.recipes import RecipeMismatch, RecipePaths, recipe_named, run_recipe

    recipe = recipe_named(args.recipe)
    paths = RecipePaths(run=args.out or Path("runs") / f"recipe-{recipe.name}")
    try:
        record = run_recipe(recipe, paths, until=args.until, steps=args.steps)
    except (CacheMismatch, RecipeMismatch) as error:  # another cache or run already there
        raise CommandError(str(error)) from None
    print(json.dumps({"run": str(paths.run), **record}))
    return 0


def run_export(args: argparse.Namespace) -> int:
    from activeface.training.export import export_policy

    card = export_policy(args.run_dir, args.out)
    print(json.dumps({"model": str(args.out), "parity": card["parity"], "files": card["files"]}))
    return 0


def run_bench_pipeline(args: argparse.Namespace) -> int:
    from activeface.reporting import print_report
    from activeface.training.bench_pipeline import run_pipeline_benchmark

    report = run_pipeline_benchmark(args.policy, args.humans, args.distances_m, args.max_steps)
    print_report(report, as_json=args.json)
    return 0


def run_eval_table(args: argparse.Namespace) -> int:
    from activeface.errors import CommandError
    from activeface.training.table_report import write_json, write_markdown, write_plot
    from activeface.training.tables import (
        EvalOptions,
        check_options,
        evaluate_table,
    )

    humans = args.humans if args.humans is not None else (2 if args.quick else 4)
    options = EvalOptions(
        table=args.table, policy=args.policy, humans_seed=args.humans_seed, humans=humans,
        gallery=max(args.gallery, humans), episodes_per_cell=args.episodes_per_cell,
        max_steps=args.max_steps, stop_confidence=args.stop_confidence, transport=args.transport,
        workers=args.workers, quick=args.quick, people_dir=args.people_dir, seed=args.seed,
        methods=tuple(args.methods), oracle_cache=args.oracle_cache,
        distances_m=tuple(args.distances_m) if args.distances_m else None,
        angles_deg=tuple(args.angles_deg) if args.angles_deg else None,
    )  # fmt: skip
    try:
        check_options(options)
    except ValueError as error:
        raise CommandError(str(error)) from None
    report = evaluate_table(options, partial=args.json_path)
    if args.json_path is not None:
        write_json(report, args.json_path)
    if args.md_path is not None:
        write_markdown(report, args.md_path)
    if args.plot_path is not None:
        write_plot(report, args.plot_path)
    summary = {
        method: {k: v for k, v in result.items() if k not in ("cells", "episodes")}
        for method, result in report.items()
        if method != "meta"
    }
    print(json.dumps({"table": args.table, "wall_s": report["meta"]["wall_s"], **summary}))
    return 0
