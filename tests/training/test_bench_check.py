"""``activeface bench check``'s comparison: a figure more than the tolerance worse fails, in
either direction of "worse"; better figures pass; the accepted file is validated before any
benchmark runs. The benchmarks themselves are replaced by a fake runner here (their reports
are checked by their own tests); ``make bench-check`` runs the real ones."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest

from activeface.cli import main
from activeface.errors import CommandError
from activeface.training.bench_check import FIGURES, check, compare

ACCEPTED = {
    "server.p50_ms": 100.0, "server.rps": 10.0, "pipeline.frame_to_cmd_ms.p50": 3.0,
    "pipeline.policy_fps": 400.0, "recognizer.detect_ms.onnx": 140.0,
    "recognizer.embed_ms.onnx": 8.0,
}  # fmt: skip


class FakeBenches:
    """Reports shaped as the real benchmarks' JSON, every figure scaled by ``factors``."""

    def __init__(self, **factors: float) -> None:
        self.factors = factors
        self.ran: list[str] = []

    def __call__(self, bench: str) -> Mapping[str, Any]:
        self.ran.append(bench)
        report: dict[str, Any] = {"machine": "fake"}
        for figure in FIGURES:
            if figure.bench != bench:
                continue
            value = ACCEPTED[figure.name] * self.factors.get(figure.name.replace(".", "_"), 1.0)
            node = report
            for key in figure.path[:-1]:
                node = node.setdefault(key, {})
            node[figure.path[-1]] = value
        return report


def _accepted(tmp_path: Path) -> Path:
    path = tmp_path / "accepted.json"
    path.write_text(json.dumps({"machine": "m", "date": "2026-12-22", "figures": ACCEPTED}))
    return path


def test_the_same_figures_pass_and_each_benchmark_runs_once(tmp_path: Path) -> None:
    fake = FakeBenches()
    report = check(_accepted(tmp_path), 0.25, update=False, run_bench=fake)
    assert fake.ran == ["server", "pipeline", "recognizer"]
    assert report["regressed"] == [] and len(report["figures"]) == len(FIGURES)
    assert all(row["worse_by"] == 0 for row in report["figures"])


@pytest.mark.parametrize(
    ("figure", "factor", "regressed"),
    [
        ("server_p50_ms", 1.26, True),  # a time 26 % longer
        ("server_p50_ms", 1.24, False),
        ("server_rps", 0.74, True),  # a rate 26 % lower
        ("server_rps", 0.76, False),
        ("pipeline_policy_fps", 2.0, False),  # better is never a failure
        ("recognizer_embed_ms_onnx", 0.5, False),
        ("pipeline_frame_to_cmd_ms_p50", 1.5, True),
    ],
)
def test_a_figure_fails_only_when_worse_by_more_than_the_tolerance(
    tmp_path: Path, figure: str, factor: float, regressed: bool
) -> None:
    report = check(
        _accepted(tmp_path), 0.25, update=False, run_bench=FakeBenches(**{figure: factor})
    )
    name = next(f.name for f in FIGURES if f.name.replace(".", "_") == figure)
    assert report["regressed"] == ([name] if regressed else [])


def test_update_records_the_measured_figures(tmp_path: Path) -> None:
    path = tmp_path / "new.json"
    report = check(path, 0.25, update=True, run_bench=FakeBenches(server_rps=2.0))
    assert "figures" not in report  # nothing to compare with the first time
    written = json.loads(path.read_text())
    assert written["figures"]["server.rps"] == 20.0 and written["machine"]
    # The next check compares with what was written.
    again = check(path, 0.25, update=False, run_bench=FakeBenches())
    assert again["regressed"] == ["server.rps"]


def test_an_accepted_figure_missing_or_not_a_measurement_is_refused() -> None:
    with pytest.raises(CommandError, match=r"no accepted value for server\.rps"):
        compare({k: v for k, v in ACCEPTED.items() if k != "server.rps"}, ACCEPTED, 0.25)
    with pytest.raises(CommandError, match="not a measurement"):
        compare({**ACCEPTED, "server.rps": 0.0}, ACCEPTED, 0.25)


@pytest.mark.parametrize("content", [None, "not json", '{"figures": {"server.rps": "fast"}}', "[]"])
def test_a_bad_accepted_file_is_one_line_and_exit_2_before_any_benchmark(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], content: str | None
) -> None:
    path = tmp_path / "accepted.json"
    if content is not None:
        path.write_text(content)
    assert main(["bench", "check", "--accepted", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("activeface: error: ") and err.count("\n") == 1, err
    assert str(path) in err


@pytest.mark.parametrize("tolerance", ["0", "-0.1", "11"])
def test_a_tolerance_out_of_range_is_refused(
    tolerance: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["bench", "check", "--tolerance", tolerance]) == 2
    assert "tolerance" in capsys.readouterr().err
