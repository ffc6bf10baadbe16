"""Seeded people: deterministic files, export geometry, and a small check with the recognizer."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from activeface.decision import SIMULATED_CUTOFF_DISTANCE
from activeface.people import people_dirs
from activeface.sim.humans import build_people
from activeface.sim.humans_check import check_people

pytestmark = pytest.mark.slow

SEED = 7  # the seed of the ``people`` fixture (conftest.py)


def _obj_vertices(path: Path) -> np.ndarray:
    rows = [line.split()[1:4] for line in path.read_text().splitlines() if line.startswith("v ")]
    return np.array(rows, dtype=np.float64)


def _digests(root: Path) -> dict[str, str]:
    return {
        str(path.relative_to(root)): hashlib.sha256(path.read_bytes()).hexdigest()
        for path in sorted(root.rglob("*"))
        if path.is_file()
    }


def test_same_seed_gives_the_same_files(people: list[Path], tmp_path: Path) -> None:
    again = build_people(seed=SEED, count=3, out_root=tmp_path)
    built = _digests(again[0].parent)
    # The fixture's folders may also hold what later commands add (a stack's gallery.png).
    first = _digests(people[0].parent)
    assert len(built) >= 9 and {name: first.get(name) for name in built} == built


def test_other_seeds_give_other_people(people: list[Path], tmp_path: Path) -> None:
    other = build_people(seed=SEED + 1, count=1, out_root=tmp_path)
    card_a = json.loads((people[0] / "identity.json").read_text())
    card_b = json.loads((other[0] / "identity.json").read_text())
    assert card_a["seed"] != card_b["seed"]
    assert (people[0] / "texture.png").read_bytes() != (other[0] / "texture.png").read_bytes()


def test_export_is_metres_z_up_feet_on_floor_facing_plus_x(people: list[Path]) -> None:
    for person in people:
        card = json.loads((person / "identity.json").read_text())
        vertices = _obj_vertices(person / "person.obj")
        height_m = float(card["height_m"])
        assert 1.4 < height_m < 2.1
        assert abs(vertices[:, 2].min()) < 0.01  # feet on z = 0
        assert vertices[:, 2].max() == pytest.approx(height_m, abs=0.02)
        eye_x, eye_y, eye_z = card["eye_center_m"]
        assert eye_z == pytest.approx(card["eye_height_m"])
        assert 0.85 * height_m < eye_z < 0.97 * height_m
        head = vertices[np.abs(vertices[:, 2] - eye_z) < 0.05]
        # The face (nose, eyes) is the +x side of the head; the back of the head is -x.
        assert head[:, 0].max() > eye_x > head[:, 0].min() + 0.1
        assert abs(eye_y) < 0.02  # the person stands on the x axis, symmetric


def test_recognizer_sees_faces_in_front_and_none_from_behind(people: list[Path]) -> None:
    report = check_people(
        people_dirs(people[0].parent), SIMULATED_CUTOFF_DISTANCE, queries_per_person=3, seed=1
    )
    assert report.count == 3
    assert report.detect_rate_frontal == 1.0
    assert report.detect_rate_back == 0.0
    assert report.top1 >= 2 / 3
    assert report.genuine_distance_p50 < report.impostor_distance_p50
