"""The ``activeface`` command line. Each component registers its own subcommands.

Registration modules import only argparse-level code, so ``activeface --help`` works on an edge
install without the server's or the simulator's dependencies.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from activeface import __version__


def build_parser() -> argparse.ArgumentParser:
    from activeface.client import commands as client_commands
    from activeface.server import commands as server_commands
    from activeface.sim import commands as sim_commands
    from activeface.training import commands as training_commands

    parser = argparse.ArgumentParser(
        prog="activeface",
        description="Active vision for face recognition: recognition service, edge, simulator.",
    )
    parser.add_argument("--version", action="version", version=f"activeface {__version__}")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    bench = subparsers.add_parser("bench", help="benchmarks (results go to docs/benchmarks.md)")
    bench_subparsers = bench.add_subparsers(dest="bench", required=True, metavar="BENCHMARK")
    server_commands.register(subparsers, bench_subparsers)
    client_commands.register(subparsers, bench_subparsers)
    sim_commands.register(subparsers, bench_subparsers)
    training_commands.register(subparsers, bench_subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    logging.getLogger("httpx").setLevel(logging.WARNING)  # one line per request is noise here
    result: int = args.run(args)
    return result


if __name__ == "__main__":
    sys.exit(main())
