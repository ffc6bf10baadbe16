"""``activeface gallery copy``: a SQLite gallery into PostgreSQL and back keeps every identity
(id, name, enrolment time, embeddings) and every match; a target that holds identities is
refused with one line."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np

from activeface.process import python_argv
from activeface.server.gallery import Gallery, open_store
from activeface.server.gallery_copy import copy_gallery

MODEL = "model-a"


def _listing(gallery: Gallery) -> list[tuple[str, str, int, str]]:
    return [
        (r.id, r.name, r.num_images, r.created_at.isoformat()) for r in gallery.list_page(1000)[0]
    ]


def _answers(gallery: Gallery, queries: np.ndarray) -> list[tuple[str, str | None]]:
    found = [gallery.match(query, MODEL) for query in queries]
    return [(m.identity_id, m.runner_up_name) for m in found if m is not None]


def _copy_command(source_url: str, target_url: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        python_argv("-m", "activeface", "gallery", "copy", "--source", source_url,
                    "--target", target_url, "--no-progress"),
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def test_a_copy_there_and_back_keeps_identities_and_matches(
    tmp_path: Path, postgres_url: str
) -> None:
    rng = np.random.default_rng(3)
    vectors = rng.normal(size=(600, 128)).astype(np.float32)
    sqlite_url = f"sqlite:///{tmp_path / 'gallery.sqlite3'}"
    source = Gallery(open_store(sqlite_url))
    records = source.enroll_many([(f"person {i}", vectors[i][None, :]) for i in range(500)], MODEL)
    source.add_images(records[0].id, MODEL, vectors[500:502])
    source.add_images(records[1].id, "model-b", vectors[502:503])
    source.delete(records[2].id)
    queries = vectors + rng.normal(0, 0.05, vectors.shape).astype(np.float32)
    expected = (_listing(source), _answers(source, queries), source.embedding_count())
    source.close()

    assert copy_gallery(sqlite_url, postgres_url) == (499, 502)
    copied = Gallery(open_store(postgres_url))
    assert (_listing(copied), _answers(copied, queries), copied.embedding_count()) == expected
    assert copied.match(vectors[502], "model-b").identity_id == records[1].id  # type: ignore[union-attr]
    copied.close()

    back_url = f"sqlite:///{tmp_path / 'back.sqlite3'}"
    assert copy_gallery(postgres_url, back_url) == (499, 502)
    back = Gallery(open_store(back_url))
    assert (_listing(back), _answers(back, queries), back.embedding_count()) == expected
    back.close()


def test_copying_into_a_gallery_that_holds_identities_is_refused(
    tmp_path: Path, postgres_url: str
) -> None:
    sqlite_url = f"sqlite:///{tmp_path / 'gallery.sqlite3'}"
    for url in (sqlite_url, postgres_url):
        gallery = Gallery(open_store(url))
        gallery.enroll("dana", MODEL, np.ones((1, 128), np.float32))
        gallery.close()
    done = _copy_command(sqlite_url, postgres_url)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "holds 1 identities" in lines[0] and "Traceback" not in done.stderr
    target = Gallery(open_store(postgres_url))
    assert [r.name for r in target.list()] == ["dana"]  # unchanged
    target.close()


def test_the_command_copies_and_says_what(tmp_path: Path, postgres_url: str) -> None:
    sqlite_url = f"sqlite:///{tmp_path / 'gallery.sqlite3'}"
    gallery = Gallery(open_store(sqlite_url))
    gallery.enroll("erin", MODEL, np.ones((2, 128), np.float32))
    gallery.close()
    done = _copy_command(sqlite_url, postgres_url)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("copied 1 identities (2 embeddings)")
    assert "postgresql://postgres@127.0.0.1" in done.stdout
