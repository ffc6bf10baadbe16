"""``activeface humans build | check | preview``, ``activeface sim`` (drone node, render cache),
``activeface bench sim | cache`` and ``activeface bench gallery``.

``bench gallery`` measures the service's gallery (:mod:`activeface.server.bench.gallery`); its
command is here because its real set is the simulator's renders (:mod:`activeface.sim.real_set`),
and the server imports no simulator. Registered first, it keeps its place in ``bench --help``,
after the server's benchmarks.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from activeface.sim.settings import (
        CacheBuildOptions,
        HumansCheckOptions,
        HumansPreviewOptions,
    )


def register(subparsers: Any, bench_subparsers: Any) -> None:
    from activeface.config import add_command
    from activeface.sim import settings

    humans = subparsers.add_parser("humans", help="seeded MakeHuman people for the simulator")
    actions = humans.add_subparsers(dest="humans_action", required=True, metavar="ACTION")
    for name, model, run, help_text in (
        ("build", settings.HumansBuildOptions, run_build,
         "generate COUNT people from SEED into OUT"),
        ("check", settings.HumansCheckOptions, run_check,
         "render the people, run the real recognizer, print the metrics"),
        ("preview", settings.HumansPreviewOptions, run_preview,
         "contact sheet (frontal, 45 degrees, back) and distance histogram"),
        ("gallery", settings.HumansGalleryOptions, run_gallery_images,
         "write each person's gallery image (frontal, 1 m) as <person>/gallery.png"),
    ):  # fmt: skip
        add_command(actions, name, help_text, run, model)

    _register_sim(subparsers)
    from activeface.server.bench.options import GalleryBenchOptions

    for name, bench_model, bench_run, help_text in (
        ("gallery", GalleryBenchOptions, run_bench_gallery,
         "gallery store and indexes (exact, HNSW) at up to a million identities"),
        ("sim", settings.SimBenchOptions, run_bench_sim, "renderer, live env and cached env speed"),
        ("cache", settings.CacheBenchOptions, run_bench_cache,
         "face-window vs full-frame recognition parity, and cache build speed"),
    ):  # fmt: skip
        add_command(bench_subparsers, name, help_text, bench_run, bench_model)


def _register_sim(subparsers: Any) -> None:
    from activeface.config import add_command, add_flags
    from activeface.sim import settings
    from activeface.sim.settings import DroneSettings

    sim = subparsers.add_parser(
        "sim",
        help="simulated drone on Zenoh (--human PEOPLE), or `sim cache ...`",
        description="Without an action: run a simulated drone speaking the Zenoh contract.",
    )
    add_flags(sim, DroneSettings)
    sim.set_defaults(run=run_drone, options=DroneSettings)
    actions = sim.add_subparsers(dest="sim_action", metavar="ACTION")
    cache = actions.add_parser("cache", help="render cache for the cached env")
    cache_actions = cache.add_subparsers(dest="cache_action", required=True, metavar="ACTION")
    for name, model, run, help_text in (
        ("build", settings.CacheBuildOptions, run_cache_build,
         "render and recognise every grid pose (resumes an interrupted build)"),
        ("info", settings.CacheInfoOptions, run_cache_info, "size and completeness of a cache"),
        ("oracle", settings.CacheOracleOptions, run_cache_oracle,
         "the best confidence any policy reaches from each start (BFS over the grid)"),
    ):  # fmt: skip
        add_command(cache_actions, name, help_text, run, model)


def run_drone(args: argparse.Namespace) -> int:
    import logging

    from activeface.config import options_from_args
    from activeface.errors import CommandError
    from activeface.sim.drone import serve
    from activeface.sim.settings import DroneSettings

    settings = options_from_args(DroneSettings, args)
    if settings.human is None:
        raise CommandError(
            "sim: give --human PEOPLE (a person folder or a `humans build` root) to run a "
            "simulated drone, or an action such as `cache build`"
        )
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    serve(settings)
    return 0


def _cache_spec(options: CacheBuildOptions) -> Any:
    """The :class:`CacheSpec` of ``sim cache build``'s options."""
    from activeface.people import people_dirs
    from activeface.sim.reach import SIMULATED_REACH
    from activeface.sim.render_cache import plan_cache
    from activeface.sim.settings import WorldConfig

    people = [p.resolve() for p in people_dirs(options.humans)][: options.people]
    config = WorldConfig(
        policy_width_px=options.policy_size[0],
        policy_height_px=options.policy_size[1],
        hires_width_px=options.hires_size[0],
        hires_height_px=options.hires_size[1],
        observation_width_px=options.obs_size[0],
        observation_height_px=options.obs_size[1],
        min_distance_m=options.min_distance_m,
        max_distance_m=(20.0 if options.setup == 1 else 8.0)
        if options.max_distance_m is None
        else options.max_distance_m,
        arc_step_deg=options.arc_step_deg,
    )
    return plan_cache(
        config,
        people,
        setup=options.setup,
        scenes_per_person=options.scenes_per_person,
        seed=options.seed,
        recognition=options.recognition,
        reach=SIMULATED_REACH if options.reach else None,
    )


def run_cache_build(args: argparse.Namespace) -> int:
    import time

    from activeface.config import options_from_args
    from activeface.errors import CommandError
    from activeface.people import people_dirs
    from activeface.sim.render_cache import (
        TABLE,
        build_with_progress,
        cache_size_bytes,
        check_manifest,
        open_table,
    )
    from activeface.sim.settings import CacheBuildOptions

    options = options_from_args(CacheBuildOptions, args)
    try:
        people_dirs(options.humans)
    except FileNotFoundError:
        raise CommandError(
            f"no people under {options.humans} (run `activeface humans build`)"
        ) from None
    try:
        spec = _cache_spec(options)
        check_manifest(options.out, spec)
    except ValueError as error:  # the world config's own checks, or another cache there
        raise CommandError(str(error)) from None
    open_table(options.recognitions or options.out / TABLE, spec)  # refused before any output
    poses = len(spec.scenes) * spec.poses_per_scene
    start = time.perf_counter()
    stats = build_with_progress(
        options.out,
        spec,
        options.workers,
        "rendering and recognising poses",
        options.recognitions,
        options.ray,
    )
    summary = {
        "dir": str(options.out),
        "scenes": len(spec.scenes),
        "poses": poses,
        "recognition": spec.recognition,
        "reach": options.reach,
        "ray": options.ray,
        "rows_recognised": stats.rows_recognised,
        "rows_from_table": stats.rows_from_table,
        "seconds": round(time.perf_counter() - start, 1),
        "bytes_on_disk": cache_size_bytes(options.out),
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
    from activeface.config import options_from_args
    from activeface.sim.render_cache import cache_size_bytes, missing_rows
    from activeface.sim.settings import CacheInfoOptions

    options = options_from_args(CacheInfoOptions, args)
    spec = _read_spec(options.dir)
    print(
        json.dumps(
            {
                "dir": str(options.dir),
                "people": len(spec.people),
                "scenes": len(spec.scenes),
                "recognition": spec.recognition,
                "radius_steps": [spec.radius_steps.start, spec.radius_steps.stop - 1],
                "arcs": len(spec.arcs),
                "poses": len(spec.scenes) * spec.poses_per_scene,
                "rows_missing": len(missing_rows(options.dir, spec)),
                "bytes_on_disk": cache_size_bytes(options.dir),
                "bytes_in_memory": len(spec.scenes) * spec.scene_bytes_in_memory,
                "bytes_in_memory_per_scene": spec.scene_bytes_in_memory,
            }
        )
    )
    return 0


def run_cache_oracle(args: argparse.Namespace) -> int:
    import sys

    from activeface.config import options_from_args
    from activeface.decision import SIMULATED_CUTOFF_DISTANCE
    from activeface.errors import CommandError
    from activeface.sim.oracle import oracle_markdown, oracle_report, write_oracle_plot
    from activeface.sim.render_cache import RenderCache
    from activeface.sim.settings import CacheOracleOptions

    options = options_from_args(CacheOracleOptions, args)
    cutoff = options.cutoff_distance or SIMULATED_CUTOFF_DISTANCE
    if options.json_path == "-" and options.md_path == "-":
        raise CommandError("--json and --md cannot both go to stdout: give one of them a PATH")
    _read_spec(options.dir)
    try:
        cache = RenderCache.load(options.dir)
    except (ValueError, OSError) as error:
        raise CommandError(str(error)) from None
    report = oracle_report(cache, options.budget, cutoff)
    outputs = [
        (options.json_path, json.dumps(report) + "\n"),
        (options.md_path or (None if options.json_path else "-"), oracle_markdown(report)),
    ]
    for target, text in outputs:
        if target == "-":
            sys.stdout.write(text)
        elif target is not None:
            Path(target).write_text(text)
    if options.plot_path is not None:
        write_oracle_plot(report, options.plot_path)
    return 0


def run_bench_gallery(args: argparse.Namespace) -> int:
    import sys

    from activeface.config import options_from_args
    from activeface.reporting import print_report
    from activeface.server.bench.gallery import run_gallery_benchmark
    from activeface.server.bench.options import GalleryBenchOptions
    from activeface.sim.real_set import render_real_set

    options = options_from_args(GalleryBenchOptions, args)
    options = options.model_copy(update={"progress": options.progress and sys.stderr.isatty()})
    print_report(run_gallery_benchmark(options, render_real_set), as_json=options.json_output)
    return 0


def run_bench_sim(args: argparse.Namespace) -> int:
    from activeface.config import options_from_args
    from activeface.reporting import print_report
    from activeface.sim.bench import run_sim_benchmark
    from activeface.sim.settings import SimBenchOptions

    options = options_from_args(SimBenchOptions, args)
    print_report(
        run_sim_benchmark(options.humans, live_steps=options.steps), as_json=options.json_output
    )
    return 0


def run_bench_cache(args: argparse.Namespace) -> int:
    from activeface.config import options_from_args
    from activeface.reporting import print_report
    from activeface.sim.bench_cache import run_cache_benchmark
    from activeface.sim.settings import CacheBenchOptions

    options = options_from_args(CacheBenchOptions, args)
    report = run_cache_benchmark(
        options.humans_seed,
        people_count=options.humans,
        poses=options.poses,
        skip_sample=options.skip_sample,
        seed=options.seed,
        workers=options.workers,
        obs_size=options.obs_size,
        max_arc_deg=options.max_arc_deg,
    )
    print_report(report, as_json=options.json_output)
    return 0


def run_build(args: argparse.Namespace) -> int:
    from activeface.config import options_from_args
    from activeface.sim.humans import build_people
    from activeface.sim.settings import HumansBuildOptions

    options = options_from_args(HumansBuildOptions, args)
    dirs = build_people(seed=options.seed, count=options.count, out_root=options.out)
    print(json.dumps({"seed": options.seed, "count": len(dirs), "people": [str(d) for d in dirs]}))
    return 0


def run_gallery_images(args: argparse.Namespace) -> int:
    from activeface.config import options_from_args
    from activeface.people import people_dirs
    from activeface.sim.reward import write_gallery_images
    from activeface.sim.settings import HumansGalleryOptions, WorldConfig

    options = options_from_args(HumansGalleryOptions, args)
    width, height = options.size
    config = WorldConfig(hires_width_px=width, hires_height_px=height)
    paths = write_gallery_images(people_dirs(options.dir), config)
    print(json.dumps({"gallery": [{"name": p.parent.name, "image": str(p)} for p in paths]}))
    return 0


def _report(options: HumansCheckOptions | HumansPreviewOptions) -> Any:
    from activeface.decision import SIMULATED_CUTOFF_DISTANCE
    from activeface.people import people_dirs
    from activeface.sim.humans_check import check_people

    dirs = people_dirs(options.dir)
    cutoff = options.cutoff_distance or SIMULATED_CUTOFF_DISTANCE
    return dirs, check_people(dirs, cutoff, queries_per_person=options.queries, seed=options.seed)


def run_check(args: argparse.Namespace) -> int:
    from activeface.config import options_from_args
    from activeface.sim.settings import HumansCheckOptions

    options = options_from_args(HumansCheckOptions, args)
    _, report = _report(options)
    summary = report.summary()
    if options.json_output:
        print(json.dumps(summary))
    else:
        for key, value in summary.items():
            print(f"{key}: {value}")
    return 0


def run_preview(args: argparse.Namespace) -> int:
    from activeface.config import options_from_args
    from activeface.sim.humans_check import write_preview
    from activeface.sim.settings import HumansPreviewOptions

    options = options_from_args(HumansPreviewOptions, args)
    dirs, report = _report(options)
    write_preview(dirs, report, options.out)
    print(json.dumps({"preview": str(options.out), **report.summary()}))
    return 0
