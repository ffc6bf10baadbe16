"""``activeface bench check``: the service's and the edge's speed against the accepted figures.

A latency guard, not a timed test: ``make bench-check`` runs ``bench server``, ``bench pipeline``
and ``bench recognizer`` (each ``--json``, each in a process of its own, one after another) and
compares the figures of :data:`FIGURES` with the last accepted ones, committed in
``docs/benchmarks.accepted.json`` beside docs/benchmarks.md. A figure more than ``tolerance``
(25 %) worse fails the check (exit status :data:`REGRESSED_EXIT_CODE`); better figures pass and
are shown, so an accepted improvement can be recorded with ``--update``.

The figures mean something only on an idle machine of the kind that measured the accepted ones:
the report names both machines and the load average before the run, and says when either
differs.
"""

from __future__ import annotations

import json
import os
import subprocess
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from datetime import date
from pathlib import Path
from typing import Any

from activeface.errors import CommandError
from activeface.machine import describe_machine
from activeface.process import python_argv

#: The exit status when a figure is worse than accepted by more than the tolerance.
REGRESSED_EXIT_CODE = 3
#: The benchmarks, in the order they run.
BENCHES = ("server", "pipeline", "recognizer")
#: The longest one benchmark may take (seconds); each takes one to three minutes here.
BENCH_TIMEOUT_S = 1800.0
#: A one-minute load average above this says the CPU was not idle before the run.
IDLE_LOAD = 0.5


@dataclass(frozen=True)
class Figure:
    """One number of a benchmark's JSON report, at ``path``; ``lower_is_better`` for times."""

    bench: str
    path: tuple[str, ...]
    lower_is_better: bool

    @property
    def name(self) -> str:
        return ".".join((self.bench, *self.path))

    def read(self, report: Mapping[str, Any]) -> float:
        value: Any = report
        for key in self.path:
            if not isinstance(value, Mapping) or key not in value:
                raise CommandError(f"bench {self.bench}'s report has no {'.'.join(self.path)}")
            value = value[key]
        return float(value)


#: What the check guards: the identify latency and throughput of the service (640x480, one
#: face), the edge's frame -> command latency and policy rate, the recognizer's model stages.
FIGURES = (
    Figure("server", ("p50_ms",), lower_is_better=True),
    Figure("server", ("rps",), lower_is_better=False),
    Figure("pipeline", ("frame_to_cmd_ms", "p50"), lower_is_better=True),
    Figure("pipeline", ("policy_fps",), lower_is_better=False),
    Figure("recognizer", ("detect_ms", "onnx"), lower_is_better=True),
    Figure("recognizer", ("embed_ms", "onnx"), lower_is_better=True),
)


@dataclass(frozen=True)
class Verdict:
    """A figure measured against its accepted value; ``worse_by``: the fraction it got worse
    (negative when better)."""

    figure: Figure
    accepted: float
    measured: float
    worse_by: float
    regressed: bool


def compare(
    accepted: Mapping[str, float], measured: Mapping[str, float], tolerance: float
) -> list[Verdict]:
    """Every figure of :data:`FIGURES` measured against its accepted value."""
    verdicts = []
    for figure in FIGURES:
        if figure.name not in accepted:
            raise CommandError(f"no accepted value for {figure.name}: run with --update once")
        before, now = accepted[figure.name], measured[figure.name]
        if before <= 0:
            raise CommandError(f"the accepted {figure.name} is {before}: not a measurement")
        worse_by = (now - before) / before if figure.lower_is_better else (before - now) / before
        verdicts.append(Verdict(figure, before, now, round(worse_by, 4), worse_by > tolerance))
    return verdicts


def read_accepted(path: Path) -> dict[str, Any]:
    """The accepted figures' file: ``figures`` (name -> value), ``machine`` and ``date``."""
    if not path.exists():
        raise CommandError(
            f"no accepted figures at {path}: record them once with "
            "`activeface bench check --update` on an idle machine"
        )
    try:
        record = json.loads(path.read_bytes()[: 1 << 20])
    except (OSError, ValueError) as error:
        raise CommandError(f"cannot read the accepted figures {path}: {error}") from None
    figures = record.get("figures") if isinstance(record, dict) else None
    if not isinstance(figures, dict) or not all(
        isinstance(v, int | float) for v in figures.values()
    ):
        raise CommandError(f"{path} holds no figures (a name -> number object under 'figures')")
    return dict(record)


def run_bench_json(name: str) -> dict[str, Any]:
    """``activeface bench <name> --json`` in a process of its own; its report."""
    try:
        done = subprocess.run(
            python_argv("-m", "activeface", "bench", name, "--json"),
            capture_output=True,
            text=True,
            timeout=BENCH_TIMEOUT_S,
        )
    except subprocess.TimeoutExpired:
        raise CommandError(f"bench {name} took longer than {BENCH_TIMEOUT_S:g} s") from None
    if done.returncode != 0:
        raise CommandError(f"bench {name} failed ({done.returncode}): {done.stderr[-500:]}")
    report: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    return report


def measure(run_bench: Callable[[str], Mapping[str, Any]] = run_bench_json) -> dict[str, float]:
    """Every figure, each benchmark run once."""
    reports = {name: run_bench(name) for name in BENCHES}
    return {figure.name: figure.read(reports[figure.bench]) for figure in FIGURES}


def check(
    accepted_path: Path,
    tolerance: float,
    update: bool,
    run_bench: Callable[[str], Mapping[str, Any]] = run_bench_json,
) -> dict[str, Any]:
    """Measure, compare with ``accepted_path`` (unless it is to be written first) and, with
    ``update``, record the measured figures as the accepted ones. Returns the report."""
    accepted = None if update and not accepted_path.exists() else read_accepted(accepted_path)
    load_before = os.getloadavg()[0]
    measured = measure(run_bench)
    machine = describe_machine()
    report: dict[str, Any] = {
        "machine": machine,
        "load_before": round(load_before, 2),
        "idle": load_before <= IDLE_LOAD,
        "tolerance": tolerance,
        "measured": measured,
        "updated": update,
    }
    if accepted is not None:
        verdicts = compare(accepted["figures"], measured, tolerance)
        report["accepted"] = {key: accepted.get(key) for key in ("machine", "date")}
        report["same_machine"] = accepted.get("machine") == machine
        report["figures"] = [
            {
                "figure": v.figure.name,
                "accepted": v.accepted,
                "measured": v.measured,
                "worse_by": v.worse_by,
                "regressed": v.regressed,
            }
            for v in verdicts
        ]
        report["regressed"] = [v.figure.name for v in verdicts if v.regressed]
    if update:
        record = {"machine": machine, "date": date.today().isoformat(), "figures": measured}
        accepted_path.write_text(json.dumps(record, indent=1) + "\n")
    return report


def print_check(report: Mapping[str, Any], accepted_path: Path) -> None:
    """The report as a table, with what makes it no check (a busy CPU, another machine)."""
    from rich.console import Console
    from rich.table import Table

    console = Console()
    if not report["idle"]:
        console.print(f"[yellow]the CPU was busy (load {report['load_before']}): not a check")
    if "figures" in report:
        accepted = report["accepted"]
        if not report["same_machine"]:
            console.print(f"[yellow]accepted on another machine: {accepted['machine']}")
        table = Table(title=f"bench check against {accepted_path} ({accepted['date']})")
        for column in ("figure", "accepted", "measured", "worse by", ""):
            table.add_column(column)
        for row in report["figures"]:
            verdict = "[red]REGRESSED" if row["regressed"] else "[green]ok"
            table.add_row(row["figure"], f"{row['accepted']:g}", f"{row['measured']:g}",
                          f"{row['worse_by']:+.0%}", verdict)  # fmt: skip
        console.print(table)
    if report.get("regressed"):
        console.print(
            f"[red]worse than accepted by more than {report['tolerance']:.0%}: "
            f"{', '.join(report['regressed'])}"
        )
    elif "figures" in report:
        console.print(f"every figure within {report['tolerance']:.0%} of the accepted one")
    if report["updated"]:
        console.print(f"the measured figures are now the accepted ones in {accepted_path}")
