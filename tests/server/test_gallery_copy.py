"""``activeface gallery copy``: a SQLite gallery into PostgreSQL and back keeps every identity
(id, name, enrolment time, embeddings) and every match; a target that holds identities, and
every bad source or target (missing, a folder, a device, not a database, an unreachable
server), is refused with one line and exit 2, the source unchanged and nothing created."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest

from activeface.process import python_argv
from activeface.server.gallery.copy import copy_gallery
from activeface.server.gallery.gallery import Gallery, open_store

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


# -- bad sources and targets: one line, exit 2, nothing created or written --------------------


def _copy_main(
    capsys: pytest.CaptureFixture[str], source_url: str, target_url: str
) -> tuple[int, str]:
    from activeface.cli import main

    status = main(["gallery", "copy", "--source", source_url, "--target", target_url,
                   "--no-progress"])  # fmt: skip
    out, err = capsys.readouterr()
    assert out == "", out
    return status, err


def _snapshot(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` and its bytes."""
    found = sorted(root.rglob("*"))
    return {str(p.relative_to(root)): p.read_bytes() for p in found if p.is_file()}


def _bad_galleries(tmp: Path, closed_port: int) -> dict[str, tuple[str, str]]:
    """Case -> (a gallery URL that is no gallery, a word of its error)."""
    import sqlite3

    folder = tmp / "a-folder"
    folder.mkdir()
    text = tmp / "notes.txt"
    text.write_text("not a database\n" * 100)
    other = tmp / "other.sqlite3"
    with sqlite3.connect(other) as db:
        db.execute("CREATE TABLE mine (x)")
    db.close()
    return {
        "a folder": (f"sqlite:///{folder}", "is a directory"),
        "a device": ("sqlite:////dev/null", "not a regular file"),
        "not a database": (f"sqlite:///{text}", "not a database"),
        "an unreachable server": (
            f"postgresql://someone:pw@127.0.0.1:{closed_port}/gallery",
            "cannot open",
        ),
        "another SQLite database": (f"sqlite:///{other}", "without an activeface gallery"),
    }


BAD_CASES = ["a folder", "a device", "not a database", "an unreachable server"]
#: No gallery to copy from; as a target, the copy makes one there (as a server would).
SOURCE_ONLY = ["missing", "an empty PostgreSQL database", "another SQLite database"]


@pytest.mark.parametrize("case", [*BAD_CASES, *SOURCE_ONLY])
def test_a_bad_source_is_one_line_and_creates_nothing(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str], postgres_url: str
) -> None:
    from activeface.process import free_port

    scratch = tmp_path / "scratch"
    scratch.mkdir()
    cases = _bad_galleries(scratch, free_port())
    cases["missing"] = (f"sqlite:///{scratch / 'nowhere' / 'g.sqlite3'}", "no SQLite gallery")
    cases["an empty PostgreSQL database"] = (postgres_url, "holds no activeface gallery")
    source_url, word = cases[case]
    before = _snapshot(scratch)
    target = tmp_path / "target" / "gallery.sqlite3"
    status, err = _copy_main(capsys, source_url, f"sqlite:///{target}")
    assert status == 2, err
    assert err.count("\n") == 1 and err.startswith("activeface: error:") and word in err, err
    assert "pw@" not in err and "Traceback" not in err
    assert _snapshot(scratch) == before  # the source unchanged, nothing created beside it
    assert not (scratch / "nowhere").exists()
    assert not target.parent.exists()  # the target untouched: not even its folder
    if case == "an empty PostgreSQL database":
        import psycopg

        with psycopg.connect(postgres_url) as conn:
            tables = conn.execute(
                "SELECT count(*) FROM pg_tables WHERE schemaname = 'public'"
            ).fetchone()
        assert tables == (0,)  # no schema was created in it


@pytest.mark.parametrize("case", BAD_CASES)
def test_a_bad_target_is_one_line_and_nothing_is_written(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from activeface.process import free_port

    source_dir = tmp_path / "source"
    source_url = f"sqlite:///{source_dir / 'gallery.sqlite3'}"
    gallery = Gallery(open_store(source_url))
    gallery.enroll("erin", MODEL, np.ones((2, 128), np.float32))
    gallery.close()
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    target_url, word = _bad_galleries(scratch, free_port())[case]
    source_before, target_before = _snapshot(source_dir), _snapshot(scratch)
    status, err = _copy_main(capsys, source_url, target_url)
    assert status == 2, err
    assert err.count("\n") == 1 and err.startswith("activeface: error:") and word in err, err
    assert "pw@" not in err and "Traceback" not in err
    assert _snapshot(source_dir) == source_before
    assert _snapshot(scratch) == target_before  # the bad target as it was
