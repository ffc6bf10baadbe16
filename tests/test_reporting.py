"""Progress bars in a log file: rich draws them only on a terminal, so when stderr is a file
each bar is also written as a plain line every few seconds and at its end."""

from __future__ import annotations

import io
import time

from rich.console import Console

from activeface.reporting import Progress, track


def _console(terminal: bool) -> tuple[Console, io.StringIO]:
    out = io.StringIO()
    return Console(file=out, force_terminal=terminal, width=100), out


def test_a_bar_in_a_log_file_writes_plain_lines_while_it_runs_and_at_its_end() -> None:
    console, out = _console(terminal=False)
    with Progress(console=console, log_every_s=0.05) as progress:
        task = progress.add_task("cache", total=8)
        progress.advance(task, 3)
        deadline = time.monotonic() + 5.0
        while "cache: 3/8 (38 %)" not in out.getvalue() and time.monotonic() < deadline:
            time.sleep(0.02)
        assert "cache: 3/8 (38 %) after" in out.getvalue()
        progress.advance(task, 5)
    lines = out.getvalue().splitlines()
    assert any(line.startswith("cache: 8/8 (100 %) after") for line in lines), lines


def test_on_a_terminal_only_rich_draws() -> None:
    console, out = _console(terminal=True)
    with Progress(console=console, log_every_s=0.01) as progress:
        task = progress.add_task("cache", total=2)
        progress.advance(task, 2)
        time.sleep(0.05)
    assert " after " not in out.getvalue()  # no plain line: the bar itself is there
    assert "cache" in out.getvalue()


def test_track_yields_every_item_and_a_short_one_writes_no_line() -> None:
    """A bar shorter than the period says nothing more than rich does: a command's one-line
    error stays one line."""
    console, out = _console(terminal=False)
    assert list(track(range(5), description="poses", console=console)) == list(range(5))
    assert " after " not in out.getvalue()
