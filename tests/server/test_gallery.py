"""The SQLite gallery: matching, model separation, atomic writes, persistence."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest

from activeface.server.errors import DuplicateName, IdentityNotFound, InvalidName
from activeface.server.gallery import Gallery

MODEL = "model-a"


def _unit(seed: int) -> np.ndarray:
    vector = np.random.default_rng(seed).normal(size=128).astype(np.float32)
    return vector / np.linalg.norm(vector)


@pytest.fixture
def gallery(tmp_path: Path) -> Gallery:
    return Gallery(tmp_path / "gallery.sqlite3")


def test_match_returns_nearest_identity_and_runner_up(gallery: Gallery) -> None:
    alice, bob = _unit(1), _unit(2)
    gallery.enroll("alice", MODEL, alice[None, :])
    gallery.enroll("bob", MODEL, bob[None, :])
    match = gallery.match(alice + 0.01, MODEL)
    assert match is not None
    assert match.name == "alice"
    assert match.distance == pytest.approx(float(np.linalg.norm(np.full(128, 0.01))), rel=1e-4)
    assert match.runner_up_name == "bob"
    assert match.runner_up_distance == pytest.approx(float(np.linalg.norm(alice + 0.01 - bob)))


def test_identity_distance_is_its_closest_embedding(gallery: Gallery) -> None:
    near, far = _unit(3), _unit(4)
    gallery.enroll("carol", MODEL, np.stack([far, near]))
    match = gallery.match(near, MODEL)
    assert match is not None and match.distance == pytest.approx(0.0, abs=1e-6)
    assert match.runner_up_name is None


def test_matching_never_crosses_models(gallery: Gallery) -> None:
    gallery.enroll("dave", "model-b", _unit(5)[None, :])
    assert gallery.match(_unit(5), MODEL) is None
    assert gallery.match(_unit(5), "model-b") is not None


def test_empty_gallery_matches_nothing(gallery: Gallery) -> None:
    assert gallery.match(_unit(6), MODEL) is None


def test_gallery_survives_reopening(tmp_path: Path) -> None:
    path = tmp_path / "g.sqlite3"
    first = Gallery(path)
    record = first.enroll("erin", MODEL, np.stack([_unit(7), _unit(8)]))
    first.close()
    reopened = Gallery(path)
    assert [(r.id, r.name, r.num_images) for r in reopened.list()] == [(record.id, "erin", 2)]
    match = reopened.match(_unit(8), MODEL)
    assert match is not None and match.identity_id == record.id


def test_add_images_and_delete_keep_the_matrix_in_step(gallery: Gallery) -> None:
    frank = gallery.enroll("frank", MODEL, _unit(9)[None, :])
    gallery.add_images(frank.id, MODEL, _unit(10)[None, :])
    assert gallery.get(frank.id).num_images == 2
    match = gallery.match(_unit(10), MODEL)
    assert match is not None and match.distance == pytest.approx(0.0, abs=1e-6)
    gallery.delete(frank.id)
    assert gallery.match(_unit(10), MODEL) is None
    assert gallery.embedding_count() == 0
    with pytest.raises(IdentityNotFound):
        gallery.get(frank.id)


def test_unknown_ids_raise_not_found(gallery: Gallery) -> None:
    with pytest.raises(IdentityNotFound):
        gallery.delete("nope")
    with pytest.raises(IdentityNotFound):
        gallery.add_images("nope", MODEL, _unit(1)[None, :])


def test_duplicate_names_are_refused_and_nothing_is_stored(gallery: Gallery) -> None:
    gallery.enroll("grace", MODEL, _unit(11)[None, :])
    with pytest.raises(DuplicateName):
        gallery.enroll("grace", MODEL, _unit(12)[None, :])
    assert gallery.embedding_count() == 1
    assert gallery.count() == 1


@pytest.mark.parametrize("name", ["", "   ", "a" * 101, "tab\there", "nul\x00"])
def test_invalid_names_are_refused(gallery: Gallery, name: str) -> None:
    with pytest.raises(InvalidName):
        gallery.enroll(name, MODEL, _unit(13)[None, :])


def test_a_failed_enrollment_stores_nothing(gallery: Gallery, tmp_path: Path) -> None:
    bad = np.stack([_unit(14), np.full(128, np.nan, dtype=np.float32)])
    with pytest.raises(ValueError):
        gallery.enroll("heidi", MODEL, bad)
    assert gallery.count() == 0
    rows = sqlite3.connect(tmp_path / "gallery.sqlite3").execute("SELECT COUNT(*) FROM identities")
    assert rows.fetchone() == (0,)


def test_database_uses_wal_and_passes_integrity_check(gallery: Gallery, tmp_path: Path) -> None:
    gallery.enroll("ivan", MODEL, _unit(15)[None, :])
    db = sqlite3.connect(tmp_path / "gallery.sqlite3")
    assert db.execute("PRAGMA journal_mode").fetchone() == ("wal",)
    assert db.execute("PRAGMA integrity_check").fetchone() == ("ok",)
