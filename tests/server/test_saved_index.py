"""Saved HNSW indexes (server/gallery/saved.py): a replica restarted on its saved index catches
up from the change log; a saved index that does not match (another model, a pruned or a
later log position, a truncated or corrupt file) is refused with one log line and the index
rebuilt; a kill -9 during a save leaves a loadable index or none; replicas sharing a data dir
keep their own files; a real server saves at shutdown and loads at start.

Every save forks a child process, so the whole module is ``integration``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import signal
import stat
import subprocess
import textwrap
from collections.abc import Sequence
from pathlib import Path

import httpx
import numpy as np
import psycopg
import pytest
from waiting import within

from activeface.process import ServerProcess, python_argv
from activeface.samples import load_photo, to_jpeg, variant
from activeface.server.gallery.gallery import Gallery, open_store
from activeface.server.gallery.saved import model_digest
from activeface.server.gallery.store import IdentityRecord

pytestmark = pytest.mark.integration

MODEL = "model-a"
GALLERY_LOG = "activeface.server.gallery.gallery"

#: usearch's multi-threaded build leaves about 1 node in 5,000 that an exact query does not
#: reach (measured on these vectors, with and without removals): a kept identity may go unnamed
#: that rarely. That the index holds exactly the kept embeddings is asserted exactly.
MISSES_ALLOWED = 0.01


def _vectors(n: int, seed: int) -> np.ndarray:
    """``n`` embeddings (n, 128) on a 4-dimensional subspace (as real faces, few directions)."""
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(n, 4)) @ rng.normal(size=(4, 128))).astype(np.float32)


def _hnsw(url: str, index_dir: Path) -> Gallery:
    return Gallery(open_store(url), index="hnsw", index_dir=index_dir)


def _enrolled(gallery: Gallery, vectors: np.ndarray, first: int) -> list[IdentityRecord]:
    return gallery.enroll_many(
        [(f"person {first + i}", vectors[i : i + 1]) for i in range(len(vectors))], MODEL
    )


def _saved_files(folder: Path) -> list[Path]:
    return sorted(folder.glob("index-*.hnsw"))


def _refusals(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if "saved index refused" in r.getMessage()]


def _check_holds_exactly(
    gallery: Gallery, records: Sequence[IdentityRecord], vectors: np.ndarray, kept: set[str]
) -> None:
    """The index holds the kept identities' embeddings and no others (exact), each kept one is
    named by its own embedding (up to :data:`MISSES_ALLOWED`), no deleted one ever."""
    index = gallery._indexes[MODEL]
    assert len(index) == len(kept)
    unnamed = 0
    for record, vector in zip(records, vectors, strict=True):
        match = gallery.match(vector, MODEL)
        named = match is not None and match.identity_id == record.id
        if record.id in kept:
            unnamed += not named
        else:
            assert not named, f"{record.name} was deleted"
    assert unnamed <= MISSES_ALLOWED * len(kept), f"{unnamed} of {len(kept)} unnamed"


def test_a_replica_restarted_after_writes_on_the_other_names_exactly_the_kept_identities(
    postgres_url: str, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Replica A saves and stops; B enrols 500 and deletes 100; A restarted loads its saved
    index (no rebuild), catches up from the log and holds exactly the kept identities."""
    vectors = _vectors(800, seed=1)
    a, b = _hnsw(postgres_url, tmp_path / "a"), _hnsw(postgres_url, tmp_path / "b")
    records = _enrolled(a, vectors[:300], 0)
    assert a.save_index() is None
    a.close()
    (saved,) = _saved_files(tmp_path / "a")
    assert saved.name.endswith(f"-{model_digest(MODEL)}-300.r0.hnsw")
    assert stat.S_IMODE(saved.stat().st_mode) == 0o600  # embeddings are biometric data
    records += _enrolled(b, vectors[300:], 300)
    deleted = records[::8]
    for record in deleted:
        b.delete(record.id)
    assert len(deleted) == 100
    with caplog.at_level(logging.INFO, logger=GALLERY_LOG):
        restarted = _hnsw(postgres_url, tmp_path / "a")
    loaded = [r.getMessage() for r in caplog.records if "loaded the saved index" in r.getMessage()]
    assert loaded and "300 vectors at log position 300" in loaded[0], caplog.text
    assert not _refusals(caplog) and "building the indexes" not in caplog.text
    kept = {r.id for r in records} - {r.id for r in deleted}
    with psycopg.connect(postgres_url) as conn:
        kept_labels = {row[0] for row in conn.execute("SELECT id FROM embeddings")}
    every_label = np.arange(1, 801, dtype=np.int64)  # a new database: ids 1..800
    for replica in (restarted, b):
        held = replica._indexes[MODEL].contains(every_label)
        assert set(every_label[held].tolist()) == kept_labels
    _check_holds_exactly(restarted, records, vectors, kept)
    b.close()
    restarted.close()


def _sqlite_gallery_saved(tmp_path: Path) -> tuple[str, list[IdentityRecord], np.ndarray]:
    """A SQLite gallery of 300 identities whose index was saved at its position, closed."""
    url = f"sqlite:///{tmp_path / 'gallery.sqlite3'}"
    vectors = _vectors(300, seed=2)
    gallery = _hnsw(url, tmp_path)
    records = _enrolled(gallery, vectors, 0)
    gallery.close()  # saves: the position moved since the build
    return url, records, vectors


def _renamed_to_another_model(url: str, folder: Path) -> str:
    (saved,) = _saved_files(folder)
    saved.rename(saved.with_name(saved.name.replace(model_digest(MODEL), model_digest("b"))))
    return "holds model 'model-a', another model than its name says"


def _truncated(url: str, folder: Path) -> str:
    (saved,) = _saved_files(folder)
    with saved.open("r+b") as handle:
        handle.truncate(saved.stat().st_size // 2)
    return "truncated or not a saved index"


def _corrupted(url: str, folder: Path) -> str:
    (saved,) = _saved_files(folder)
    with saved.open("r+b") as handle:
        handle.seek(saved.stat().st_size // 3)
        byte = handle.read(1)
        handle.seek(-1, os.SEEK_CUR)
        handle.write(bytes([byte[0] ^ 0xFF]))
    return "corrupt (its checksum does not match)"


def _log_pruned_past_it(url: str, folder: Path) -> str:
    """Writes after the save, then every log row 8 days old: the next open prunes them all."""
    gallery = Gallery(open_store(url), index="hnsw")  # no index_dir: its index is not saved
    _enrolled(gallery, _vectors(5, seed=3), 1000)
    gallery.close()
    path = url.removeprefix("sqlite:///")
    import sqlite3

    with sqlite3.connect(path) as db:
        db.execute("UPDATE gallery_changes SET changed_at = changed_at - 8 * 86400")
    return "no longer reaches back to position 300 (pruned)"


def _store_restored_from_an_older_copy(url: str, folder: Path) -> str:
    path = Path(url.removeprefix("sqlite:///"))
    shutil.copy(path, folder / "backup.sqlite3")
    gallery = _hnsw(url, folder)
    _enrolled(gallery, _vectors(5, seed=4), 1000)
    gallery.close()  # saved at 305
    shutil.copy(folder / "backup.sqlite3", path)  # back to 300, same gallery id
    return "ahead of the store's change log (305 > 300"


@pytest.mark.parametrize(
    "spoil",
    [
        _renamed_to_another_model,
        _log_pruned_past_it,
        _truncated,
        _corrupted,
        _store_restored_from_an_older_copy,
    ],
    ids=lambda spoil: spoil.__name__.strip("_"),
)
def test_a_saved_index_that_does_not_match_is_refused_in_one_line_and_rebuilt(
    spoil: object, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    url, records, vectors = _sqlite_gallery_saved(tmp_path)
    assert callable(spoil)
    reason = spoil(url, tmp_path)
    with caplog.at_level(logging.INFO, logger=GALLERY_LOG):
        reopened = _hnsw(url, tmp_path)
    refusals = _refusals(caplog)
    assert len(refusals) == 1 and reason in refusals[0], caplog.text
    assert "loaded the saved index" not in caplog.text
    assert reopened.index_kind(MODEL) == "hnsw"
    kept = {r.id for r in records}
    named = sum(
        (m := reopened.match(v, MODEL)) is not None and m.identity_id == r.id
        for r, v in zip(records, vectors, strict=True)
    )
    assert named >= (1 - MISSES_ALLOWED) * len(kept)
    assert reopened.save_index() is None
    reopened.close()
    assert len(_saved_files(tmp_path)) == 1  # the refused file is gone, the new one saved


#: A process that saves its gallery's index over and over (an enrolment between saves), for
#: the kill -9 test: argv[1] the gallery URL, argv[2] the index folder.
_SAVING_FOREVER = textwrap.dedent(
    """
    import sys
    import numpy as np
    from pathlib import Path
    from activeface.server.gallery.gallery import Gallery, open_store

    gallery = Gallery(open_store(sys.argv[1]), index="hnsw", index_dir=Path(sys.argv[2]))
    rng = np.random.default_rng(5)
    number = 0
    while True:
        gallery.save_index()  # a save whose writer was killed fails; the next one is tried
        gallery.enroll(f"extra {number}", "model-a", rng.normal(size=(1, 128)).astype("f4"))
        number += 1
    """
)


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, or a process gone, does not)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


def _writers(folder: Path) -> list[int]:
    """The pids of the processes writing temporary index files in ``folder`` (in their name)."""
    return [int(path.name.split(".")[-2]) for path in folder.glob(".index-*.tmp")]


def _kill_during_a_save(folder: Path, saver: subprocess.Popen[bytes], victims: str) -> None:
    """SIGKILL ``victims`` ("writer": the forked child writing a temporary file, "server": the
    process that forked it, "both") while a temporary file is being written; then wait until
    what was not killed has ended its save (a writer whose server died renames nothing)."""
    while True:
        within(60, lambda: bool(_writers(folder)) or saver.poll() is not None, 0.001)
        assert saver.poll() is None, "the saving process ended"
        writing = _writers(folder)
        if not writing:
            continue  # finished between the two looks
        try:
            if victims in ("writer", "both"):
                os.kill(writing[0], signal.SIGKILL)
            if victims in ("server", "both"):
                os.kill(saver.pid, signal.SIGKILL)
        except ProcessLookupError:
            continue  # that save had ended: catch the next one
        break
    writer = writing[0]
    within(30, lambda: not _alive(writer))


@pytest.mark.parametrize("victims", ["writer", "server", "both"])
def test_a_kill_9_during_the_save_leaves_a_loadable_index_or_none(
    victims: str, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    url = f"sqlite:///{tmp_path / 'gallery.sqlite3'}"
    seeded = Gallery(open_store(url), index="exact")
    _enrolled(seeded, _vectors(3000, seed=6), 0)
    seeded.close()
    saver = subprocess.Popen(
        python_argv("-c", _SAVING_FOREVER, url, str(tmp_path)), start_new_session=True
    )
    try:
        _kill_during_a_save(tmp_path, saver, victims)
    finally:  # the saver's group: the saver and any save it forked since
        with contextlib.suppress(ProcessLookupError):  # the group may have ended already
            os.killpg(saver.pid, signal.SIGKILL)
        saver.wait()
        within(30, lambda: not any(_alive(pid) for pid in _writers(tmp_path)))
    with caplog.at_level(logging.INFO, logger=GALLERY_LOG):
        reopened = _hnsw(url, tmp_path)
    assert not _refusals(caplog), caplog.text
    assert "loaded the saved index" in caplog.text or "no saved index" in caplog.text
    assert not list(tmp_path.glob(".index-*.tmp"))  # what the kill left is cleaned up
    assert len(reopened._indexes[MODEL]) == reopened.embedding_count()
    reopened.close()


def test_replicas_sharing_a_data_dir_write_and_load_their_own_files(
    postgres_url: str, tmp_path: Path
) -> None:
    a, b = _hnsw(postgres_url, tmp_path), _hnsw(postgres_url, tmp_path)
    _enrolled(a, _vectors(200, seed=7), 0)
    within(5, lambda: b._position == a._position)
    assert a.save_index() is None and b.save_index() is None
    names = [p.name for p in _saved_files(tmp_path)]
    assert len(names) == 2 and {n.rsplit(".", 2)[1] for n in names} == {"r0", "r1"}
    _enrolled(b, _vectors(10, seed=8), 200)
    assert b.save_index() is None  # replaces b's own file, leaves a's
    assert len(_saved_files(tmp_path)) == 2
    assert any(p.name.endswith("-200.r0.hnsw") for p in _saved_files(tmp_path))
    a.close()
    b.close()


@pytest.fixture
def photos() -> dict[str, bytes]:
    hopper = load_photo("grace_hopper")
    return {"enrol": to_jpeg(hopper), "query": to_jpeg(variant(hopper))}


def test_a_server_saves_its_index_at_shutdown_and_loads_it_at_start(
    tmp_path: Path, api_key: str, photos: dict[str, bytes]
) -> None:
    headers = {"X-API-Key": api_key}

    def server() -> ServerProcess:
        return ServerProcess(
            tmp_path,
            extra_args=["--detector", "hog", "--gallery-index", "hnsw"],
            env={"ACTIVEFACE_API_KEY": api_key},
        )

    with server() as first:
        enrolled = httpx.post(
            f"{first.url}/v1/identities",
            headers=headers,
            data={"name": "grace_hopper"},
            files=[("images", ("h.jpg", photos["enrol"], "image/jpeg"))],
            timeout=60,
        )
        assert enrolled.status_code == 201, enrolled.text
    assert len(_saved_files(tmp_path)) == 1  # saved by the clean shutdown
    with server() as second:
        answer = httpx.post(
            f"{second.url}/v1/identify",
            headers={**headers, "Content-Type": "image/jpeg"},
            content=photos["query"],
            timeout=60,
        ).json()
        assert answer["faces"][0]["identity"] == "grace_hopper"
    log = (tmp_path / "server.log").read_text()
    assert "loaded the saved index (1 vectors at log position 1)" in log, log[-3000:]


def test_closing_a_gallery_twice_closes_nothing_of_anyone_else(tmp_path: Path) -> None:
    """An app whose lifespan runs twice closes its gallery twice: the second close must not
    close the slot lock's descriptor number again, which the process may have reused."""
    from activeface.server.gallery.gallery import open_gallery

    gallery = open_gallery(f"sqlite:///{tmp_path / 'g.sqlite3'}", index="hnsw")
    gallery.close()
    with (tmp_path / "unrelated").open("w") as unrelated:  # takes the lowest free number
        gallery.close()
        unrelated.write("still open")
        unrelated.flush()
        os.fstat(unrelated.fileno())
    assert (tmp_path / "unrelated").read_text() == "still open"
