"""The one way a command fails on bad input: :class:`CommandError`, printed as one line."""

from __future__ import annotations

#: The exit status of a command refused for bad input (argparse's own for bad flags).
USAGE_EXIT_CODE = 2


class CommandError(Exception):
    """A user's mistake (a bad argument, a missing or foreign file): ``activeface`` prints
    ``activeface: error: <message>`` on stderr and exits with :data:`USAGE_EXIT_CODE`."""
