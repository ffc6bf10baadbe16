"""``activeface server`` and ``activeface bench server``."""

from __future__ import annotations

import argparse
from typing import Any


def _add_model_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--backend", choices=["onnx", "dlib"], default=None, help="recognizer (default onnx)"
    )
    parser.add_argument(
        "--people",
        choices=["real", "simulated"],
        default=None,
        help="simulated: cut-off, detector and upsampling for rendered MakeHuman people",
    )
    parser.add_argument(
        "--detector",
        choices=["mmod", "hog", "hog+mmod"],
        default=None,
        help="face detector (default mmod; hog+mmod: MMOD only where HOG finds nothing)",
    )
    parser.add_argument("--upsample", type=int, default=None, help="detector upsampling (0-2)")
    parser.add_argument(
        "--min-face-px", dest="min_face_px", type=int, default=None,
        help="onnx MMOD: skip pyramid levels for faces smaller than this (0: all, as dlib)",
    )  # fmt: skip
    parser.add_argument(
        "--max-face-px", dest="max_face_px", type=int, default=None,
        help="onnx MMOD: skip pyramid levels for faces larger than this (0: all, as dlib)",
    )  # fmt: skip
    parser.add_argument(
        "--onnx-threads", dest="onnx_threads", type=int, default=None,
        help="ONNX Runtime intra-op threads (0: ORT default)",
    )  # fmt: skip
    parser.add_argument(
        "--onnx-provider", dest="onnx_providers", action="append", default=None,
        help="ONNX Runtime execution provider, repeatable, in order of preference",
    )  # fmt: skip
    parser.add_argument("--cache-dir", dest="cache_dir", default=None, help="model cache dir")


def register(subparsers: Any, bench_subparsers: Any) -> None:
    server = subparsers.add_parser("server", help="run the recognition service (uvicorn)")
    server.add_argument("--host", default=None, help="bind address (default 127.0.0.1)")
    server.add_argument("--port", type=int, default=None, help="port (default 8000)")
    server.add_argument("--data-dir", dest="data_dir", default=None, help="gallery and key dir")
    server.add_argument(
        "--cutoff-distance", dest="cutoff_distance", type=float, default=None,
        help="cut-off distance a of eq. 3-4 (default 0.6)",
    )  # fmt: skip
    server.add_argument(
        "--log-level", dest="log_level", choices=["debug", "info", "warning", "error"], default=None
    )
    _add_model_flags(server)
    server.set_defaults(run=run_server)

    bench = bench_subparsers.add_parser(
        "server", help="latency and throughput of /v1/identify on a 640x480 image with one face"
    )
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    bench.add_argument("--requests", type=int, default=20, help="sequential requests (p50/p99)")
    bench.add_argument("--concurrency", type=int, default=4, help="concurrent clients for rps")
    bench.add_argument(
        "--concurrent-requests", dest="concurrent_requests", type=int, default=60,
        help="requests sent by the concurrent clients in all",
    )  # fmt: skip
    _add_model_flags(bench)
    bench.set_defaults(run=run_bench)

    load = bench_subparsers.add_parser(
        "load", help="many clients: identify and gallery reads during enrolments (docs/reliability)"
    )
    load.add_argument("--json", action="store_true", help="print one JSON object")
    load.add_argument("--clients", type=int, default=16, help="concurrent clients in all")
    load.add_argument("--seconds", type=float, default=60.0, help="how long the clients run")
    load.add_argument(
        "--writers", type=int, default=None,
        help="clients that enrol (default: a quarter of the clients, at least one)",
    )  # fmt: skip
    load.add_argument(
        "--url", default=None,
        help="a running server (its key from ACTIVEFACE_API_KEY or --api-key-file); "
        "default: start one on loopback with a temporary gallery",
    )  # fmt: skip
    load.add_argument(
        "--api-key-file", dest="api_key_file", default=None, help="gallery key file for --url"
    )
    _add_model_flags(load)
    load.set_defaults(run=run_bench_load)

    memory = bench_subparsers.add_parser(
        "memory", help="server RSS under 12 MP JPEG uploads, one at a time then all at once"
    )
    memory.add_argument("--json", action="store_true", help="print one JSON object")
    memory.add_argument("--sequential", type=int, default=5, help="requests one at a time")
    memory.add_argument("--concurrent", type=int, default=8, help="requests sent at once")
    memory.add_argument(
        "--settle-s", dest="settle_s", type=float, default=10.0,
        help="wait after the burst before RSS is read again",
    )  # fmt: skip
    _add_model_flags(memory)
    memory.set_defaults(run=run_bench_memory)

    recognizer = bench_subparsers.add_parser(
        "recognizer", help="ONNX vs dlib-bin: embedding and MMOD detection speed and parity"
    )
    recognizer.add_argument("--json", action="store_true", help="print one JSON object")
    recognizer.add_argument("--runs", type=int, default=20, help="runs per median")
    recognizer.add_argument(
        "--min-face-px", dest="min_face_px", type=int, default=0,
        help="also time ONNX MMOD with this minimum face size (0: full pyramid only)",
    )  # fmt: skip
    recognizer.add_argument("--onnx-threads", dest="onnx_threads", type=int, default=0)
    recognizer.set_defaults(run=run_bench_recognizer)

    models = subparsers.add_parser("models", help="the converted ONNX models in the cache")
    actions = models.add_subparsers(dest="models_action", required=True, metavar="ACTION")
    convert = actions.add_parser(
        "convert", help="convert dlib's .dat networks to ONNX into the cache (with a manifest)"
    )
    convert.add_argument("--cache-dir", dest="cache_dir", default=None, help="model cache dir")
    convert.add_argument("--force", action="store_true", help="convert even if up to date")
    convert.set_defaults(run=run_convert)


def run_server(args: argparse.Namespace) -> int:
    from activeface.config import settings_from_args
    from activeface.errors import CommandError
    from activeface.server.data_dir_lock import DataDirLock, DataDirLocked
    from activeface.server.settings import ServerSettings

    settings = settings_from_args(ServerSettings, args)
    # One server per SQLite gallery: taken before the gallery, the key file or the models are
    # touched, and held until this process exits (the kernel drops it on any exit).
    lock = DataDirLock(settings.data_dir)
    try:
        lock.acquire()
    except DataDirLocked as error:
        raise CommandError(str(error)) from None
    except OSError as error:
        raise CommandError(f"cannot lock the data dir {settings.data_dir}: {error}") from None
    try:
        import uvicorn

        from activeface.server.app import create_app
        from activeface.server.heap import tune_allocator
        from activeface.server.http_protocol import guarded_protocol

        tune_allocator()
        app = create_app(settings)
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
    """The model flags given to a bench command, for the ``activeface server`` it starts."""
    server_args: list[str] = []
    for dest, flag in _SERVER_FLAGS.items():
        value = getattr(args, dest)
        for item in value if isinstance(value, list) else [value]:
            if item is not None:
                server_args.append(f"{flag}={item}")
    return tuple(server_args)


def run_bench(args: argparse.Namespace) -> int:
    from activeface.reporting import print_report
    from activeface.server.bench import BenchOptions, run_server_benchmark

    options = BenchOptions(
        requests=args.requests,
        concurrency=args.concurrency,
        concurrent_requests=args.concurrent_requests,
        server_args=_server_args(args),
    )
    print_report(run_server_benchmark(options), as_json=args.json)
    return 0


def run_bench_load(args: argparse.Namespace) -> int:
    import os
    import sys
    from pathlib import Path

    from activeface.errors import CommandError
    from activeface.reporting import print_report
    from activeface.server.bench_load import LoadOptions, run_load_benchmark

    api_key = os.environ.get("ACTIVEFACE_API_KEY") or None
    if args.api_key_file:
        api_key = Path(args.api_key_file).read_text().strip()
    if args.url and not api_key:
        raise CommandError(
            "--url needs the server's gallery key: ACTIVEFACE_API_KEY or --api-key-file"
        )
    options = LoadOptions(
        clients=args.clients,
        seconds=args.seconds,
        writers=args.writers,
        url=args.url,
        api_key=api_key,
        server_args=_server_args(args),
        progress=sys.stderr.isatty(),
    )
    report = run_load_benchmark(options)
    print_report(report, as_json=args.json)
    return 0 if report["errors"] == 0 and report["lost_enrolments"] == 0 else 1


# Flags of ``bench server`` handed on to the ``activeface server`` it starts: dest -> flag.
_SERVER_FLAGS = {
    "backend": "--backend",
    "people": "--people",
    "detector": "--detector",
    "upsample": "--upsample",
    "min_face_px": "--min-face-px",
    "max_face_px": "--max-face-px",
    "onnx_threads": "--onnx-threads",
    "onnx_providers": "--onnx-provider",
    "cache_dir": "--cache-dir",
}


def run_bench_memory(args: argparse.Namespace) -> int:
    from activeface.reporting import print_report
    from activeface.server.bench_memory import MemoryBenchOptions, run_memory_benchmark

    options = MemoryBenchOptions(
        sequential=args.sequential,
        concurrent=args.concurrent,
        settle_s=args.settle_s,
        server_args=_server_args(args),
    )
    report = run_memory_benchmark(options)
    print_report(report, as_json=args.json)
    return 0 if report["all_answered"] else 1


def run_bench_recognizer(args: argparse.Namespace) -> int:
    from activeface.reporting import print_report
    from activeface.server.bench_recognizer import run_recognizer_benchmark

    report = run_recognizer_benchmark(
        runs=args.runs, min_face_px=args.min_face_px, onnx_threads=args.onnx_threads
    )
    print_report(report, as_json=args.json)
    return 0


def run_convert(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from activeface.errors import CommandError
    from activeface.paths import default_cache_dir
    from activeface.server.onnx.model_cache import ensure_models, read_manifest

    cache_dir = Path(args.cache_dir) if args.cache_dir else default_cache_dir()
    try:
        ensure_models(cache_dir, force=args.force)
    except OSError as error:  # a cache dir that cannot be written
        raise CommandError(f"cannot write the model cache {cache_dir}: {error}") from None
    manifest = {name: vars(record) for name, record in read_manifest(cache_dir).items()}
    print(json.dumps({"cache_dir": str(cache_dir), "models": manifest}, indent=2))
    return 0
