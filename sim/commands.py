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
            help="cut-off (default: the simulator's, activeface.recognition)",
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
    build.add_argument("--max-distance-m", dest="max_distance_m", type=float, default=20.0)
    build.add_argument("--arc-step-deg", dest="arc_step_deg", type=float, default=5.0)
    build.set_defaults(run=run_cache_build)
    info = cache_actions.add_parser("info", help="size and completeness of a cache")
    info.add_argument("dir", type=Path)
    info.set_defaults(run=run_cache_info)


def run_drone(args: argparse.Namespace) -> int:
    import logging

    from activeface.config import settings_from_args
    from activeface.sim.drone import DroneSettings, serve

    if args.drone is None:
        raise SystemExit("activeface sim: give --drone ID (or an action such as `cache build`)")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    serve(settings_from_args(DroneSettings, args))
    return 0


def cache_spec(args: argparse.Namespace) -> Any:
    """The :class:`CacheSpec` of ``sim cache build`` arguments."""
    from activeface.people import people_dirs
    from activeface.sim.render_cache import CacheSpec, person_digest, plan_scenes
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
        max_distance_m=args.max_distance_m,
        arc_step_deg=args.arc_step_deg,
    )
    scenes, owners = plan_scenes(people, args.scenes_per_person, args.seed)
    return CacheSpec(
        config=config,
        people=people,
        people_sha256=[person_digest(p) for p in people],
        scenes=scenes,
        scene_person=owners,
        arcs=[0] if args.setup == 1 else list(range(config.arc_positions)),
    )


def run_cache_build(args: argparse.Namespace) -> int:
    import time

    from rich.progress import Progress

    from activeface.sim.render_cache import build, cache_size_bytes, missing_rows

    spec = cache_spec(args)
    poses = len(spec.scenes) * len(spec.radius_steps) * len(spec.arcs)
    start = time.perf_counter()
    with Progress() as progress:
        task = progress.add_task("rendering and recognising poses", total=poses)
        progress.update(task, completed=poses - len(missing_rows(args.out, spec)) * len(spec.arcs))
        for count in build(args.out, spec, workers=args.workers):
            progress.advance(task, count)
    summary = {
        "dir": str(args.out),
        "scenes": len(spec.scenes),
        "poses": poses,
        "seconds": round(time.perf_counter() - start, 1),
        "bytes_on_disk": cache_size_bytes(args.out),
    }
    print(json.dumps(summary))
    return 0


def run_cache_info(args: argparse.Namespace) -> int:
    from activeface.sim.render_cache import MANIFEST, CacheSpec, cache_size_bytes, missing_rows

    spec = CacheSpec.from_json((args.dir / MANIFEST).read_text())
    rows = len(spec.scenes) * len(spec.radius_steps)
    config = spec.config
    frame_bytes = config.observation_size[0] * config.observation_size[1] * 3
    print(
        json.dumps(
            {
                "dir": str(args.dir),
                "people": len(spec.people),
                "scenes": len(spec.scenes),
                "radius_steps": [spec.radius_steps.start, spec.radius_steps.stop - 1],
                "arcs": len(spec.arcs),
                "poses": rows * len(spec.arcs),
                "rows_missing": len(missing_rows(args.dir, spec)),
                "bytes_on_disk": cache_size_bytes(args.dir),
                "bytes_in_memory": rows * len(spec.arcs) * frame_bytes,
            }
        )
    )
    return 0


def run_bench_sim(args: argparse.Namespace) -> int:
    from activeface.reporting import print_report
    from activeface.sim.bench import run_sim_benchmark

    print_report(run_sim_benchmark(args.humans, live_steps=args.steps), as_json=args.json)
    return 0


def run_build(args: argparse.Namespace) -> int:
    from activeface.sim.humans import build_people

    dirs = build_people(seed=args.seed, count=args.count, out_root=args.out)
    print(json.dumps({"seed": args.seed, "count": len(dirs), "people": [str(d) for d in dirs]}))
    return 0


def run_gallery_images(args: argparse.Namespace) -> int:
    from activeface.people import people_dirs
    from activeface.sim.recognition import write_gallery_images
    from activeface.sim.world import WorldConfig

    width, height = args.size
    config = WorldConfig(hires_width_px=width, hires_height_px=height)
    paths = write_gallery_images(people_dirs(args.dir), config)
    print(json.dumps({"gallery": [{"name": p.parent.name, "image": str(p)} for p in paths]}))
    return 0


def _report(args: argparse.Namespace) -> Any:
    from activeface.people import people_dirs
    from activeface.recognition import SIMULATED_CUTOFF_DISTANCE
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
