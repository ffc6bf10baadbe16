"""``activeface gallery copy``: every identity of one gallery store into another, empty one.

The way from the embedded SQLite gallery to a PostgreSQL one that replicas share (or back):
identities keep their ids, names and enrolment times, so clients' ids stay valid; embeddings
are copied as stored (the indexes are built from them when a server opens the target). Pages of
:data:`COPY_BATCH` identities are read in enrolment order and written one transaction each; at
the end the target's totals must equal the source's. Stop the writes to the source first
(the server that uses it): an enrolment made during the copy may be missed.

Every bad source or target (missing, a folder, a device, not a database, an unreachable
server, a target that holds identities) is refused in one line before anything is written to
the target; a missing source is never created.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

from activeface.server.gallery.gallery import open_store
from activeface.server.gallery.store import (
    GalleryNotEmpty,
    GalleryUnavailable,
    PageKey,
    StoredIdentity,
)

#: Identities read and written per transaction.
COPY_BATCH = 1000


def copy_gallery(
    source_url: str, target_url: str, progress: Callable[[int, int], object] | None = None
) -> tuple[int, int]:
    """Copy ``source_url``'s identities into the empty gallery ``target_url``; (identities,
    embeddings) copied. GalleryNotEmpty when the target holds identities, GalleryUnavailable
    when either cannot be opened or when the totals disagree at the end."""
    source = open_store(source_url, create=False)  # a source that is not there: no new file
    try:
        target = open_store(target_url)
    except BaseException:
        source.close()
        raise
    try:
        if held := target.count():
            raise GalleryNotEmpty(
                f"the target {target.description} holds {held} identities: copy into an "
                "empty gallery"
            )
        total = source.count()
        copied = 0
        after: PageKey | None = None
        while page := source.list_after(after, COPY_BATCH):
            embeddings = source.embeddings_of([record.id for record in page])
            target.restore(
                [StoredIdentity(record, tuple(embeddings[record.id])) for record in page]
            )
            copied += len(page)
            if progress is not None:
                progress(copied, total)
            after = (page[-1].created_at.isoformat(), page[-1].id)
        counts = (target.count(), target.embedding_count())
        expected = (source.count(), source.embedding_count())
        if counts != expected:
            raise GalleryUnavailable(
                f"after the copy the target holds {counts[0]} identities and {counts[1]} "
                f"embeddings, the source {expected[0]} and {expected[1]}: was it written to "
                "meanwhile?"
            )
        return counts
    finally:
        source.close()
        target.close()


def run_gallery_copy(args: argparse.Namespace) -> int:
    from activeface.config import options_from_args
    from activeface.errors import CommandError
    from activeface.reporting import Progress, progress_console
    from activeface.server.errors import DuplicateName
    from activeface.server.gallery.postgres import describe
    from activeface.server.settings import GalleryCopyOptions

    options = options_from_args(GalleryCopyOptions, args)
    with Progress(console=progress_console(), transient=True, disable=not options.progress) as bar:
        task = bar.add_task("copying identities", total=None)
        try:
            identities, embeddings = copy_gallery(
                options.source,
                options.target,
                lambda done, total: bar.update(task, completed=done, total=total),
            )
        except DuplicateName as error:  # an API error; the gallery's own are ActivefaceErrors
            raise CommandError(str(error)) from None
    shown = [
        describe(url) if url.startswith("postgres") else url
        for url in (options.source, options.target)
    ]
    print(f"copied {identities} identities ({embeddings} embeddings) from {shown[0]} to {shown[1]}")
    return 0
