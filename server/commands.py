"""``activeface server`` and ``activeface bench server``."""

from __future__ import annotations

import argparse
from typing import Any


def _add_model_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backend", choices=["dlib"], default=None, help="recognizer backend")
    parser.add_argument(
        "--detector", choices=["mmod", "hog"], default=None, help="face detector (default mmod)"
    )
    parser.add_argument("--upsample", type=int, default=None, help="detector upsampling (0-2)")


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
        "--concurrent-requests", dest="concurrent_requests", type=int, default=20,
        help="requests sent by the concurrent clients in all",
    )  # fmt: skip
    _add_model_flags(bench)
    bench.set_defaults(run=run_bench)


def run_server(args: argparse.Namespace) -> int:
    import uvicorn

    from activeface.config import settings_from_args
    from activeface.server.app import create_app
    from activeface.server.settings import ServerSettings

    settings = settings_from_args(ServerSettings, args)
    app = create_app(settings)
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=settings.log_level)
    return 0


def run_bench(args: argparse.Namespace) -> int:
    from activeface.server.bench import BenchOptions, print_report, run_server_benchmark

    options = BenchOptions(
        requests=args.requests,
        concurrency=args.concurrency,
        concurrent_requests=args.concurrent_requests,
        backend=args.backend or "dlib",
        detector=args.detector or "mmod",
    )
    print_report(run_server_benchmark(options), as_json=args.json)
    return 0
