"""The ``activeface`` command line. Each component registers its own subcommands.

Registration modules import only argparse-level code, so ``activeface --help`` works on an edge
install without the server's or the simulator's dependencies.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from typing import NoReturn

from activeface import __version__
from activeface.errors import USAGE_EXIT_CODE, ActivefaceError


class _Parser(argparse.ArgumentParser):
    """Bad flags fail like every other bad input: one line on stderr, exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(USAGE_EXIT_CODE, f"{self.prog}: error: {message} (see --help)\n")


def build_parser() -> argparse.ArgumentParser:
    from activeface.client import commands as client_commands
    from activeface.robots import commands as robot_commands
    from activeface.server import commands as server_commands
    from activeface.sim import commands as sim_commands
    from activeface.training import commands as training_commands

    parser = _Parser(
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
    robot_commands.register(subparsers, bench_subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    logging.getLogger("httpx").setLevel(logging.WARNING)  # one line per request is noise here
    try:
        result: int = args.run(args)
    except ActivefaceError as error:  # expected trouble: one line (activeface.errors)
        print(f"activeface: error: {error}", file=sys.stderr)
        return USAGE_EXIT_CODE
    except ModuleNotFoundError as error:
        if error.name is None or error.name.split(".")[0] in ("activeface", "tests"):
            raise  # a bug, not a missing extra
        extra = _EXTRAS.get(args.command, "all")
        print(
            f"activeface: error: `activeface {args.command}` needs {error.name}, which is not "
            f"installed: pip install 'activeface[{extra}]'",
            file=sys.stderr,
        )
        return USAGE_EXIT_CODE
    return result


#: The extra that brings what each command imports (pyproject.toml); others: "all".
_EXTRAS = {
    "server": "server", "models": "server", "edge": "edge", "demo": "server,sim,edge",
    "sim": "sim", "humans": "sim", "train": "sim,train", "export": "train",
    "eval": "sim,train,edge", "camera": "robots", "mavlink": "robots", "ros2": "robots",
}  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
