"""How commands print: a report as one JSON object or one line per key on stdout; progress on
stderr, so that stdout stays the report alone (``--json`` output can be piped to a parser).

Progress bars are rich's (:class:`Progress`, :func:`track`). rich draws them only on a terminal;
when stderr goes to a file (``nohup ... 2> log``, a service's journal) each bar is also written
there as a plain line every :data:`LOG_EVERY_S` seconds (and once more at the end of a bar that
wrote one), so that a cache build that runs for hours says how far it is, and a short command's
output (or its one-line error) stays as it was.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Iterable, Iterator, Mapping
from typing import TYPE_CHECKING, Any, TypeVar

import rich.progress

if TYPE_CHECKING:
    from rich.console import Console

#: Seconds between the plain progress lines written when stderr is not a terminal.
LOG_EVERY_S = 60.0

Item = TypeVar("Item")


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


class Progress(rich.progress.Progress):
    """rich's progress bars, also in a log file (module docstring)."""

    def __init__(self, *columns: Any, log_every_s: float = LOG_EVERY_S, **options: Any) -> None:
        super().__init__(*columns, **options)
        self._log_every_s = log_every_s
        self._logging = threading.Event()
        self._logger: threading.Thread | None = None
        self._wrote_lines = False

    def start(self) -> None:
        super().start()
        if not self.console.is_terminal and self._logger is None:
            self._logging.clear()
            self._logger = threading.Thread(target=self._log_lines, daemon=True)
            self._logger.start()

    def stop(self) -> None:
        if self._logger is not None:
            self._logging.set()
            self._logger.join()
            self._logger = None
            if self._wrote_lines:
                self._write_lines()
        super().stop()

    def _log_lines(self) -> None:
        while not self._logging.wait(self._log_every_s):
            self._write_lines()
            self._wrote_lines = True

    def _write_lines(self) -> None:
        for task in self.tasks:
            done = f"{task.completed:,.0f}" + (f"/{task.total:,.0f}" if task.total else "")
            share = f" ({task.percentage:.0f} %)" if task.total else ""
            remaining = task.time_remaining
            eta = f", ~{remaining / 60:.0f} min left" if remaining is not None else ""
            elapsed = task.elapsed or 0.0
            line = f"{task.description}: {done}{share} after {elapsed / 60:.1f} min{eta}\n"
            self.console.file.write(line)
        self.console.file.flush()


def track(
    sequence: Iterable[Item],
    description: str = "working",
    total: float | None = None,
    console: Console | None = None,
    transient: bool = False,
) -> Iterator[Item]:
    """:func:`rich.progress.track` on :class:`Progress` (also in a log file)."""
    with Progress(console=console or progress_console(), transient=transient) as progress:
        yield from progress.track(sequence, total=total, description=description)
