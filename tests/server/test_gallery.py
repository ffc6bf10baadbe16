"""The gallery on both stores (SQLite, and PostgreSQL on the test run's server): matching,
model separation, atomic writes, persistence, paging; and what is SQLite's own (its file,
its migrations, its query plans)."""

from __future__ import annotations

import sqlite3
import subprocess
import threading
import unicodedata
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from activeface.process import python_argv
from activeface.server.errors import DuplicateName, IdentityNotFound, InvalidName
from activeface.server.gallery.gallery import Gallery, IndexChoice, open_store
from activeface.server.gallery.sqlite import IDENTITY_COLUMNS, SqliteStore
from activeface.server.gallery.store import InvalidCursor
from activeface.server.names import validate_name

MODEL = "model-a"


def _unit(seed: int) -> np.ndarray:
    vector = np.random.default_rng(seed).normal(size=128).astype(np.float32)
    return vector / np.linalg.norm(vector)


def _sqlite(path: Path, index: IndexChoice = "auto") -> Gallery:
    return Gallery(SqliteStore(path), index=index)


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.integration)])
def gallery_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """A new, empty gallery of each store."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'gallery.sqlite3'}"
    return str(request.getfixturevalue("postgres_url"))


@pytest.fixture
def gallery(gallery_url: str) -> Iterator[Gallery]:
    opened = Gallery(open_store(gallery_url))
    yield opened
    opened.close()


@pytest.fixture
def sqlite_gallery(tmp_path: Path) -> Iterator[Gallery]:
    opened = _sqlite(tmp_path / "gallery.sqlite3")
    yield opened
    opened.close()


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


def test_gallery_survives_reopening(gallery_url: str) -> None:
    first = Gallery(open_store(gallery_url))
    record = first.enroll("erin", MODEL, np.stack([_unit(7), _unit(8)]))
    first.close()
    reopened = Gallery(open_store(gallery_url))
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


# "\x1f" and "\x85" at an end: str.strip() removes them, the check must come first.
@pytest.mark.parametrize(
    "name", ["", "   ", "a" * 101, "tab\there", "nul\x00", "\x1fx0", "Alice\x85", "\tBob"]
)
def test_invalid_names_are_refused(gallery: Gallery, name: str) -> None:
    with pytest.raises(InvalidName):
        gallery.enroll(name, MODEL, _unit(13)[None, :])


def test_a_failed_enrollment_stores_nothing(sqlite_gallery: Gallery, tmp_path: Path) -> None:
    gallery = sqlite_gallery
    bad = np.stack([_unit(14), np.full(128, np.nan, dtype=np.float32)])
    with pytest.raises(ValueError):
        gallery.enroll("heidi", MODEL, bad)
    assert gallery.count() == 0
    rows = sqlite3.connect(tmp_path / "gallery.sqlite3").execute("SELECT COUNT(*) FROM identities")
    assert rows.fetchone() == (0,)


def test_database_uses_wal_and_passes_integrity_check(
    sqlite_gallery: Gallery, tmp_path: Path
) -> None:
    gallery = sqlite_gallery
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

    gallery = _sqlite(path)
    assert [(r.id, r.name) for r in gallery.list()] == rows
    match = gallery.match(_unit(40), MODEL)
    assert match is not None and match.identity_id == "id-jose"
    for duplicate in ("José", "JOSÉ", "BOB"):
        with pytest.raises(DuplicateName):
            gallery.enroll(duplicate, MODEL, _unit(50)[None, :])
    gallery.enroll("Carol", MODEL, _unit(51)[None, :])
    gallery.close()

    # Idempotent: reopened, the keys are there once and still refuse.
    reopened = _sqlite(path)
    with pytest.raises(DuplicateName):
        reopened.enroll("carol", MODEL, _unit(52)[None, :])
    assert reopened.count() == 4
    db = sqlite3.connect(path)
    assert db.execute("SELECT COUNT(*) FROM identities WHERE name_key IS NULL").fetchone() == (0,)
    assert db.execute("PRAGMA integrity_check").fetchone() == ("ok",)


def test_rows_written_without_a_key_get_one_when_the_gallery_opens(tmp_path: Path) -> None:
    """An older server writing into a migrated gallery leaves name_key NULL: filled at open."""
    path = tmp_path / "g.sqlite3"
    _sqlite(path).close()
    db = sqlite3.connect(path)
    db.execute(
        "INSERT INTO identities (id, name, created_at) VALUES ('x', 'Dana', '2026-01-01T00:00:00')"
    )
    db.commit()
    db.close()
    with pytest.raises(DuplicateName):
        _sqlite(path).enroll("DANA", MODEL, _unit(53)[None, :])


# -- the index, the totals, lookups by key, paging -------------------------------------------


def _clustered(count: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``count`` identities' embeddings and a second view of each (the index tests' recipe)."""
    from activeface.server.bench.gallery_data import synthetic_identities
    from tests.server.test_index import clustered_real_set

    synthetic = synthetic_identities(clustered_real_set(), count, seed=seed)
    return synthetic.enrolled, synthetic.queries


def _store_count(path: Path, table: str) -> int:
    db = sqlite3.connect(path)
    try:
        return int(db.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0])
    finally:
        db.close()


def test_counts_are_the_stores_after_enrol_add_delete_and_foreign_writes(tmp_path: Path) -> None:
    path = tmp_path / "g.sqlite3"
    gallery = _sqlite(path)
    first = gallery.enroll("kim", MODEL, np.stack([_unit(60), _unit(61)]))
    gallery.enroll("lee", MODEL, _unit(62)[None, :])
    gallery.add_images(first.id, MODEL, _unit(63)[None, :])
    gallery.delete(first.id)  # cascades to its 3 embeddings
    # A writer that knows nothing of the totals (an older server, sqlite3 by hand).
    db = sqlite3.connect(path)
    db.execute("INSERT INTO identities (id, name, created_at) VALUES ('m', 'Mo', '2026-01-01')")
    db.execute(
        "INSERT INTO embeddings (identity_id, model_id, vector, created_at)"
        " VALUES ('m', ?, ?, '2026-01-01')",
        (MODEL, _unit(64).tobytes()),
    )
    db.commit()
    db.close()
    for _ in range(2):  # and again after reopening
        assert gallery.count() == _store_count(path, "identities") == 2
        assert gallery.embedding_count() == _store_count(path, "embeddings") == 2
        gallery.close()
        gallery = _sqlite(path)


def _plan(path: Path, sql: str, *args: object) -> str:
    db = sqlite3.connect(path)
    try:
        return " | ".join(row[3] for row in db.execute(f"EXPLAIN QUERY PLAN {sql}", args))
    finally:
        db.close()


def test_lookups_page_and_count_use_indexes_not_scans(
    sqlite_gallery: Gallery, tmp_path: Path
) -> None:
    path = tmp_path / "gallery.sqlite3"
    get = _plan(path, f"SELECT {IDENTITY_COLUMNS} FROM identities i WHERE i.id = ?", "x")
    assert "USING INDEX sqlite_autoindex_identities_1 (id=?)" in get
    assert "USING COVERING INDEX embeddings_by_identity (identity_id=?)" in get
    page = _plan(
        path,
        f"SELECT {IDENTITY_COLUMNS} FROM identities i WHERE (i.created_at, i.id) > (?, ?)"
        " ORDER BY i.created_at, i.id LIMIT ?",
        "",
        "",
        10,
    )
    assert "USING INDEX identities_by_created ((created_at,id)>(?,?))" in page
    assert "TEMP B-TREE" not in page  # no sort: the index is the order
    owned = _plan(path, "SELECT model_id, id FROM embeddings WHERE identity_id = ?", "x")
    assert "USING INDEX embeddings_by_identity (identity_id=?)" in owned
    assert "USING INDEX" in _plan(path, "SELECT value FROM totals WHERE name = ?", "identities")
    resolve = _plan(
        path,
        "SELECT e.id, i.id, i.name FROM embeddings e JOIN identities i"
        " ON i.id = e.identity_id WHERE e.id IN (?, ?)",
        1,
        2,
    )
    assert "USING INTEGER PRIMARY KEY (rowid=?)" in resolve
    assert "SCAN" not in get + page + owned + resolve


def test_paging_returns_every_identity_once_while_enrolments_run(gallery: Gallery) -> None:
    """10,000 identities walked in pages of 97 while another thread enrols 200 more."""
    vectors, _ = _clustered(10_200)
    people = [(f"p{i}", vectors[i][None, :]) for i in range(10_000)]
    before = {record.id for record in gallery.enroll_many(people, MODEL)}
    enrolled_during: set[str] = set()
    writing = threading.Thread(
        target=lambda: enrolled_during.update(
            gallery.enroll(f"p{i}", MODEL, vectors[i][None, :]).id for i in range(10_000, 10_200)
        )
    )
    seen: list[str] = []
    cursor: str | None = None
    writing.start()
    while True:
        page, cursor = gallery.list_page(97, cursor)
        seen += [record.id for record in page]
        if cursor is None:
            break
    writing.join(timeout=60)
    assert len(seen) == len(set(seen))  # nothing twice
    assert before <= set(seen) <= before | enrolled_during  # everything there from the start
    again: list[str] = []
    cursor = None
    while True:  # quiet now: the walk sees exactly the store
        page, cursor = gallery.list_page(1000 if again else 3, cursor)
        again += [record.id for record in page]
        if cursor is None:
            break
    assert sorted(again) == sorted(before | enrolled_during) and len(again) == gallery.count()


def test_list_page_refuses_bad_limits_and_cursors(gallery: Gallery) -> None:
    gallery.enroll("nia", MODEL, _unit(70)[None, :])
    assert gallery.list_page(1) == (gallery.list(), None)
    for limit in (0, 1001):
        with pytest.raises(ValueError):
            gallery.list_page(limit)
    for cursor in ("%%%", "bm90IGEgY3Vyc29y"):  # not base64; base64 without the separator
        with pytest.raises(InvalidCursor) as refused:
            gallery.list_page(10, cursor)
        assert refused.value.status_code == 400


@pytest.mark.parametrize("index", ["exact", "hnsw", "auto"])
def test_deleted_identities_are_never_matched_and_a_rebuild_equals_the_updates(
    gallery_url: str, index: IndexChoice
) -> None:
    """Enrol, add images, delete; the incrementally updated index answers every query as one
    rebuilt from the store does, and as a gallery reopened on the store does."""
    gallery = Gallery(open_store(gallery_url), index=index, exact_max_embeddings=150)
    vectors, queries = _clustered(300, seed=1)
    records = gallery.enroll_many([(f"q{i}", vectors[i][None, :]) for i in range(200)], MODEL)
    for i in range(200, 300):
        records.append(gallery.enroll(f"q{i}", MODEL, vectors[i][None, :]))
    gallery.add_images(records[0].id, MODEL, queries[0][None, :])
    deleted = {records[i].id for i in range(1, 300, 3)}
    for identity_id in deleted:
        gallery.delete(identity_id)
    assert gallery.settle(timeout_s=30)  # "auto" built its HNSW index in the background
    assert gallery.index_kind(MODEL) == ("exact" if index == "exact" else "hnsw")

    def answers(g: Gallery) -> list[tuple[str, str | None]]:
        found = [g.match(q, MODEL) for q in np.concatenate([vectors, queries])]
        return [(m.identity_id, m.runner_up_name) for m in found if m is not None]

    incremental = answers(gallery)
    assert len(incremental) == 600
    assert not deleted & {identity_id for identity_id, _ in incremental}
    kept = [r.id for i, r in enumerate(records) if r.id not in deleted]
    own = [answer[0] for answer, r in zip(incremental, records, strict=False) if r.id in kept]
    # Each finds itself: always with the exact index; HNSW is approximate (its graph of 300
    # nodes, 100 of them removed but still walked, missed 3 of 200 in some runs).
    found_self = np.mean(np.array(own) == np.array(kept))
    assert found_self == 1.0 if index == "exact" else found_self >= 0.97
    gallery.rebuild_index()
    rebuilt = answers(gallery)
    gallery.close()
    reopened = Gallery(open_store(gallery_url), index=index, exact_max_embeddings=150)
    assert reopened.index_kind(MODEL) == gallery.index_kind(MODEL)
    if index == "exact":
        assert incremental == rebuilt == answers(reopened)
    else:
        # HNSW graphs differ with the insertion order (and threads), and the incremental one
        # still walks its 100 removed nodes (usearch marks them): near ties may go either way
        # (measured 98.3-99.5% of the top-1 answers the same).
        for other in (rebuilt, answers(reopened)):
            same = np.array(incremental) == np.array(other)  # (queries, [top-1, runner-up])
            assert same[:, 0].mean() >= 0.97 and same.all(axis=1).mean() >= 0.9
    assert reopened.count() == 200 and reopened.embedding_count() == 201


def test_enroll_many_is_all_or_nothing(gallery: Gallery) -> None:
    gallery.enroll("ola", MODEL, _unit(71)[None, :])
    batches = [
        [("pia", _unit(72)[None, :]), ("OLA", _unit(73)[None, :])],  # one exists already
        [("pia", _unit(72)[None, :]), ("Pia", _unit(73)[None, :])],  # a name twice
    ]
    for batch in batches:
        with pytest.raises(DuplicateName):
            gallery.enroll_many(batch, MODEL)
    assert gallery.count() == 1 and gallery.embedding_count() == 1
    match = gallery.match(_unit(72), MODEL)
    assert match is not None and match.name == "ola"


def test_reads_do_not_wait_for_a_write_in_progress(gallery: Gallery) -> None:
    """A match, a get, a page and a count answer while another thread holds the writer lock."""
    record = gallery.enroll("quinn", MODEL, _unit(74)[None, :])
    answered = threading.Event()

    def read() -> None:
        match = gallery.match(_unit(74), MODEL)
        assert match is not None and match.identity_id == record.id
        assert gallery.get(record.id).name == "quinn" and gallery.count() == 1
        assert [r.id for r in gallery.list_page(10)[0]] == [record.id]
        answered.set()

    with gallery._lock:  # what an enrolment holds while it commits and updates the index
        reader = threading.Thread(target=read)
        reader.start()
        assert answered.wait(timeout=10)
    reader.join()


def test_writes_during_the_background_hnsw_build_reach_the_new_index(gallery_url: str) -> None:
    """Past ``exact_max_embeddings`` the HNSW index builds in a thread; enrolments and deletes
    made meanwhile are replayed onto it before it replaces the exact one."""
    grown = Gallery(open_store(gallery_url), index="auto", exact_max_embeddings=1000)
    vectors, _ = _clustered(3100, seed=2)
    batch = grown.enroll_many([(f"r{i}", vectors[i][None, :]) for i in range(900)], MODEL)
    assert grown.index_kind(MODEL) == "exact" and not grown._changes
    batch += grown.enroll_many([(f"r{i}", vectors[i][None, :]) for i in range(900, 3000)], MODEL)
    assert MODEL in grown._changes  # the build runs: these writes go to its log
    late = [grown.enroll(f"r{i}", MODEL, vectors[i][None, :]) for i in range(3000, 3100)]
    for record in batch[:100] + late[:10]:
        grown.delete(record.id)
    assert grown.settle(timeout_s=60) and grown.index_kind(MODEL) == "hnsw"
    deleted = {r.id for r in batch[:100] + late[:10]}
    for i, record in enumerate(late[10:], start=3010):
        match = grown.match(vectors[i], MODEL)
        assert match is not None and match.identity_id == record.id
    found = {m.identity_id for m in (grown.match(q, MODEL) for q in vectors[:100]) if m}
    assert not found & deleted
    assert grown.count() == 2990
    grown.close()


def test_the_runner_up_is_found_past_an_identity_with_many_embeddings(gallery: Gallery) -> None:
    """The nearest 600 embeddings are all one identity's: the match widens its search (and its
    store lookup, in slices of bound parameters) until it reaches the runner-up."""
    centre = _unit(80)
    rng = np.random.default_rng(80)
    many = (centre + rng.normal(0.0, 0.001, (600, 128))).astype(np.float32)
    gallery.enroll("sam", MODEL, many)
    gallery.enroll("tia", MODEL, (centre + 0.05)[None, :])
    match = gallery.match(centre, MODEL)
    assert match is not None and match.name == "sam" and match.runner_up_name == "tia"
    assert match.runner_up_distance == pytest.approx(float(np.linalg.norm(np.full(128, 0.05))))


@pytest.mark.integration  # starts a process
def test_closing_while_other_threads_read_never_crashes(tmp_path: Path) -> None:
    """The server closes its gallery at shut-down while the model loader may still be counting
    identities: closing must not pull a connection from under a running query (that crashed
    the process). In a child process, so that a crash fails this test, not the run."""
    script = f"""
import threading, numpy as np
from pathlib import Path
from activeface.server.gallery.gallery import Gallery
from activeface.server.gallery.sqlite import SqliteStore
for round in range(20):
    gallery = Gallery(SqliteStore(Path({str(tmp_path)!r}) / f"g{{round}}.sqlite3"))
    record = gallery.enroll("ann", "m", np.ones((1, 128), np.float32))
    stop = threading.Event()
    def read():
        while not stop.is_set():
            gallery.count(); gallery.get(record.id); gallery.list_page(10)
    readers = [threading.Thread(target=read) for _ in range(4)]
    for thread in readers:
        thread.start()
    gallery.close()
    stop.set()
    for thread in readers:
        thread.join()
print("ok")
"""
    done = subprocess.run(python_argv("-c", script), capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr[-2000:]
