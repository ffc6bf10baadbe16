"""``activeface server``, ``activeface bench server|load|memory|recognizer``, ``activeface
models convert``, ``activeface keys`` (:mod:`.keys_commands`) and ``activeface gallery copy``.

``bench gallery`` is the service's benchmark too, but its command is the simulator's
(:mod:`activeface.sim.commands`): its real set is rendered there, and the server imports no
simulator.
"""

from __future__ import annotations

import argparse
from typing import Any

#: The ``activeface server`` settings a benchmark takes and hands on to the server it starts.
RECOGNIZER_FIELDS = (
    "backend", "people", "detector", "upsample", "min_face_px", "max_face_px", "max_faces",
    "onnx_threads", "onnx_providers", "cache_dir",
)  # fmt: skip


def _add_model_flags(parser: argparse.ArgumentParser) -> None:
    from activeface.config import add_flags
    from activeface.server.settings import ServerSettings

    add_flags(parser.add_argument_group("server"), ServerSettings, only=RECOGNIZER_FIELDS)


def register(subparsers: Any, bench_subparsers: Any) -> None:
    from activeface.config import add_command
    from activeface.server.settings import ServerSettings

    add_command(
        subparsers, "server", "run the recognition service (uvicorn)", run_server, ServerSettings
    )

    from activeface.server.bench import options as bo

    for name, model, run, recognizer, help_text in (
        ("server", bo.ServerBenchOptions, run_bench, True,
         "latency and throughput of /v1/identify on a 640x480 image with one face"),
        ("load", bo.LoadBenchOptions, run_bench_load, True,
         "many clients: identify and gallery reads during enrolments (docs/reliability)"),
        ("memory", bo.MemoryBenchOptions, run_bench_memory, True,
         "server RSS under 12 MP JPEG uploads, one at a time then all at once"),
        ("recognizer", bo.RecognizerBenchOptions, run_bench_recognizer, False,
         "ONNX vs dlib-bin: embedding and MMOD detection speed and parity"),
    ):  # fmt: skip
        parser = add_command(bench_subparsers, name, help_text, run, model)
        if recognizer:
            _add_model_flags(parser)
        parser.set_defaults(run=run, options=(model, ServerSettings) if recognizer else model)

    models = subparsers.add_parser(
        "models", help="the shipped policies, and the recognizer's ONNX models in the cache"
    )
    actions = models.add_subparsers(dest="models_action", required=True, metavar="ACTION")
    add_command(
        actions, "convert",
        "convert dlib's .dat networks to ONNX into the cache (with a manifest)",
        run_convert, bo.ModelsConvertOptions,
    )  # fmt: skip
    from activeface import policies

    policies.register(actions)
    from activeface.server import keys_commands

    keys_commands.register(subparsers)


def register_gallery_copy(gallery_actions: Any) -> None:
    """``activeface gallery copy``: an action of the client's ``gallery`` command (whose others
    speak HTTP) that works on the stores themselves, so it is defined here and the client only
    calls this (docs/architecture.md: the client imports no other server module but its wire
    schemas)."""
    from activeface.config import add_command
    from activeface.server.settings import GalleryCopyOptions

    add_command(
        gallery_actions, "copy",
        "copy a gallery store into another, empty one (SQLite -> PostgreSQL)",
        _run_gallery_copy, GalleryCopyOptions,
    )  # fmt: skip


def _run_gallery_copy(args: argparse.Namespace) -> int:
    from activeface.server.gallery.copy import run_gallery_copy

    return run_gallery_copy(args)


def run_server(args: argparse.Namespace) -> int:
    from activeface.config import options_from_args
    from activeface.errors import CommandError
    from activeface.server.data_dir_lock import DataDirLock, DataDirLocked
    from activeface.server.settings import ServerSettings

    settings = options_from_args(ServerSettings, args)
    # One server per SQLite gallery: taken before the gallery, the key file or the models are
    # touched, and held until this process exits (the kernel drops it on any exit). Replicas
    # of a PostgreSQL gallery may share a data dir.
    lock = DataDirLock(settings.data_dir)
    try:
        if settings.gallery_url.startswith("sqlite:"):
            lock.acquire()
    except DataDirLocked as error:
        raise CommandError(str(error)) from None
    except OSError as error:
        raise CommandError(f"cannot lock the data dir {settings.data_dir}: {error}") from None
    try:
        import uvicorn

        from activeface.server.app import create_app
        from activeface.server.http_protocol import guarded_protocol

        app = create_app(settings)  # a gallery that cannot be opened: GalleryUnavailable
        refused = app.state.metrics.connections_refused
        protocol = guarded_protocol(
            settings.max_header_bytes,
            settings.header_timeout_s,
            lambda reason: refused.labels(reason).inc(),
        )
        config = uvicorn.Config(
            app, host=settings.host, port=settings.port, log_level=settings.log_level,
            http=protocol, h11_max_incomplete_event_size=settings.max_header_bytes,
            timeout_graceful_shutdown=settings.shutdown_timeout_s,
            timeout_keep_alive=settings.keep_alive_timeout_s,
        )  # fmt: skip
        uvicorn.Server(config).run()
    finally:
        lock.release()
    return 0


def _server_args(args: argparse.Namespace) -> tuple[str, ...]:
    """The recognizer flags given to a bench command, for the ``activeface server`` it starts."""
    from activeface.config import forwarded_flags
    from activeface.server.settings import ServerSettings

    return forwarded_flags(ServerSettings, args, RECOGNIZER_FIELDS)


def run_bench(args: argparse.Namespace) -> int:
    from activeface.config import options_from_args
    from activeface.reporting import print_report
    from activeface.server.bench.options import ServerBenchOptions
    from activeface.server.bench.server import run_server_benchmark

    options = options_from_args(ServerBenchOptions, args)
    options = options.model_copy(update={"server_args": _server_args(args)})
    print_report(run_server_benchmark(options), as_json=options.json_output)
    return 0


def run_bench_load(args: argparse.Namespace) -> int:
    import os
    import sys

    from pydantic import SecretStr

    from activeface.config import options_from_args
    from activeface.errors import CommandError
    from activeface.private import read_key_file
    from activeface.reporting import print_report
    from activeface.server.bench.load import run_load_benchmark
    from activeface.server.bench.options import LoadBenchOptions

    options = options_from_args(LoadBenchOptions, args)
    api_key = os.environ.get("ACTIVEFACE_API_KEY") or None
    if options.api_key_file:  # named: missing or unreadable is one line, exit 2
        api_key = read_key_file(options.api_key_file)
    if options.url and not api_key:
        raise CommandError(
            "--url needs the server's gallery key: ACTIVEFACE_API_KEY or --api-key-file"
        )
    options = options.model_copy(
        update={
            "api_key": SecretStr(api_key) if api_key else None,
            "server_args": _server_args(args),
            "progress": options.progress and sys.stderr.isatty(),
        }
    )
    report = run_load_benchmark(options)
    print_report(report, as_json=options.json_output)
    return 0 if report["errors"] == 0 and report["lost_enrolments"] == 0 else 1


def run_bench_memory(args: argparse.Namespace) -> int:
    from activeface.config import options_from_args
    from activeface.reporting import print_report
    from activeface.server.bench.memory import run_memory_benchmark
    from activeface.server.bench.options import MemoryBenchOptions

    options = options_from_args(MemoryBenchOptions, args)
    options = options.model_copy(update={"server_args": _server_args(args)})
    report = run_memory_benchmark(options)
    print_report(report, as_json=options.json_output)
    return 0 if report["all_answered"] else 1


def run_bench_recognizer(args: argparse.Namespace) -> int:
    from activeface.config import options_from_args
    from activeface.reporting import print_report
    from activeface.server.bench.options import RecognizerBenchOptions
    from activeface.server.bench.recognizer import run_recognizer_benchmark

    options = options_from_args(RecognizerBenchOptions, args)
    report = run_recognizer_benchmark(
        runs=options.runs,
        min_face_px=options.min_face_px,
        onnx_threads=options.onnx_threads,
        parity_frames=options.parity_frames,
    )
    print_report(report, as_json=options.json_output)
    return 0


def run_convert(args: argparse.Namespace) -> int:
    import json

    from activeface.config import options_from_args
    from activeface.errors import CommandError
    from activeface.paths import default_cache_dir
    from activeface.server.bench.options import ModelsConvertOptions
    from activeface.server.onnx.model_cache import ensure_models, read_manifest

    options = options_from_args(ModelsConvertOptions, args)
    cache_dir = options.cache_dir or default_cache_dir()
    try:
        ensure_models(cache_dir, force=options.force)
    except OSError as error:  # a cache dir that cannot be written
        raise CommandError(f"cannot write the model cache {cache_dir}: {error}") from None
    manifest = {name: vars(record) for name, record in read_manifest(cache_dir).items()}
    print(json.dumps({"cache_dir": str(cache_dir), "models": manifest}, indent=2))
    return 0
