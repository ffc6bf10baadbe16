"""The SQLite gallery: matching, model separation, atomic writes, persistence."""

from __future__ import annotations

import sqlite3
import unicodedata
from pathlib import Path

import numpy as np
import pytest

from activeface.server.errors import DuplicateName, IdentityNotFound, InvalidName
from activeface.server.gallery import Gallery, validate_name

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


# -- names: NFC, case folding, scripts -------------------------------------------------------


def _nfd(text: str) -> str:
    return unicodedata.normalize("NFD", text)


def test_names_are_stored_in_nfc(gallery: Gallery) -> None:
    record = gallery.enroll(_nfd("José"), MODEL, _unit(16)[None, :])
    assert record.name == "José" and unicodedata.is_normalized("NFC", record.name)
    assert [r.name for r in gallery.list()] == ["José"]


@pytest.mark.parametrize(
    ("first", "second"),
    [
        ("José", _nfd("José")),
        (_nfd("José"), "José"),
        ("Alice", "alice"),
        ("alice", "ALICE"),
        ("Straße", "STRASSE"),
        ("Zoë", _nfd("ZOË")),
        ("Ελένη", "ΕΛΈΝΗ"),
        ("  bob", "Bob  "),
    ],
)
def test_names_equal_under_nfc_and_case_folding_are_duplicates(
    gallery: Gallery, first: str, second: str
) -> None:
    gallery.enroll(first, MODEL, _unit(17)[None, :])
    with pytest.raises(DuplicateName) as refused:
        gallery.enroll(second, MODEL, _unit(18)[None, :])
    assert refused.value.status_code == 409
    assert gallery.count() == 1 and gallery.embedding_count() == 1


def test_names_that_differ_after_folding_are_distinct(gallery: Gallery) -> None:
    for seed, name in enumerate(["alice", "alice2", "alicé", "Алиса"]):
        gallery.enroll(name, MODEL, _unit(20 + seed)[None, :])
    assert gallery.count() == 4


@pytest.mark.parametrize(
    "name",
    [
        "\u0430lice",  # Cyrillic a, then Latin
        "Alic\u0435",  # Latin, then a Cyrillic e
        "p\u0430ypal",
        "Alic\u03b5",  # Greek epsilon
        "\u0391\u043b\u0438\u0441\u0430",  # Greek Alpha + Cyrillic
        "Li \u674e",  # Latin with CJK
        "\u0430\u043b\u0438\u0441\u0430 \u0645",  # Cyrillic with Arabic
    ],
)
def test_names_mixing_confusable_scripts_are_refused(gallery: Gallery, name: str) -> None:
    with pytest.raises(InvalidName, match="mixes letters of different scripts") as refused:
        gallery.enroll(name, MODEL, _unit(30)[None, :])
    assert refused.value.status_code == 422
    assert gallery.count() == 0


@pytest.mark.parametrize(
    "name",
    [
        "O'Brien-Smith Jr. 3",
        "grace_hopper",
        "Алиса Петрова",
        "Ελένη",
        "李小龍",
        "山田 太郎",
        "すずき はなこ",
        "محمد",
        "José María",
    ],
)
def test_names_of_one_script_are_accepted(name: str) -> None:
    assert validate_name(name) == unicodedata.normalize("NFC", name).strip()


_OLD_SCHEMA = """
CREATE TABLE identities (
    id TEXT PRIMARY KEY,
    name TEXT NOT NULL UNIQUE,
    created_at TEXT NOT NULL
);
CREATE TABLE embeddings (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    identity_id TEXT NOT NULL REFERENCES identities(id) ON DELETE CASCADE,
    model_id TEXT NOT NULL,
    vector BLOB NOT NULL,
    created_at TEXT NOT NULL
);
CREATE INDEX embeddings_by_identity ON embeddings(identity_id);
"""


def test_a_gallery_written_before_name_keys_opens_and_compares_normalized(
    tmp_path: Path,
) -> None:
    """Rows of the old schema (no name_key, names as the client sent them, even two that only
    differ in case) stay as they are and match; new names are compared with them folded."""
    path = tmp_path / "old.sqlite3"
    old = sqlite3.connect(path)
    old.executescript(_OLD_SCHEMA)
    rows = [("id-jose", _nfd("José")), ("id-bob", "Bob"), ("id-bob2", "bob")]
    for seed, (id_, name) in enumerate(rows):
        old.execute(
            "INSERT INTO identities VALUES (?, ?, ?)", (id_, name, f"2026-01-0{seed + 1}T00:00:00")
        )
        old.execute(
            "INSERT INTO embeddings (identity_id, model_id, vector, created_at)"
            " VALUES (?, ?, ?, ?)",
            (id_, MODEL, _unit(40 + seed).tobytes(), "2026-01-01T00:00:00"),
        )
    old.commit()
    old.close()

    gallery = Gallery(path)
    assert [(r.id, r.name) for r in gallery.list()] == rows
    match = gallery.match(_unit(40), MODEL)
    assert match is not None and match.identity_id == "id-jose"
    for duplicate in ("José", "JOSÉ", "BOB"):
        with pytest.raises(DuplicateName):
            gallery.enroll(duplicate, MODEL, _unit(50)[None, :])
    gallery.enroll("Carol", MODEL, _unit(51)[None, :])
    gallery.close()

    # Idempotent: reopened, the keys are there once and still refuse.
    reopened = Gallery(path)
    with pytest.raises(DuplicateName):
        reopened.enroll("carol", MODEL, _unit(52)[None, :])
    assert reopened.count() == 4
    db = sqlite3.connect(path)
    assert db.execute("SELECT COUNT(*) FROM identities WHERE name_key IS NULL").fetchone() == (0,)
    assert db.execute("PRAGMA integrity_check").fetchone() == ("ok",)


def test_rows_written_without_a_key_get_one_when_the_gallery_opens(tmp_path: Path) -> None:
    """An older server writing into a migrated gallery leaves name_key NULL: filled at open."""
    path = tmp_path / "g.sqlite3"
    Gallery(path).close()
    db = sqlite3.connect(path)
    db.execute(
        "INSERT INTO identities (id, name, created_at) VALUES ('x', 'Dana', '2026-01-01T00:00:00')"
    )
    db.commit()
    db.close()
    with pytest.raises(DuplicateName):
        Gallery(path).enroll("DANA", MODEL, _unit(53)[None, :])
