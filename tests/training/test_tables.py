"""The evaluation harness on real renders and the real recognizer, both transports."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from activeface.training.options import EvalOptions
from activeface.training.rows import METHODS
from activeface.training.table_report import write_json, write_markdown, write_plot
from activeface.training.tables import evaluate_table

pytestmark = pytest.mark.integration

SHIPPED = Path(__file__).resolve().parents[2] / "models" / "policy-setup1.onnx"
CELL_KEYS = {"distance_m", "angle_deg", "confidence", "success_rate", "steps"}
EPISODE_KEYS = CELL_KEYS | {"recognizer_calls"}


def _options(people: list[Path], **changes: object) -> EvalOptions:
    base: dict[str, object] = {
        "table": "table1", "policy": SHIPPED, "people_dir": people[0].parent, "humans": 2,
        "gallery": 3, "max_steps": 20, "distances_m": (1.0, 15.0), "workers": 2,
    }  # fmt: skip
    return EvalOptions(**{**base, **changes})  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def oracle_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("oracle")


@pytest.fixture(scope="module")
def local_report(people: list[Path], oracle_cache: Path) -> dict[str, object]:
    return evaluate_table(_options(people, max_steps=40, oracle_cache=oracle_cache))


def test_every_method_has_its_cells_and_the_baselines_behave_as_the_paper_says(
    local_report: dict[str, dict],  # type: ignore[type-arg]
) -> None:
    assert set(METHODS) | {"rule_based"} <= set(local_report)
    assert local_report["rule_based"] == local_report["rule_search"]
    for method in METHODS:
        cells = local_report[method]["cells"]
        assert [c["distance_m"] for c in cells] == [1.0, 15.0]
        keys = CELL_KEYS if method == "oracle" else EPISODE_KEYS
        assert all(set(c) >= keys for c in cells), method
        assert 0.0 <= local_report[method]["mean_confidence"] <= 1.0
    static = {c["distance_m"]: c for c in local_report["static"]["cells"]}
    assert static[1.0]["confidence"] > 0.3 and static[1.0]["success_rate"] == 1.0
    assert static[15.0]["confidence"] == 0.0  # a face too small to find from where it starts
    proposed = {c["distance_m"]: c for c in local_report["proposed"]["cells"]}
    assert proposed[1.0]["success_rate"] == 1.0
    # A stay repeated at one pose ends the episode: static stops after two calls.
    assert local_report["static"]["recognizer_calls_per_episode"] == 2.0
    # The paper's rule sees no face from 15 m on the policy frame and hovers: it never asks.
    paper_rule = {c["distance_m"]: c for c in local_report["rule_paper"]["cells"]}
    assert paper_rule[15.0]["recognizer_calls"] == 0 and paper_rule[15.0]["confidence"] == 0
    assert paper_rule[1.0]["success_rate"] == 1.0
    assert {c["distance_m"]: c for c in local_report["rule_search"]["cells"]}[1.0][
        "success_rate"
    ] == 1.0
    # No row beats the best reachable confidence of its scenes (window vs full frame: 0.02),
    # and the report names every cell where one passes it.
    oracle = {c["distance_m"]: c["confidence"] for c in local_report["oracle"]["cells"]}
    above = {(a["method"], a["distance_m"]) for a in local_report["meta"]["above_oracle"]}
    for method in ("static", "rule_paper", "rule_search", "proposed"):
        for cell in local_report[method]["cells"]:
            assert cell["confidence"] <= oracle[cell["distance_m"]] + 0.02, method
            passes = cell["confidence"] > oracle[cell["distance_m"]]
            assert passes == ((method, cell["distance_m"]) in above), (method, cell)
    assert oracle[1.0] > 0.3


def test_the_oracle_cache_is_reused_by_scene_digest(
    people: list[Path], oracle_cache: Path,
    local_report: dict[str, dict],  # type: ignore[type-arg]
) -> None:  # fmt: skip
    built = {p: p.stat().st_mtime_ns for p in oracle_cache.rglob("*") if p.is_file()}
    again = evaluate_table(
        _options(people, max_steps=40, oracle_cache=oracle_cache, methods=("oracle",))
    )
    assert again["oracle"]["cells"] == local_report["oracle"]["cells"]
    assert again["oracle"]["cache_sha256"] == local_report["oracle"]["cache_sha256"]
    assert len(list(oracle_cache.iterdir())) == 1
    assert {p: p.stat().st_mtime_ns for p in oracle_cache.rglob("*") if p.is_file()} == built


def test_outputs_are_written(local_report: dict[str, Any], tmp_path: Path) -> None:
    write_json(local_report, tmp_path / "t.json")
    write_markdown(local_report, tmp_path / "t.md")
    write_plot(local_report, tmp_path / "t.png")
    written = (tmp_path / "t.json").read_text()
    assert json.loads(written)["meta"]["table"] == "table1"
    # The run had its people and oracle cache in temporary folders: the report names neither.
    assert '"/' not in written  # no absolute path anywhere
    assert json.loads(written)["meta"]["policy"] == SHIPPED.name
    markdown = (tmp_path / "t.md").read_text()
    assert "| 15 m |" in markdown and "paper rule_paper" in markdown
    # The paper's published 15 m cells: static 0, rule-based 0, proposed 0.68.
    row = next(line for line in markdown.splitlines() if line.startswith("| 15 m |"))
    assert row.rstrip(" |").endswith("0.00 | 0.00 | 0.68")
    assert (tmp_path / "t.png").read_bytes()[:4] == b"\x89PNG"
    # Every row's mean with its interval; the learned row paired with every other.
    assert "| 95 % interval |" in markdown and "| static |" in markdown
    rows = ("static", "rule_paper", "rule_search", "proposed", "oracle")
    for method in rows:
        low, high = local_report[method]["mean_ci95"]
        assert low <= local_report[method]["mean_confidence"] <= high, method
    pairs = local_report["proposed"]["paired"]
    assert set(pairs) == set(rows) - {"proposed"}
    for comparison in pairs.values():
        assert (
            comparison["wins"] + comparison["ties"] + comparison["losses"] == comparison["episodes"]
        )


def test_a_rerun_with_the_same_seed_gives_the_same_numbers(
    people: list[Path],
    local_report: dict[str, dict],  # type: ignore[type-arg]
    tmp_path: Path,
) -> None:
    partial = tmp_path / "partial.json"
    again = evaluate_table(_options(people, methods=("static",), workers=1), partial=partial)
    kept = json.loads(partial.read_text())  # what an interrupted run would have left
    assert kept["partial"] is True and kept["jobs"] == 4
    assert len(kept["episodes"]["static"]) == 4
    assert [c["confidence"] for c in again["static"]["cells"]] == [
        c["confidence"] for c in local_report["static"]["cells"]
    ]


def test_the_deployed_path_over_zenoh_matches_the_local_env(
    people: list[Path],
    local_report: dict[str, dict],  # type: ignore[type-arg]
) -> None:
    report = evaluate_table(
        _options(people, transport="zenoh", methods=("static", "proposed"), distances_m=(1.0,))
    )
    for method in ("static", "proposed"):
        (cell,) = report[method]["cells"]
        local = local_report[method]["cells"][0]
        # Same renders, same pipeline (in-process vs the server behind HTTP): same confidence.
        assert cell["confidence"] == pytest.approx(local["confidence"], abs=1e-4), method
        assert cell["recognizer_calls"] >= 1


def test_bad_options_fail_in_one_line_before_anything_starts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from activeface.cli import main

    garbage = tmp_path / "policy.onnx"
    garbage.write_bytes(b"not a model")
    garbage.with_suffix(".json").write_text('{"input": {"shape": [120, 160, 3]}, "setup": 1}')
    for args, expected in (
        (["--policy", str(SHIPPED)], "setup-1 policy"),  # a setup-1 policy for table 2
        (["--policy", str(tmp_path / "missing.onnx")], "no policy"),
        (["--policy", str(garbage)], "not an exported policy"),
        (["--distances-m", "-3"], "positive"),
        (["--distances-m"], "expected at least one argument"),  # an empty grid
        (["--angles-deg", "--quick"], "expected at least one argument"),
        (["--methods", "oracle-of-delphi"], "invalid choice"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            raise SystemExit(main(["eval", "table2", "--people-dir", str(tmp_path), *args]))
        err = capsys.readouterr().err.strip()
        assert exit_info.value.code == 2, args
        assert expected in err and "\n" not in err and "Traceback" not in err, err


def test_the_papers_rule_fails_from_behind_in_setup_2(people: list[Path]) -> None:
    """In front, within its detector's range (HOG on the 400x300 frame finds faces to ~1.5 m,
    docs/results.md), it finds the face and recognises; from behind it sees no face and hovers
    without asking (the paper's rule never searches), on both people."""
    report = evaluate_table(
        _options(
            people, table="table2", policy=None, methods=("rule_paper",), distances_m=(1.0,),
            angles_deg=(0.0, 180.0), max_steps=40,
        )
    )  # fmt: skip
    cells = {c["angle_deg"]: c for c in report["rule_paper"]["cells"]}
    assert cells[0.0]["success_rate"] == 1.0 and cells[0.0]["confidence"] > 0.3
    assert cells[180.0]["confidence"] == 0.0 and cells[180.0]["recognizer_calls"] == 0
