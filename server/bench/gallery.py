"""``activeface bench gallery``: the gallery's stores and indexes at up to a million identities.

Identities: :func:`~.gallery_data.synthetic_identities` from the real set (the recognizer's
embeddings of rendered people, cached; see that module for the recipe), one embedding each,
enrolled by ``enroll_many`` batches of :data:`BATCH` into a SQLite gallery in a temporary folder
and, with ``--postgres-url``, into that PostgreSQL database (a new one, checked first: one that
cannot be opened or holds identities is refused before anything is made; left filled for the
user to drop; after the fill it is vacuumed, analysed and checkpointed, so the timings are of a
settled database). Then, for each store and index kind (exact, hnsw), the gallery is opened with
that index (``build_s``: reading the store and building the index; ``rss_mb``: the process's
resident memory growth while it did) and measured, in this order:

- match: ``queries`` single-query :meth:`Gallery.match` calls (index search + store lookup of
  the candidates), p50/p99; ``recall_at_1``: the fraction whose top-1 identity equals the exact
  SQLite row's top-1 (1.0 there by definition); ``top1_own``: the fraction whose top-1 is the
  identity the query was made from;
- enrol: ``writes`` single enrolments (one durable transaction and the index update), p50; get
  by id, p50; ``list_page`` of :data:`PAGE_LIMIT`, p50 over ``writes`` pages walked from the
  first; ``count``, p50; delete of the enrolled ones, p50 (which restores the store for the
  next row).

The HNSW gallery saves its index (``index_dir``: the SQLite file's folder, a folder of its own
for PostgreSQL); its row also has ``save_s`` (one :meth:`Gallery.save_index`: the save that
starts once the index is built, which the call waits for) and the latencies of single matches
run back to back in the benchmark's thread while it ran (``match_ms_p50_during_save``,
``match_ms_max_during_save``; ``match_ms_max_after_save``: the slowest of as many right after
it, the machine's own jitter). Then the restart, per store:

- ``restart_s``: an ``activeface server`` process started on that gallery and folder (the
  default index choice) until ``/readyz`` answers 200 and a first ``/v1/identify`` (one face,
  matched against the gallery) has answered; ``restart_ready_s`` until ``/readyz`` alone;
  ``loaded_saved_index``: whether its log says it loaded the saved index (else it rebuilt);
- a row ``start: saved``: the gallery opened in this process on the saved index (``build_s``:
  loading it and catching up), measured like the others (its recall and match latencies are
  those after a restart).
"""

from __future__ import annotations

import contextlib
import gc
import statistics
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import httpx
import numpy as np
from numpy.typing import NDArray
from rich.progress import TaskID

from activeface.machine import describe_machine, process_memory_mb
from activeface.paths import default_cache_dir
from activeface.process import ServerProcess
from activeface.reporting import Progress, progress_console
from activeface.server.bench.gallery_data import (
    RealSetRecipe,
    RenderRealSet,
    real_embeddings,
    real_set_path,
    synthetic_identities,
)
from activeface.server.bench.options import GalleryBenchOptions
from activeface.server.bench.server import BENCH_KEY, benchmark_image
from activeface.server.gallery.gallery import Gallery, IndexChoice, open_store
from activeface.server.gallery.index import IndexKind
from activeface.server.gallery.store import GalleryNotEmpty
from activeface.server.recognizer import DLIB_RESNET_MODEL_ID

BATCH = 10_000
PAGE_LIMIT = 100
INDEX_KINDS: tuple[IndexKind, ...] = ("exact", "hnsw")

_T = TypeVar("_T")


def _ms(samples: list[float], q: float) -> float:
    return round(float(np.percentile(samples, q)) * 1000.0, 3)


def _timed(call: Callable[..., _T], *args: Any, **kwargs: Any) -> tuple[float, _T]:
    """Seconds ``call(*args, **kwargs)`` took, and its result."""
    start = time.perf_counter()
    result = call(*args, **kwargs)
    return time.perf_counter() - start, result


def _rss_mb() -> float:
    rss = process_memory_mb("VmRSS")
    if rss is None:
        raise RuntimeError("no VmRSS: bench gallery needs Linux's /proc")
    return rss


@contextmanager
def _progress(enabled: bool) -> Iterator[Progress]:
    with Progress(transient=True, console=progress_console(), disable=not enabled) as progress:
        yield progress


def _fill_store(
    url: str, enrolled: NDArray[np.float32], progress: Progress
) -> tuple[list[str], float]:
    """Enrol one identity per row of ``enrolled`` (n, 128); their ids and the seconds it took."""
    task = progress.add_task(f"enrolling identities ({url.split(':')[0]})", total=len(enrolled))
    ids: list[str] = []
    start = time.perf_counter()
    gallery = Gallery(open_store(url), index="exact")
    try:
        for first in range(0, len(enrolled), BATCH):
            batch = [
                (f"synthetic {first + i:07d}", enrolled[first + i][None, :])
                for i in range(min(BATCH, len(enrolled) - first))
            ]
            ids += [r.id for r in gallery.enroll_many(batch, DLIB_RESNET_MODEL_ID)]
            progress.advance(task, len(batch))
    finally:
        gallery.close()
    progress.remove_task(task)
    return ids, time.perf_counter() - start


def _check_empty(url: str) -> None:
    """Before anything is rendered or enrolled: the database opens (else GalleryUnavailable)
    and holds no identities (else GalleryNotEmpty), so the timings are of the benchmark's own
    fill, and a mistyped URL fails in a second, not after the SQLite rows."""
    store = open_store(url)
    try:
        if held := store.count():
            raise GalleryNotEmpty(
                f"the benchmark's database {store.description} holds {held} identities: give "
                "--postgres-url a new, empty database"
            )
    finally:
        store.close()


def _settle(url: str) -> None:
    """After the bulk fill, what a PostgreSQL database does in its first minutes (statistics
    of the new rows, the checkpoint of the load's WAL) is done before the timing starts."""
    if not url.startswith("postgres"):
        return
    import psycopg

    with psycopg.connect(url, autocommit=True) as conn:
        conn.execute("VACUUM ANALYZE")
        # A user without the pg_checkpoint role skips it.
        with contextlib.suppress(psycopg.errors.InsufficientPrivilege):
            conn.execute("CHECKPOINT")


def _open(
    url: str, kind: IndexKind, progress: Progress, index_dir: Path | None = None
) -> tuple[Gallery, float, float]:
    """The gallery with a ``kind`` index (saved in ``index_dir``); seconds to open and RSS
    growth (MiB)."""
    task: TaskID = progress.add_task(f"opening the {kind} index", total=None)

    def report(done: int, total: int) -> None:
        progress.update(task, completed=done, total=total)

    gc.collect()
    before = _rss_mb()
    choice: IndexChoice = kind
    seconds, gallery = _timed(
        lambda: Gallery(open_store(url), index=choice, progress=report, index_dir=index_dir)
    )
    progress.remove_task(task)
    return gallery, seconds, _rss_mb() - before


def _matching_during_save(gallery: Gallery, queries: NDArray[np.float32]) -> dict[str, float]:
    """One :meth:`Gallery.save_index` in a thread, single matches back to back here until it
    is done: its seconds, the latencies of those matches and the slowest of as many after it."""
    saved = threading.Event()
    outcome: list[tuple[float, str | None]] = []

    def save() -> None:
        try:
            outcome.append(_timed(gallery.save_index))
        finally:
            saved.set()

    thread = threading.Thread(target=save, name="bench-save")
    thread.start()
    match_s: list[float] = []
    while not saved.is_set() or not match_s:
        match_s.append(
            _timed(gallery.match, queries[len(match_s) % len(queries)], DLIB_RESNET_MODEL_ID)[0]
        )
    thread.join()
    if not outcome or outcome[0][1] is not None:
        raise RuntimeError(f"saving the index failed: {outcome[0][1] if outcome else '?'}")
    # As many matches with no save running: what the machine's own jitter gives.
    after_s = [
        _timed(gallery.match, queries[i % len(queries)], DLIB_RESNET_MODEL_ID)[0]
        for i in range(len(match_s))
    ]
    return {
        "save_s": round(outcome[0][0], 2),
        "match_ms_p50_during_save": _ms(match_s, 50),
        "match_ms_max_during_save": _ms(match_s, 100),
        "match_ms_max_after_save": _ms(after_s, 100),
        "matches_during_save": len(match_s),
    }


def _restart(backend: str, url: str, index_dir: Path) -> dict[str, Any]:
    """``activeface server`` started on the gallery and its saved index: seconds until ready
    and until its first match answered (module docstring)."""
    gallery_args = [] if backend == "sqlite" else ["--gallery", url]
    image = benchmark_image()
    start = time.perf_counter()
    with ServerProcess(
        index_dir,
        extra_args=gallery_args,
        env={"ACTIVEFACE_API_KEY": BENCH_KEY},
        ready_timeout_s=3600.0,  # a rebuild at a million takes ~10 minutes: report it
        log_path=index_dir / "restart.log",
    ) as server:
        ready_s = time.perf_counter() - start
        answer = httpx.post(
            f"{server.url}/v1/identify",
            content=image,
            headers={"X-API-Key": BENCH_KEY, "Content-Type": "image/jpeg"},
            timeout=600.0,
        )
        answer.raise_for_status()
        restart_s = time.perf_counter() - start
    return {
        "restart_s": round(restart_s, 2),
        "restart_ready_s": round(ready_s, 2),
        "loaded_saved_index": "loaded the saved index" in server.log_path.read_text(),
    }


def _measure(
    gallery: Gallery,
    ids: list[str],
    queries: NDArray[np.float32],
    extra: NDArray[np.float32],
    progress: Progress,
) -> tuple[dict[str, float], list[str]]:
    """Latencies (module docstring) and the top-1 identity id of each query."""
    task = progress.add_task("matching", total=len(queries))
    match_s, top1 = [], []
    for query in queries:
        seconds, match = _timed(gallery.match, query, DLIB_RESNET_MODEL_ID)
        match_s.append(seconds)
        top1.append(match.identity_id if match else "")
        progress.advance(task)
    progress.remove_task(task)
    enrol_s, new_ids = [], []
    for i, row in enumerate(extra):
        seconds, record = _timed(
            gallery.enroll, f"bench extra {i}", DLIB_RESNET_MODEL_ID, row[None, :]
        )
        enrol_s.append(seconds)
        new_ids.append(record.id)
    rng = np.random.default_rng(len(ids))
    get_s = [_timed(gallery.get, ids[int(j)])[0] for j in rng.integers(0, len(ids), 50)]
    page_s: list[float] = []
    cursor: str | None = None
    for _ in range(len(extra)):
        seconds, (_, cursor) = _timed(gallery.list_page, PAGE_LIMIT, cursor)
        page_s.append(seconds)
    count_s = [_timed(gallery.count)[0] for _ in range(20)]
    delete_s = [_timed(gallery.delete, identity_id)[0] for identity_id in new_ids]
    return {
        "match_ms_p50": _ms(match_s, 50),
        "match_ms_p99": _ms(match_s, 99),
        "enrol_ms_p50": _ms(enrol_s, 50),
        "get_ms_p50": _ms(get_s, 50),
        "list_page_ms_p50": _ms(page_s, 50),
        "count_ms_p50": _ms(count_s, 50),
        "delete_ms_p50": _ms(delete_s, 50),
    }, top1


#: The rows per store: (index, how it starts): built from the store, or from the saved index
#: after a restart (the HNSW row before it saves it).
ROWS: tuple[tuple[IndexKind, str], ...] = (("exact", "built"), ("hnsw", "built"), ("hnsw", "saved"))


def _row(
    url: str,
    kind: IndexKind,
    start: str,
    index_dir: Path,
    work: tuple[list[str], NDArray[np.float32], NDArray[np.float32]],
    progress: Progress,
) -> dict[str, Any]:
    """One row's measurements (module docstring) and, under ``top1``, each query's top-1
    identity id."""
    ids, queries, extra = work
    gallery, build_s, rss_mb = _open(url, kind, progress, index_dir if kind == "hnsw" else None)
    try:
        saving = _matching_during_save(gallery, queries) if (kind, start) == ROWS[1] else {}
        latencies, top1 = _measure(gallery, ids, queries, extra, progress)
    finally:
        gallery.close()  # the HNSW row's saves what its writes changed
    return {
        "index": kind,
        "start": start,
        **latencies,
        "build_s": round(build_s, 2),
        "rss_mb": round(rss_mb, 1),
        **saving,
        "top1": top1,
    }


def run_gallery_benchmark(options: GalleryBenchOptions, render: RenderRealSet) -> dict[str, Any]:
    """The report of the module docstring; ``render`` makes the real set when the cache has none
    (the simulator's :func:`activeface.sim.real_set.render_real_set`)."""
    if options.postgres_url:
        _check_empty(options.postgres_url)
    cache_dir = options.cache_dir or default_cache_dir()
    recipe = RealSetRecipe()
    real = real_embeddings(cache_dir, render, recipe)
    rng = np.random.default_rng(options.seed)
    synthetic = synthetic_identities(real, options.identities + options.writes, options.seed)
    enrolled = synthetic.enrolled[: options.identities]
    extra = synthetic.enrolled[options.identities :]
    asked = rng.choice(options.identities, min(options.queries, options.identities), replace=False)
    queries = synthetic.queries[asked]
    rows: list[dict[str, Any]] = []
    with (
        tempfile.TemporaryDirectory(prefix="activeface-bench-gallery-") as folder,
        _progress(options.progress) as progress,
    ):
        sqlite_url = f"sqlite:///{Path(folder) / 'gallery.sqlite3'}"
        stores = [("sqlite", sqlite_url)]
        if options.postgres_url:
            stores.append(("postgresql", options.postgres_url))
        fill_s: dict[str, float] = {}
        saved_mb: dict[str, float] = {}
        exact_top1: NDArray[np.int64] | None = None  # identity rows, comparable across stores
        for backend, url in stores:
            ids, fill_s[backend] = _fill_store(url, enrolled, progress)
            _settle(url)
            index_dir = Path(folder) if backend == "sqlite" else Path(folder) / backend
            row_of = {identity_id: row for row, identity_id in enumerate(ids)}
            for kind, start in ROWS:
                row = _row(url, kind, start, index_dir, (ids, queries, extra), progress)
                restart = _restart(backend, url, index_dir) if start == "saved" else {}
                top1_rows = np.array([row_of.get(i, -1) for i in row.pop("top1")])
                if exact_top1 is None:  # the first row is SQLite's exact one
                    exact_top1 = top1_rows
                rows.append(
                    {
                        "backend": backend,
                        **row,
                        "recall_at_1": float(np.mean(top1_rows == exact_top1)),
                        "top1_own": float(np.mean(top1_rows == asked)),
                        **restart,
                    }
                )
            saved_mb[backend] = round(
                sum(p.stat().st_size for p in index_dir.glob("index-*.hnsw")) / 2**20, 1
            )
        store_mb = sum(p.stat().st_size for p in Path(folder).glob("gallery.sqlite3*")) / 2**20
    return {
        "identities": options.identities,
        "queries": len(queries),
        "writes": options.writes,
        "results": rows,
        "store_fill_s": {backend: round(seconds, 1) for backend, seconds in fill_s.items()},
        "sqlite_store_mb": round(store_mb, 1),
        "saved_index_mb": saved_mb,
        "restart_s": {row["backend"]: row["restart_s"] for row in rows if "restart_s" in row},
        "real_set": {
            "file": real_set_path(cache_dir, recipe, DLIB_RESNET_MODEL_ID).name,
            "embeddings": len(real.embeddings),
            "people": int(real.person.max()) + 1,
            "between_person_spread": round(synthetic.spread, 5),
        },
        "median_genuine_distance": round(
            float(statistics.median(np.linalg.norm(queries - enrolled[asked], axis=1))), 4
        ),
        "machine": describe_machine(),
    }
