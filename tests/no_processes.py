"""``make test-fast``'s promise, enforced: with ``--no-processes`` a test that starts a process
(a server, PostgreSQL, the simulator, any subprocess or multiprocessing child) or listens on a
socket fails at once, naming the rule, instead of slowing the quick suite down.

The conftest marks tests by the fixtures they reach (:data:`PROCESS_FIXTURES`,
:data:`SLOW_FIXTURES`); this guard catches the ones that start something themselves.
"""

from __future__ import annotations

import _posixsubprocess
import os
import socket
import subprocess
from typing import Any

#: Fixtures that start a process, directly or through another fixture: a test reaching one is
#: ``integration``.
PROCESS_FIXTURES = frozenset({"server", "postgres_cluster", "dev_certs", "rig"})
#: Fixtures that take seconds to minutes in-process (generated people): a test reaching one is
#: ``slow``.
SLOW_FIXTURES = frozenset({"people"})

RULE = (
    "make test-fast runs no processes and no servers: mark this test integration "
    "(pytest.mark.integration) or give it a fixture of tests/no_processes.py's lists"
)


class ProcessRefused(RuntimeError):
    """A test of the quick suite tried to start a process or a server."""


def _refuse(*_args: Any, **_kwargs: Any) -> Any:
    raise ProcessRefused(RULE)


def _refuse_listen(self: socket.socket, *_args: Any) -> None:
    raise ProcessRefused(RULE)


def refuse_processes() -> None:
    """Every way Python starts a child (subprocess, multiprocessing's spawn and fork, os.fork,
    os.posix_spawn) and every listening socket raise :class:`ProcessRefused` from now on."""
    _posixsubprocess.fork_exec = _refuse  # multiprocessing's spawn; subprocess before 3.11
    if hasattr(subprocess, "_fork_exec"):  # subprocess.Popen keeps its own name for it
        subprocess._fork_exec = _refuse
    os.fork = _refuse
    os.posix_spawn = _refuse
    os.posix_spawnp = _refuse
    socket.socket.listen = _refuse_listen  # type: ignore[method-assign]
