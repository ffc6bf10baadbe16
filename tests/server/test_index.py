"""The embedding indexes: exact and HNSW agree with brute force on clustered embeddings, removals
are never returned, and searches run while writes go on."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from activeface.server.bench.gallery_data import RealSet, synthetic_identities
from activeface.server.gallery.index import NO_LABEL, ExactIndex, HnswIndex, IndexKind, create_index

DIM = 128


def clustered_real_set(people: int = 8, views: int = 6, seed: int = 0) -> RealSet:
    """A stand-in for the rendered real set (same shape, same scales as measured on it:
    between-person spread ~0.029 and within-person deviation ~0.021 per dimension, the
    variation concentrated in a few dozen directions)."""
    rng = np.random.default_rng(seed)
    basis = np.linalg.qr(rng.normal(size=(DIM, 32)))[0]  # (128, 32): a 32-d subspace
    means = rng.normal(0.0, 0.029 * 2.0, (people, 32)) @ basis.T
    rows = means[np.repeat(np.arange(people), views)]
    rows = rows + rng.normal(0.0, 0.021 * 2.0, (people * views, 32)) @ basis.T
    rows = rows + rng.normal(0.0, 0.003, rows.shape)  # a little in every direction
    return RealSet(rows.astype(np.float32), np.repeat(np.arange(people), views).astype(np.int64))


def brute_force(vectors: np.ndarray, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows (m, k) of the k nearest vectors to each query and their distances, in float64."""
    v, q = vectors.astype(np.float64), queries.astype(np.float64)
    squared = (q * q).sum(1)[:, None] - 2.0 * q @ v.T + (v * v).sum(1)[None, :]
    rows = np.argsort(squared, axis=1, kind="stable")[:, :k]
    return rows, np.sqrt(np.maximum(np.take_along_axis(squared, rows, axis=1), 0.0))


@pytest.fixture(scope="module")
def identities() -> tuple[np.ndarray, np.ndarray]:
    synthetic = synthetic_identities(clustered_real_set(), 3000, seed=3)
    return synthetic.enrolled, synthetic.queries[:300]


@pytest.mark.parametrize("kind", ["exact", "hnsw"])
def test_index_top1_agrees_with_brute_force(
    kind: IndexKind, identities: tuple[np.ndarray, np.ndarray]
) -> None:
    enrolled, queries = identities
    index = create_index(kind, DIM)
    index.add(np.arange(len(enrolled)) + 1000, enrolled)
    labels, distances = index.search(queries, 5)
    rows, true_distances = brute_force(enrolled, queries, 5)
    recall_at_1 = float(np.mean(labels[:, 0] == rows[:, 0] + 1000))
    if kind == "exact":
        assert recall_at_1 == 1.0
        np.testing.assert_allclose(distances, true_distances, rtol=1e-4, atol=1e-5)
    else:
        assert recall_at_1 >= 0.99
    expected = np.linalg.norm(enrolled[labels[:, 0] - 1000] - queries, axis=1)
    np.testing.assert_allclose(distances[:, 0], expected, rtol=1e-4, atol=1e-5)
    assert np.all(np.diff(distances, axis=1) >= -1e-6)  # nearest first


@pytest.mark.parametrize("kind", ["exact", "hnsw"])
def test_removed_labels_are_never_returned(
    kind: IndexKind, identities: tuple[np.ndarray, np.ndarray]
) -> None:
    enrolled, _ = identities
    index = create_index(kind, DIM)
    index.add(np.arange(len(enrolled)), enrolled)
    removed = np.arange(0, len(enrolled), 2)
    index.remove(removed)
    index.remove(np.array([10**9]))  # unknown labels are ignored
    assert len(index) == len(enrolled) - len(removed)
    labels, _ = index.search(enrolled[:200], 10)  # half of them query their own removed vector
    assert not np.isin(labels, removed).any()
    assert np.all(labels[1::2, 0] == np.arange(1, 200, 2))  # the kept ones still find themselves


def test_exact_index_compacts_and_pads_short_results() -> None:
    rng = np.random.default_rng(1)
    vectors = rng.normal(size=(40, DIM)).astype(np.float32)
    index = ExactIndex(DIM)
    index.add(np.arange(40), vectors)
    index.remove(np.arange(30))  # below half alive: compacted
    labels, distances = index.search(vectors[35:36], 15)
    assert labels[0, 0] == 35 and distances[0, 0] == pytest.approx(0.0, abs=1e-6)
    assert sorted(labels[0, :10].tolist()) == list(range(30, 40))
    assert np.all(labels[0, 10:] == NO_LABEL) and np.all(np.isinf(distances[0, 10:]))
    kept_labels, kept_vectors = index.items()
    assert kept_labels.tolist() == list(range(30, 40))
    np.testing.assert_array_equal(kept_vectors, vectors[30:])
    index.add(np.array([99]), vectors[:1])  # appends after compaction
    assert index.search(vectors[:1], 1)[0][0, 0] == 99


@pytest.mark.parametrize("kind", ["exact", "hnsw"])
def test_searches_run_while_writes_go_on(
    kind: IndexKind, identities: tuple[np.ndarray, np.ndarray]
) -> None:
    """Readers search while a writer adds and removes; every result was in the index at some
    moment of the search (never a label removed before the search began)."""
    enrolled, queries = identities
    index = create_index(kind, DIM)
    index.add(np.arange(1000), enrolled[:1000])
    removed_before: set[int] = set()
    lock = threading.Lock()
    done = threading.Event()
    errors: list[BaseException] = []

    def write() -> None:
        try:
            for start in range(1000, len(enrolled), 100):
                index.add(np.arange(start, start + 100), enrolled[start : start + 100])
                gone = np.arange(start - 1000, start - 900)
                index.remove(gone)
                with lock:
                    removed_before.update(gone.tolist())
        except BaseException as error:  # reported by the test thread
            errors.append(error)
        finally:
            done.set()

    def read() -> None:
        try:
            while not done.is_set():
                with lock:
                    gone = set(removed_before)
                labels, _ = index.search(queries[:20], 5)
                assert not gone & set(labels[labels != NO_LABEL].tolist())
        except BaseException as error:
            errors.append(error)

    threads = [threading.Thread(target=write)] + [threading.Thread(target=read) for _ in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    assert not errors, errors
    assert done.is_set() and len(index) == 1000


def test_hnsw_reports_build_progress(identities: tuple[np.ndarray, np.ndarray]) -> None:
    enrolled, _ = identities
    seen: list[tuple[int, int]] = []
    index = HnswIndex(DIM)
    index.add(np.arange(len(enrolled)), enrolled, lambda done, total: seen.append((done, total)))
    assert seen[-1] == (len(enrolled), len(enrolled)) and len(index) == len(enrolled)


def test_vectors_of_the_wrong_shape_are_refused() -> None:
    kinds: tuple[IndexKind, ...] = ("exact", "hnsw")
    for kind in kinds:
        index = create_index(kind, DIM)
        with pytest.raises(ValueError):
            index.add(np.arange(2), np.zeros((2, 64), np.float32))
        with pytest.raises(ValueError):
            index.add(np.arange(3), np.zeros((2, DIM), np.float32))


@pytest.mark.integration  # starts a process
def test_bench_gallery_reports_every_figure_for_both_indexes(tmp_path: Path) -> None:
    """``bench gallery`` on a small gallery, the real set given in the cache (rendering it takes
    minutes): every figure is there, the exact row is its own reference, the HNSW index is
    saved during matches and a server restarted on it loads it."""
    from activeface.server.bench.gallery import run_gallery_benchmark
    from activeface.server.bench.gallery_data import RealSetRecipe, real_set_path
    from activeface.server.bench.options import GalleryBenchOptions
    from activeface.server.recognizer import DLIB_RESNET_MODEL_ID

    def render(recipe: RealSetRecipe) -> RealSet:
        raise AssertionError("the real set is in the cache: nothing is rendered")

    real = clustered_real_set()
    path = real_set_path(tmp_path, RealSetRecipe(), DLIB_RESNET_MODEL_ID)
    path.parent.mkdir(parents=True)
    np.savez(path, embeddings=real.embeddings, person=real.person)
    options = GalleryBenchOptions(
        identities=300, queries=30, writes=5, cache_dir=tmp_path, progress=False
    )
    started = time.perf_counter()
    report = run_gallery_benchmark(options, render)
    elapsed_s = time.perf_counter() - started
    rows = {(row["index"], row["start"]): row for row in report["results"]}
    assert set(rows) == {("exact", "built"), ("hnsw", "built"), ("hnsw", "saved")}
    figures = ("match_ms_p50", "match_ms_p99", "enrol_ms_p50", "get_ms_p50", "list_page_ms_p50",
               "count_ms_p50", "delete_ms_p50")  # fmt: skip
    for row in rows.values():
        assert all(row[name] > 0 for name in figures), row
        assert row["match_ms_p50"] <= row["match_ms_p99"]
        assert "rss_mb" in row
    # Seconds, within the run that measured them (a figure in ms or made up would not fit).
    assert sum(row["build_s"] for row in rows.values()) <= elapsed_s
    assert rows["exact", "built"]["recall_at_1"] == 1.0
    assert (
        rows["hnsw", "built"]["recall_at_1"] >= 0.9 and rows["hnsw", "saved"]["recall_at_1"] >= 0.9
    )
    assert report["real_set"]["people"] == 8 and report["identities"] == 300
    saving, restarted = rows["hnsw", "built"], rows["hnsw", "saved"]
    assert 0 < saving["save_s"] <= elapsed_s and saving["matches_during_save"] >= 1
    assert saving["match_ms_max_during_save"] >= saving["match_ms_p50_during_save"] > 0
    assert restarted["loaded_saved_index"] is True
    assert 0 < restarted["restart_ready_s"] <= restarted["restart_s"] <= elapsed_s
    assert report["restart_s"] == {"sqlite": restarted["restart_s"]}
    assert report["saved_index_mb"]["sqlite"] > 0


def _bench_gallery_main(
    capsys: pytest.CaptureFixture[str], cache_dir: Path, postgres_url: str
) -> tuple[int, str]:
    """``activeface bench gallery --postgres-url`` as the command line runs it: exit status and
    stderr (stdout must stay empty: no report)."""
    from activeface.cli import main

    status = main(["bench", "gallery", "--identities", "10", "--cache-dir", str(cache_dir),
                   "--postgres-url", postgres_url, "--no-progress"])  # fmt: skip
    out, err = capsys.readouterr()
    assert out == "", out
    return status, err


def test_bench_gallery_on_a_database_that_is_down_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Refused before the real set is rendered (the cache stays empty), the password left out."""
    from activeface.process import free_port

    closed = f"postgresql://someone:pw@127.0.0.1:{free_port()}/gallery"
    status, err = _bench_gallery_main(capsys, tmp_path / "cache", closed)
    assert status == 2, err
    assert err.count("\n") == 1 and err.startswith("activeface: error: cannot open"), err
    assert "pw@" not in err and "Traceback" not in err
    assert not (tmp_path / "cache").exists()


def test_bench_gallery_on_a_database_that_holds_identities_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], postgres_url: str
) -> None:
    """The benchmark fills a new database: one with identities is refused, untouched, before
    anything is rendered."""
    from activeface.server.gallery.gallery import Gallery, open_store

    gallery = Gallery(open_store(postgres_url))
    gallery.enroll("dana", "model-a", np.ones((1, DIM), np.float32))
    gallery.close()
    status, err = _bench_gallery_main(capsys, tmp_path / "cache", postgres_url)
    assert status == 2, err
    assert err.count("\n") == 1 and err.startswith("activeface: error: "), err
    assert "holds 1 identities" in err and "new, empty database" in err and "Traceback" not in err
    assert not (tmp_path / "cache").exists()
    store = open_store(postgres_url, create=False)
    assert [record.name for record in store.list_all()] == ["dana"]
    store.close()


@pytest.mark.integration  # starts a process
def test_onnxruntime_imports_after_usearch() -> None:
    """The service imports onnxruntime (its recognizer) after a large gallery has built its HNSW
    index: usearch 2.26's extension made that import segfault (pyproject pins below it)."""
    script = "import usearch.index, onnxruntime; print(onnxruntime.get_device())"
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "CPU"
