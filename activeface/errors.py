"""One way for a command to fail on expected trouble: an :class:`ActivefaceError`, in one line.

Every console command turns expected failures (bad options, missing or foreign files, a service
that cannot be reached or refuses, corrupt caches) into an :class:`ActivefaceError` (or one of
its subclasses, each module's own); ``activeface`` prints it as ``activeface: error: <message>``
on stderr and exits with :data:`USAGE_EXIT_CODE`. Anything else is a bug: a traceback and exit
status 1.
"""

from __future__ import annotations

#: The exit status of a command refused for expected trouble (argparse's own for bad flags).
USAGE_EXIT_CODE = 2


class ActivefaceError(Exception):
    """The base of every expected failure a command reports in one line (module docstring)."""


class CommandError(ActivefaceError):
    """A user's mistake found by a command itself (a bad argument, a missing or foreign file)."""
