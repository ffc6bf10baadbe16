"""How commands print: a report as one JSON object or one line per key on stdout; progress on
stderr, so that stdout stays the report alone (``--json`` output can be piped to a parser)."""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rich.console import Console


def print_report(report: Mapping[str, object], *, as_json: bool) -> None:
    if as_json:
        print(json.dumps(report))
        return
    from rich.console import Console

    console = Console()
    for key, value in report.items():
        console.print(f"[bold]{key}[/bold]: {value}")


def progress_console() -> Console:
    """The console progress bars draw on (stderr)."""
    from rich.console import Console

    return Console(stderr=True)
