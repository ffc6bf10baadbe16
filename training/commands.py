"""``activeface train`` and ``activeface export``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def register(subparsers: Any, bench_subparsers: Any) -> None:
    train = subparsers.add_parser("train", help="PPO with the paper's network on a render cache")
    train.add_argument("--setup", type=int, choices=[1, 2], required=True)
    train.add_argument("--steps", type=int, required=True, help="total environment steps")
    train.add_argument("--out", type=Path, required=True, help="run directory, e.g. runs/s1")
    train.add_argument("--cache", type=Path, required=True, help="`sim cache build` output")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--envs", type=int, default=8, help="vectorised envs")
    train.add_argument("--holdout", type=int, default=3, help="people never trained on (last N)")
    train.add_argument("--episode-steps", dest="episode_steps", type=int, default=1000)
    train.add_argument("--n-steps", dest="n_steps", type=int, default=256, help="PPO rollout")
    train.add_argument("--batch-size", dest="batch_size", type=int, default=256)
    train.add_argument("--epochs", type=int, default=4)
    train.add_argument("--ent-coef", dest="ent_coef", type=float, default=0.01)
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
    live = eval_actions.add_parser("live", help="an exported policy in the live simulator")
    live.add_argument("--policy", type=Path, required=True)
    live.add_argument("--humans", type=Path, required=True, help="people never trained on")
    live.add_argument("--people", type=int, default=4, help="people evaluated (all in gallery)")
    live.add_argument(
        "--distances-m", dest="distances_m", type=float, nargs="+",
        default=[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 10.0, 15.0, 20.0],
    )  # fmt: skip
    live.add_argument("--angles-deg", dest="angles_deg", type=float, nargs="+", default=[0.0])
    live.add_argument("--max-steps", dest="max_steps", type=int, default=400)
    live.add_argument("--stop-confidence", dest="stop_confidence", type=float, default=0.3)
    live.add_argument("--json", dest="json_path", type=Path, help="write the full result here")
    live.set_defaults(run=run_eval_live)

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
            }
        )
    )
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


def run_eval_live(args: argparse.Namespace) -> int:
    from activeface.training.live_eval import evaluate_live

    result = evaluate_live(
        args.policy, args.humans, people=args.people, distances_m=args.distances_m,
        angles_deg=args.angles_deg, max_steps=args.max_steps,
        stop_confidence=args.stop_confidence,
    )  # fmt: skip
    if args.json_path is not None:
        args.json_path.write_text(json.dumps(result, indent=1))
    summary = {k: v for k, v in result.items() if k != "episodes"}
    print(json.dumps(summary))
    return 0
