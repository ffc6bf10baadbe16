"""``activeface humans build | check | preview``, ``activeface sim`` (drone node, render cache),
``activeface bench sim``."""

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
            help="cut-off (default: the simulator's, activeface.decision)",
        )  # fmt: skip
        if name == "check":
            parser.add_argument("--json", action="store_true", help="print one JSON object")
        else:
            parser.add_argument("--out", type=Path, required=True, help="PNG to write")
        parser.set_defaults(run=run_check if name == "check" else run_preview)

    gallery = actions.add_parser(
        "gallery", help="write each person's gallery image (frontal, 1 m) as <person>/gallery.png"
    )
    gallery.add_argument("dir", type=Path, help="a `humans build` output root")
    gallery.add_argument("--size", type=_size, default=(1024, 768), help="WIDTHxHEIGHT")
    gallery.set_defaults(run=run_gallery_images)

    _register_sim(subparsers)
    bench = bench_subparsers.add_parser("sim", help="renderer, live env and cached env speed")
    bench.add_argument("--humans", type=Path, help="people root (default: one built person)")
    bench.add_argument("--steps", type=int, default=200, help="live env steps to time")
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    bench.set_defaults(run=run_bench_sim)
    bench_cache = bench_subparsers.add_parser(
        "cache", help="face-window vs full-frame recognition parity, and cache build speed"
    )
    bench_cache.add_argument(
        "--humans-seed", dest="humans_seed", type=int, required=True,
        help="people seed (built once into the cache dir; use one you did not develop on)",
    )  # fmt: skip
    bench_cache.add_argument("--humans", type=int, default=4, help="people (at least 4)")
    bench_cache.add_argument("--poses", type=int, default=400, help="random parity poses")
    bench_cache.add_argument("--seed", type=int, default=0, help="seed of the parity poses")
    bench_cache.add_argument("--workers", type=int, default=2, help="processes")
    bench_cache.add_argument(
        "--obs-size", dest="obs_size", type=_size, default=(160, 120),
        help="observation size of the timed scenes (the training one)",
    )  # fmt: skip
    bench_cache.add_argument(
        "--max-arc-deg", dest="max_arc_deg", type=float, default=180.0,
        help="parity poses within this angle of the face (180: any arc)",
    )  # fmt: skip
    bench_cache.add_argument("--json", action="store_true", help="print one JSON object")
    bench_cache.set_defaults(run=run_bench_cache)


def _size(text: str) -> tuple[int, int]:
    width, _, height = text.lower().partition("x")
    try:
        return int(width), int(height)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None


def _register_sim(subparsers: Any) -> None:
    from activeface.zenoh_session import add_zenoh_flags

    sim = subparsers.add_parser(
        "sim",
        help="simulated drone on Zenoh (--drone ID), or `sim cache ...`",
        description="Without an action: run a simulated drone speaking the Zenoh contract.",
    )
    sim.add_argument("--drone", help="drone id (the <drone> in every key)")
    sim.add_argument("--mode", choices=["lockstep", "realtime"])
    sim.add_argument("--fps", type=float, help="realtime frame rate")
    sim.add_argument("--human", type=Path, help="person folder, or a `humans build` root")
    sim.add_argument("--person", type=int, help="index of the person under a people root")
    sim.add_argument("--setup", type=int, choices=[1, 2])
    sim.add_argument("--seed", type=int, help="heading, light and start angle")
    sim.add_argument("--distance-m", dest="distance_m", type=float, help="start distance")
    sim.add_argument("--arc-deg", dest="arc_deg", type=float, help="start angle (0: frontal)")
    sim.add_argument(
        "--renderer", choices=["tiny", "egl"], help="TinyRenderer (default) or PyBullet's EGL"
    )
    sim.add_argument(
        "--recognition", choices=["full", "window"],
        help="camera/hires: the full frame (default) or only the centred face window",
    )  # fmt: skip
    add_zenoh_flags(sim)
    sim.set_defaults(run=run_drone)
    actions = sim.add_subparsers(dest="sim_action", metavar="ACTION")
    cache = actions.add_parser("cache", help="render cache for the cached env")
    cache_actions = cache.add_subparsers(dest="cache_action", required=True, metavar="ACTION")
    build = cache_actions.add_parser(
        "build", help="render and recognise every grid pose (resumes an interrupted build)"
    )
    build.add_argument("--humans", type=Path, required=True, help="people root")
    build.add_argument("--out", type=Path, required=True, help="cache directory")
    build.add_argument("--setup", type=int, choices=[1, 2], default=2, help="1 caches arc 0 only")
    build.add_argument("--people", type=int, help="use only the first N people")
    build.add_argument("--scenes-per-person", dest="scenes_per_person", type=int, default=1)
    build.add_argument("--seed", type=int, default=0, help="scene headings and lights")
    build.add_argument("--workers", type=int, default=1, help="processes")
    build.add_argument("--policy-size", dest="policy_size", type=_size, default=(400, 300))
    build.add_argument("--hires-size", dest="hires_size", type=_size, default=(1024, 768))
    build.add_argument(
        "--obs-size", dest="obs_size", type=_size, default=(0, 0),
        help="store observations resized to WxH (default: the policy camera's size)",
    )  # fmt: skip
    build.add_argument("--min-distance-m", dest="min_distance_m", type=float, default=0.5)
    build.add_argument(
        "--max-distance-m", dest="max_distance_m", type=float,
        help="farthest cached pose (default: 20 for setup 1, 8 for setup 2: its starts reach 8 m)",
    )  # fmt: skip
    build.add_argument("--arc-step-deg", dest="arc_step_deg", type=float, default=5.0)
    build.add_argument(
        "--recognition", choices=["window", "full"], default="window",
        help="what the recognizer sees: the face window (default) or the full frame",
    )  # fmt: skip
    build.set_defaults(run=run_cache_build)
    info = cache_actions.add_parser("info", help="size and completeness of a cache")
    info.add_argument("dir", type=Path)
    info.set_defaults(run=run_cache_info)
    oracle = cache_actions.add_parser(
        "oracle", help="the best confidence any policy reaches from each start (BFS over the grid)"
    )
    oracle.add_argument("dir", type=Path, metavar="CACHE", help="a built render cache")
    oracle.add_argument("--budget", type=int, default=400, help="steps, the final stay included")
    oracle.add_argument(
        "--cutoff-distance", dest="cutoff_distance", type=float, default=None,
        help="cut-off (default: the simulator's, activeface.decision)",
    )  # fmt: skip
    oracle.add_argument(
        "--json", dest="json_path", nargs="?", const="-", metavar="PATH",
        help="every start pose and the cells as JSON (to PATH, or stdout)",
    )  # fmt: skip
    oracle.add_argument(
        "--md", dest="md_path", nargs="?", const="-", metavar="PATH",
        help="the cells as a markdown table (to PATH, or stdout; the default output)",
    )  # fmt: skip
    oracle.add_argument("--plot", dest="plot_path", type=Path, help="PNG plot")
    oracle.set_defaults(run=run_cache_oracle)


def run_drone(args: argparse.Namespace) -> int:
    import logging

    from activeface.config import settings_from_args
    from activeface.errors import CommandError
    from activeface.sim.drone import DroneSettings, serve

    if args.drone is None:
        raise CommandError("sim: give --drone ID (or an action such as `cache build`)")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    serve(settings_from_args(DroneSettings, args))
    return 0


def cache_spec(args: argparse.Namespace) -> Any:
    """The :class:`CacheSpec` of ``sim cache build`` arguments."""
    from activeface.people import people_dirs
    from activeface.sim.render_cache import plan_cache
    from activeface.sim.world import WorldConfig

    people = [p.resolve() for p in people_dirs(args.humans)][: args.people]
    config = WorldConfig(
        policy_width_px=args.policy_size[0],
        policy_height_px=args.policy_size[1],
        hires_width_px=args.hires_size[0],
        hires_height_px=args.hires_size[1],
        observation_width_px=args.obs_size[0],
        observation_height_px=args.obs_size[1],
        min_distance_m=args.min_distance_m,
        max_distance_m=(20.0 if args.setup == 1 else 8.0)
        if args.max_distance_m is None
        else args.max_distance_m,
        arc_step_deg=args.arc_step_deg,
    )
    return plan_cache(
        config,
        people,
        setup=args.setup,
        scenes_per_person=args.scenes_per_person,
        seed=args.seed,
        recognition=args.recognition,
    )


def run_cache_build(args: argparse.Namespace) -> int:
    import time

    from activeface.errors import CommandError
    from activeface.people import people_dirs
    from activeface.sim.render_cache import (
        CacheMismatch,
        build_with_progress,
        cache_size_bytes,
        check_manifest,
    )

    if args.workers < 1 or args.scenes_per_person < 1:
        raise CommandError("--workers and --scenes-per-person must be at least 1")
    try:
        people_dirs(args.humans)
    except FileNotFoundError:
        raise CommandError(
            f"no people under {args.humans} (run `activeface humans build`)"
        ) from None
    try:
        spec = cache_spec(args)
        check_manifest(args.out, spec)
    except ValueError as error:  # the world config's own checks, or another cache there
        raise CommandError(str(error)) from None
    poses = len(spec.scenes) * spec.poses_per_scene
    start = time.perf_counter()
    try:
        build_with_progress(args.out, spec, args.workers, "rendering and recognising poses")
    except CacheMismatch as error:
        raise CommandError(str(error)) from None
    summary = {
        "dir": str(args.out),
        "scenes": len(spec.scenes),
        "poses": poses,
        "recognition": spec.recognition,
        "seconds": round(time.perf_counter() - start, 1),
        "bytes_on_disk": cache_size_bytes(args.out),
        "bytes_in_memory_per_scene": spec.scene_bytes_in_memory,
    }
    print(json.dumps(summary))
    return 0


def _read_spec(root: Path) -> Any:
    """The manifest of the cache at ``root``; a missing or foreign one is a CommandError."""
    from activeface.errors import CommandError
    from activeface.sim.render_cache import MANIFEST, CacheMismatch, CacheSpec

    manifest = root / MANIFEST
    if not manifest.is_file():
        raise CommandError(f"no render cache at {root} (no {MANIFEST}; see `sim cache build`)")
    try:
        return CacheSpec.from_json(manifest.read_text())
    except (CacheMismatch, KeyError, TypeError) as error:
        raise CommandError(f"{manifest} is not a render cache manifest ({error})") from None


def run_cache_info(args: argparse.Namespace) -> int:
    from activeface.sim.render_cache import cache_size_bytes, missing_rows

    spec = _read_spec(args.dir)
    print(
        json.dumps(
            {
                "dir": str(args.dir),
                "people": len(spec.people),
                "scenes": len(spec.scenes),
                "recognition": spec.recognition,
                "radius_steps": [spec.radius_steps.start, spec.radius_steps.stop - 1],
                "arcs": len(spec.arcs),
                "poses": len(spec.scenes) * spec.poses_per_scene,
                "rows_missing": len(missing_rows(args.dir, spec)),
                "bytes_on_disk": cache_size_bytes(args.dir),
                "bytes_in_memory": len(spec.scenes) * spec.scene_bytes_in_memory,
                "bytes_in_memory_per_scene": spec.scene_bytes_in_memory,
            }
        )
    )
    return 0


def run_cache_oracle(args: argparse.Namespace) -> int:
    import sys

    from activeface.decision import SIMULATED_CUTOFF_DISTANCE
    from activeface.errors import CommandError
    from activeface.sim.oracle import oracle_markdown, oracle_report, write_oracle_plot
    from activeface.sim.render_cache import RenderCache

    if args.budget < 1:
        raise CommandError(f"--budget must be at least 1 step (the stay), got {args.budget}")
    cutoff = args.cutoff_distance or SIMULATED_CUTOFF_DISTANCE
    if cutoff <= 0:
        raise CommandError(f"--cutoff-distance must be positive, got {cutoff}")
    if args.json_path == "-" and args.md_path == "-":
        raise CommandError("--json and --md cannot both go to stdout: give one of them a PATH")
    _read_spec(args.dir)
    try:
        cache = RenderCache.load(args.dir)
    except (ValueError, OSError) as error:
        raise CommandError(str(error)) from None
    report = oracle_report(cache, args.budget, cutoff)
    outputs = [
        (args.json_path, json.dumps(report) + "\n"),
        (args.md_path or (None if args.json_path else "-"), oracle_markdown(report)),
    ]
    for target, text in outputs:
        if target == "-":
            sys.stdout.write(text)
        elif target is not None:
            Path(target).write_text(text)
    if args.plot_path is not None:
        write_oracle_plot(report, args.plot_path)
    return 0


def run_bench_sim(args: argparse.Namespace) -> int:
    from activeface.reporting import print_report
    from activeface.sim.bench import run_sim_benchmark

    print_report(run_sim_benchmark(args.humans, live_steps=args.steps), as_json=args.json)
    return 0


def run_bench_cache(args: argparse.Namespace) -> int:
    from activeface.errors import CommandError
    from activeface.reporting import print_report
    from activeface.sim.bench_cache import run_cache_benchmark

    if args.humans < 4 or args.poses < 1 or args.workers < 1:
        raise CommandError("need --humans >= 4, --poses >= 1 and --workers >= 1")
    if not 0 <= args.max_arc_deg <= 180:
        raise CommandError(f"--max-arc-deg must be in [0, 180], got {args.max_arc_deg}")
    report = run_cache_benchmark(
        args.humans_seed,
        people_count=args.humans,
        poses=args.poses,
        seed=args.seed,
        workers=args.workers,
        obs_size=args.obs_size,
        max_arc_deg=args.max_arc_deg,
    )
    print_report(report, as_json=args.json)
    return 0


def run_build(args: argparse.Namespace) -> int:
    from activeface.sim.humans import build_people

    dirs = build_people(seed=args.seed, count=args.count, out_root=args.out)
    print(json.dumps({"seed": args.seed, "count": len(dirs), "people": [str(d) for d in dirs]}))
    return 0


def run_gallery_images(args: argparse.Namespace) -> int:
    from activeface.people import people_dirs
    from activeface.sim.reward import write_gallery_images
    from activeface.sim.world import WorldConfig

    width, height = args.size
    config = WorldConfig(hires_width_px=width, hires_height_px=height)
    paths = write_gallery_images(people_dirs(args.dir), config)
    print(json.dumps({"gallery": [{"name": p.parent.name, "image": str(p)} for p in paths]}))
    return 0


def _report(args: argparse.Namespace) -> Any:
    from activeface.decision import SIMULATED_CUTOFF_DISTANCE
    from activeface.people import people_dirs
    from activeface.sim.humans_check import check_people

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
