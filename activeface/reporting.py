"""How benchmark commands print their report: one JSON object, or one line per key."""

from __future__ import annotations

import json
from collections.abc import Mapping


def print_report(report: Mapping[str, object], *, as_json: bool) -> None:
    if as_json:
        print(json.dumps(report))
        return
    from rich.console import Console

    console = Console()
    for key, value in report.items():
        console.print(f"[bold]{key}[/bold]: {value}")
