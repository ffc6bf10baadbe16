"""The local stack the demo, the evaluation and the pipeline benchmark share: real processes."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from activeface.client.stack import LocalStack, StackError, StackOptions
from activeface.process import ChildProcess

pytestmark = pytest.mark.integration


def test_people_outside_one_people_root_are_refused_before_anything_starts(
    people: list[Path], tmp_path: Path
) -> None:
    stray = tmp_path / "nobody"
    stray.mkdir()
    with pytest.raises(StackError, match="no people"):
        LocalStack(StackOptions(people=[stray], setup=1))
    with pytest.raises(StackError, match="not a person"):
        LocalStack(StackOptions(people=[people[0], people[1] / "meshes"], setup=1))


@pytest.mark.parametrize("count", [1, 3])
def test_a_stack_enrols_everyone_resets_the_sim_and_flies_an_edge(
    people: list[Path], tmp_path: Path, count: int
) -> None:
    """One person (the pipeline benchmark's default) or several; the last one is flown."""
    # A copy: the stack writes each person's gallery image, and the shared people stay as built.
    root = Path(shutil.copytree(people[0].parent, tmp_path / "people"))
    people = [root / p.name for p in people[:count]]
    last = count - 1
    with LocalStack(StackOptions(people=people, setup=2, log_dir=tmp_path / "logs")) as local:
        with local.client() as client:
            enrolled = sorted(identity.name for identity in client.list_identities())
        assert enrolled == sorted(p.name for p in people)
        state = local.reset(last, distance_m=2.0, arc_deg=60.0, seed=3)
        assert state.person == people[last].name
        assert state.pose.radius_m == pytest.approx(2.0, abs=0.05)
        assert state.pose.arc_deg == pytest.approx(60.0, abs=2.5)
        summary = tmp_path / "summary.jsonl"
        args = local.edge_args(
            controller="static", target=people[last].name, target_confidence=1.0, max_steps=2,
            summary=summary,
        )  # fmt: skip
        with ChildProcess(args, tmp_path / "edge.log", local.child_env) as edge:
            assert edge.wait(timeout_s=120) == 0
        mission = json.loads(summary.read_text().splitlines()[0])
        assert mission["steps"] == 2 and mission["recognizer_calls"] >= 1
