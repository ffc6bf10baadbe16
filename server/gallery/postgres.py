"""The shared gallery store: PostgreSQL (psycopg 3), written and read by any number of replicas.

**Schema** (:data:`MIGRATIONS`): numbered SQL migrations, applied in one transaction at open
under an advisory lock (two replicas starting at once apply them once), recorded in
``schema_migrations``. A database migrated by a newer activeface is refused, not guessed at.

**Writes** are one transaction each. The first statement locks the one row of
``gallery_state`` (change-log position, totals): writers of every replica queue there, so the
duplicate-name check sees the state the insert commits into, and change-log positions are
handed out in commit order. Each embedding added or removed appends a row to
``gallery_changes`` (position, model, embedding id, added?) and the commit notifies the
channel :data:`CHANNEL`.

**Replicas** follow the log (:meth:`PostgresStore.changes_since`), woken by ``LISTEN`` on a
connection of their own (:meth:`PostgresStore.wait_for_changes`) or, should a notification be
lost (a dropped connection, a restart), by the gallery's poll. Log rows older than
:data:`~.store.CHANGE_LOG_RETENTION` are pruned at open; ``gallery_state.pruned_through`` says
how far, and a replica behind it reloads everything instead. ``gallery_state.gallery_id``
(migration 2) names the gallery in the replicas' saved index files.

**Embeddings** are stored as 512-byte ``bytea`` (128 float32) and searched in the service's
in-memory index: pgvector is not packaged for Debian 12 (docs/gallery.md names the variant).

**Reads** use a connection pool (autocommit, ``statement_timeout``), so matching threads never
wait on a writer.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
import psycopg
from psycopg.conninfo import conninfo_to_dict
from psycopg_pool import ConnectionPool, PoolTimeout

from activeface.server.errors import DuplicateName, IdentityNotFound
from activeface.server.gallery.store import (
    CHANGE_LOG_RETENTION,
    CHANGES_PER_READ,
    Change,
    EmbeddingBatch,
    GalleryUnavailable,
    IdentityRecord,
    NewIdentity,
    PageKey,
    StoredIdentity,
    StoreUnavailable,
    Vectors,
    batches_by_model,
    changes_from_log,
    new_identity_id,
    removals,
)
from activeface.server.names import name_key

log = logging.getLogger(__name__)

#: The channel a commit notifies (its payload: the change-log position after it).
CHANNEL = "activeface_gallery"

#: Any statement running longer is cancelled (a write waiting for the state row included).
STATEMENT_TIMEOUT_MS = 30_000

CONNECT_TIMEOUT_S = 5

#: A request waits this long for a pooled connection before it is refused with a 503.
POOL_WAIT_S = 3.0

#: The pool's reconnection attempts (1 s, then doubling) give up after this; the next request
#: then starts a fresh one at once, so a database back after a long outage is used within
#: seconds, not after a backoff grown through the outage.
RECONNECT_GIVE_UP_S = 5.0

_SESSION_OPTIONS = f"-c statement_timeout={STATEMENT_TIMEOUT_MS} -c TimeZone=UTC"

# pg_advisory_xact_lock key of the migrations ("afmg").
_MIGRATION_LOCK = 0x61666D67


@dataclass(frozen=True)
class Migration:
    version: int
    name: str
    sql: str


MIGRATIONS: tuple[Migration, ...] = (
    Migration(
        1,
        "gallery",
        """
CREATE TABLE identities (
    id text PRIMARY KEY,
    name text NOT NULL,
    name_key text NOT NULL UNIQUE,
    created_at timestamptz NOT NULL DEFAULT clock_timestamp()
);
CREATE INDEX identities_by_created ON identities (created_at, id);
CREATE TABLE embeddings (
    id bigserial PRIMARY KEY,
    identity_id text NOT NULL REFERENCES identities (id) ON DELETE CASCADE,
    model_id text NOT NULL,
    vector bytea NOT NULL CHECK (length(vector) = 512),
    created_at timestamptz NOT NULL DEFAULT clock_timestamp()
);
CREATE INDEX embeddings_by_identity ON embeddings (identity_id);
CREATE TABLE gallery_changes (
    seq bigint PRIMARY KEY,
    model_id text NOT NULL,
    embedding_id bigint NOT NULL,
    added boolean NOT NULL,
    changed_at timestamptz NOT NULL DEFAULT now()
);
CREATE TABLE gallery_state (
    one boolean PRIMARY KEY DEFAULT true CHECK (one),
    last_seq bigint NOT NULL,
    pruned_through bigint NOT NULL,
    identities bigint NOT NULL,
    embeddings bigint NOT NULL
);
INSERT INTO gallery_state VALUES (true, 0, 0, 0, 0);
""",
    ),
    # The existing row gets a random id (the default is evaluated for it when the column is
    # added); gen_random_uuid is built in from PostgreSQL 13.
    Migration(
        2,
        "gallery id",
        """
ALTER TABLE gallery_state ADD COLUMN gallery_id text NOT NULL
    DEFAULT replace(gen_random_uuid()::text, '-', '');
""",
    ),
    # The replicas' shared dashboard telemetry (activeface.server.shared_telemetry): a row per
    # posted batch (drone NULL: a replica's stage timings), the latest frame per drone.
    Migration(
        3,
        "telemetry",
        """
CREATE TABLE telemetry_batches (
    id bigserial PRIMARY KEY,
    drone text,
    posted_at timestamptz NOT NULL DEFAULT now(),
    body text NOT NULL,
    has_frame boolean NOT NULL
);
CREATE INDEX telemetry_batches_by_posted ON telemetry_batches (posted_at);
CREATE TABLE telemetry_frames (
    drone text PRIMARY KEY,
    id bigint NOT NULL,
    jpeg bytea NOT NULL
);
""",
    ),
)


def describe(url: str) -> str:
    """``url`` without its password, for logs and errors."""
    try:
        parts = conninfo_to_dict(url)
    except psycopg.ProgrammingError:
        return "postgresql://(unparsable URL)"
    user = f"{parts['user']}@" if parts.get("user") else ""
    port = f":{parts['port']}" if parts.get("port") else ""
    return f"postgresql://{user}{parts.get('host', '')}{port}/{parts.get('dbname', '')}"


_IDENTITY_COLUMNS = (
    "i.id, i.name, i.created_at, (SELECT count(*) FROM embeddings e WHERE e.identity_id = i.id)"
)


class PostgresStore:
    """The gallery in the PostgreSQL database at ``url`` (see the module docstring): a
    :class:`~.store.SharedGalleryStore`.

    ``pool_size``: connections for reads and writes (the listener has one more).
    """

    def __init__(self, url: str, *, pool_size: int = 8, create: bool = True) -> None:
        self._url = url
        self.description = describe(url)
        try:
            with self._connect() as conn:
                # Not created: a database without a gallery (a copy's source) is left as it is.
                if not create and not _holds_gallery(conn):
                    raise GalleryUnavailable(f"{self.description} holds no activeface gallery")
                migrate(conn)
                _prune(conn)
                found = conn.execute("SELECT gallery_id FROM gallery_state").fetchone()
                assert found is not None
                self.gallery_id: str = found[0]
            # Listening from the start: a commit after this (after the gallery's load, too)
            # notifies.
            self._listener: psycopg.Connection[Any] | None = self._listen()
        except psycopg.Error as error:
            message = str(error).strip().splitlines()[0] if str(error).strip() else repr(error)
            raise GalleryUnavailable(f"cannot open {self.description}: {message}") from None
        self._pool: ConnectionPool[psycopg.Connection[Any]] = ConnectionPool(
            url,
            min_size=1,
            max_size=pool_size,
            kwargs={
                "autocommit": True,
                "connect_timeout": CONNECT_TIMEOUT_S,
                "options": _SESSION_OPTIONS,
            },
            open=True,
            name="gallery",
            # A connection the database dropped (a restart) is replaced, not handed out.
            check=ConnectionPool.check_connection,
            reconnect_timeout=RECONNECT_GIVE_UP_S,
        )

    @contextmanager
    def _connection(self) -> Iterator[psycopg.Connection[Any]]:
        """A pooled connection; the database unreachable (down, restarting, the pool's wait
        over) is :class:`StoreUnavailable` (503), not an internal error."""
        try:
            with self._pool.connection(timeout=POOL_WAIT_S) as conn:
                yield conn
        except (psycopg.OperationalError, PoolTimeout) as error:
            first_line = str(error).strip().splitlines()[0] if str(error).strip() else ""
            raise StoreUnavailable(
                f"the gallery database is unavailable ({first_line or type(error).__name__})"
            ) from None

    def _listen(self) -> psycopg.Connection[Any]:
        listener = self._connect()
        listener.execute(f"LISTEN {CHANNEL}")
        return listener

    def _connect(self, *, autocommit: bool = True) -> psycopg.Connection[Any]:
        return psycopg.connect(
            self._url,
            autocommit=autocommit,
            connect_timeout=CONNECT_TIMEOUT_S,
            options=_SESSION_OPTIONS,
        )

    def close(self) -> None:
        self._pool.close()
        if self._listener is not None:
            self._listener.close()
            self._listener = None

    # -- writes -------------------------------------------------------------------------------

    def enroll(self, people: Sequence[NewIdentity], model_id: str) -> list[IdentityRecord]:
        keys = [person.key for person in people]
        if len(set(keys)) < len(keys):
            raise DuplicateName("two of these names are one name (NFC, ignoring case)")
        ids = [new_identity_id() for _ in people]
        counts = [len(person.embeddings) for person in people]
        with self._connection() as conn, conn.transaction():
            position = _lock_state(conn)
            existing = conn.execute(
                "SELECT name FROM identities WHERE name_key = ANY(%s) LIMIT 1", (keys,)
            ).fetchone()
            if existing is not None:
                raise DuplicateName(
                    f"an identity named {existing[0]!r} exists already (names are compared "
                    "in Unicode NFC, ignoring case)"
                )
            created = dict(
                conn.execute(
                    "INSERT INTO identities (id, name, name_key)"
                    " SELECT * FROM unnest(%s::text[], %s::text[], %s::text[])"
                    " RETURNING id, created_at",
                    (ids, [person.name for person in people], keys),
                ).fetchall()
            )
            if not people:
                return []
            vectors = np.concatenate([person.embeddings for person in people])
            owners = [
                identity_id for identity_id, n in zip(ids, counts, strict=True) for _ in range(n)
            ]
            labels = _insert_embeddings(conn, owners, model_id, vectors)
            _log_changes(conn, position, model_id, labels, added=True, identities=len(people))
        return [
            IdentityRecord(identity_id, person.name, n, created[identity_id])
            for identity_id, person, n in zip(ids, people, counts, strict=True)
        ]

    def add_embeddings(self, identity_id: str, model_id: str, vectors: Vectors) -> None:
        with self._connection() as conn, conn.transaction():
            position = _lock_state(conn)
            if (
                conn.execute("SELECT 1 FROM identities WHERE id = %s", (identity_id,)).fetchone()
                is None
            ):
                raise IdentityNotFound(f"no identity with id {identity_id!r}")
            labels = _insert_embeddings(conn, [identity_id] * len(vectors), model_id, vectors)
            _log_changes(conn, position, model_id, labels, added=True, identities=0)

    def delete(self, identity_id: str) -> None:
        with self._connection() as conn, conn.transaction():
            position = _lock_state(conn)
            owned = conn.execute(
                "DELETE FROM embeddings WHERE identity_id = %s RETURNING model_id, id",
                (identity_id,),
            ).fetchall()
            if conn.execute("DELETE FROM identities WHERE id = %s", (identity_id,)).rowcount == 0:
                raise IdentityNotFound(f"no identity with id {identity_id!r}")
            changes = removals(owned)
            for number, change in enumerate(changes):
                position = _log_changes(
                    conn,
                    position,
                    change.model_id,
                    change.labels,
                    added=False,
                    identities=-1 if number == 0 else 0,
                )
            if not changes:  # an identity without embeddings: the total still moves
                _log_changes(conn, position, "", np.empty(0, np.int64), added=False, identities=-1)

    def restore(self, identities: Sequence[StoredIdentity]) -> None:
        try:
            with self._connection() as conn, conn.transaction():
                position = _lock_state(conn)
                conn.execute(
                    "INSERT INTO identities (id, name, name_key, created_at) SELECT * FROM"
                    " unnest(%s::text[], %s::text[], %s::text[], %s::timestamptz[])",
                    (
                        [i.record.id for i in identities],
                        [i.record.name for i in identities],
                        [name_key(i.record.name) for i in identities],
                        [i.record.created_at for i in identities],
                    ),
                )
                by_model: dict[str, tuple[list[str], list[bytes]]] = {}
                for identity in identities:
                    for model_id, vector in identity.embeddings:
                        owners, vectors = by_model.setdefault(model_id, ([], []))
                        owners.append(identity.record.id)
                        vectors.append(vector)
                added = len(identities)
                for model_id, (owners, vectors) in by_model.items():
                    rows = np.frombuffer(b"".join(vectors), np.float32).reshape(len(vectors), -1)
                    labels = _insert_embeddings(conn, owners, model_id, rows)
                    position = _log_changes(
                        conn, position, model_id, labels, added=True, identities=added
                    )
                    added = 0
                if added:  # identities without embeddings: the total still moves
                    _log_changes(
                        conn, position, "", np.empty(0, np.int64), added=True, identities=added
                    )
        except psycopg.errors.UniqueViolation as error:
            detail = error.diag.message_detail or str(error)
            raise DuplicateName(
                f"the target gallery holds one of these already: {detail}"
            ) from None

    # -- reads --------------------------------------------------------------------------------

    def get(self, identity_id: str) -> IdentityRecord:
        with self._connection() as conn:
            row = conn.execute(
                f"SELECT {_IDENTITY_COLUMNS} FROM identities i WHERE i.id = %s", (identity_id,)
            ).fetchone()
        if row is None:
            raise IdentityNotFound(f"no identity with id {identity_id!r}")
        return IdentityRecord(row[0], row[1], int(row[3]), row[2])

    def list_all(self) -> list[IdentityRecord]:
        with self._connection() as conn:
            rows = conn.execute(
                f"SELECT {_IDENTITY_COLUMNS} FROM identities i ORDER BY i.created_at, i.name"
            ).fetchall()
        return [IdentityRecord(row[0], row[1], int(row[3]), row[2]) for row in rows]

    def list_after(self, after: PageKey | None, limit: int) -> list[IdentityRecord]:
        with self._connection() as conn:
            if after is None:
                rows = conn.execute(
                    f"SELECT {_IDENTITY_COLUMNS} FROM identities i"
                    " ORDER BY i.created_at, i.id LIMIT %s",
                    (limit,),
                ).fetchall()
            else:
                rows = conn.execute(
                    f"SELECT {_IDENTITY_COLUMNS} FROM identities i"
                    " WHERE (i.created_at, i.id) > (%s::timestamptz, %s)"
                    " ORDER BY i.created_at, i.id LIMIT %s",
                    (*after, limit),
                ).fetchall()
        return [IdentityRecord(row[0], row[1], int(row[3]), row[2]) for row in rows]

    def count(self) -> int:
        return self._state("identities")

    def embedding_count(self) -> int:
        return self._state("embeddings")

    def _state(self, column: str) -> int:
        with self._connection() as conn:
            row = conn.execute(f"SELECT {column} FROM gallery_state").fetchone()
        assert row is not None
        return int(row[0])

    def embeddings_of(self, identity_ids: Sequence[str]) -> dict[str, list[tuple[str, bytes]]]:
        found: dict[str, list[tuple[str, bytes]]] = {
            identity_id: [] for identity_id in identity_ids
        }
        with self._connection() as conn:
            rows = conn.execute(
                "SELECT identity_id, model_id, vector FROM embeddings"
                " WHERE identity_id = ANY(%s) ORDER BY id",
                (list(identity_ids),),
            ).fetchall()
        for identity_id, model_id, vector in rows:
            found[identity_id].append((model_id, bytes(vector)))
        return found

    def owners(self, labels: Sequence[int]) -> dict[int, tuple[str, str]]:
        with self._connection() as conn:
            rows = conn.execute(
                "SELECT e.id, i.id, i.name FROM embeddings e JOIN identities i"
                " ON i.id = e.identity_id WHERE e.id = ANY(%s)",
                (list(labels),),
            ).fetchall()
        return {label: (identity_id, name) for label, identity_id, name in rows}

    def load(
        self, batch_rows: int, skip_models: Sequence[str] = ()
    ) -> tuple[int, Iterator[EmbeddingBatch]]:
        # One REPEATABLE READ snapshot: the embeddings and the log position agree.
        conn = self._connect(autocommit=False)
        conn.isolation_level = psycopg.IsolationLevel.REPEATABLE_READ
        conn.read_only = True
        row = conn.execute("SELECT last_seq FROM gallery_state").fetchone()
        assert row is not None
        return int(row[0]), self._batches(conn, batch_rows, skip_models)

    @staticmethod
    def _batches(
        conn: psycopg.Connection[Any], batch_rows: int, skip_models: Sequence[str]
    ) -> Iterator[EmbeddingBatch]:
        try:
            with conn.cursor(name="gallery_load") as cursor:
                cursor.execute(
                    "SELECT model_id, id, vector FROM embeddings"
                    " WHERE NOT (model_id = ANY(%s)) ORDER BY id",
                    (list(skip_models),),
                )
                while batch := cursor.fetchmany(batch_rows):
                    yield from batches_by_model(batch)
        finally:
            conn.close()

    def changes_since(self, position: int) -> tuple[int, list[Change]] | None:
        with self._connection() as conn:
            # One statement, one snapshot: the prune mark and the log rows agree.
            rows = conn.execute(
                "SELECT s.pruned_through, c.seq, c.model_id, c.added, c.embedding_id, c.vector"
                " FROM gallery_state s LEFT JOIN LATERAL ("
                " SELECT l.seq, l.model_id, l.added, l.embedding_id, e.vector"
                " FROM gallery_changes l LEFT JOIN embeddings e"
                " ON l.added AND e.id = l.embedding_id"
                " WHERE l.seq > %s ORDER BY l.seq LIMIT %s) c ON true ORDER BY c.seq",
                (position, CHANGES_PER_READ),
            ).fetchall()
        if rows[0][0] > position:
            return None
        if rows[0][1] is None:  # the state row alone: nothing past the position
            return position, []
        return int(rows[-1][1]), changes_from_log([row[1:] for row in rows])

    def wake(self) -> None:
        with self._connection() as conn:
            conn.execute("SELECT pg_notify(%s, 'wake')", (CHANNEL,))

    def wait_for_changes(self, timeout_s: float) -> None:
        if self._listener is None:
            self._listener = self._listen()
        try:
            for _ in self._listener.notifies(timeout=timeout_s, stop_after=1):
                pass
        except psycopg.OperationalError:
            self._listener.close()
            self._listener = None
            raise


def migrate(conn: psycopg.Connection[Any]) -> int:
    """Apply the missing :data:`MIGRATIONS` in one transaction; the schema version after it.

    Raises GalleryUnavailable for a database of a newer version, or one whose migration of a
    known number has another name (not this project's schema).
    """
    known = MIGRATIONS[-1].version
    with conn.transaction():
        conn.execute("SELECT pg_advisory_xact_lock(%s)", (_MIGRATION_LOCK,))
        conn.execute(
            "CREATE TABLE IF NOT EXISTS schema_migrations (version integer PRIMARY KEY,"
            " name text NOT NULL, applied_at timestamptz NOT NULL DEFAULT now())"
        )
        applied = dict(conn.execute("SELECT version, name FROM schema_migrations").fetchall())
        newest = max(applied, default=0)
        if newest > known:
            raise GalleryUnavailable(
                f"the gallery database is at schema version {newest}, written by a newer "
                f"activeface; this one knows versions up to {known}"
            )
        for migration in MIGRATIONS:
            if migration.version in applied:
                if applied[migration.version] != migration.name:
                    raise GalleryUnavailable(
                        f"the database's schema migration {migration.version} is "
                        f"{applied[migration.version]!r}, not {migration.name!r}: not an "
                        "activeface gallery"
                    )
                continue
            conn.execute(migration.sql.encode())
            conn.execute(
                "INSERT INTO schema_migrations (version, name) VALUES (%s, %s)",
                (migration.version, migration.name),
            )
            log.info(
                "gallery schema migrated to version %d (%s)", migration.version, migration.name
            )
    return known


def _holds_gallery(conn: psycopg.Connection[Any]) -> bool:
    """Whether the database has the gallery's migrations table (a read: nothing is written)."""
    found = conn.execute("SELECT to_regclass('schema_migrations') IS NOT NULL").fetchone()
    return bool(found and found[0])


def _prune(conn: psycopg.Connection[Any]) -> None:
    """Delete log rows older than :data:`CHANGE_LOG_RETENTION`, noting how far in the state."""
    with conn.transaction():
        _lock_state(conn)
        row = conn.execute(
            "WITH gone AS (DELETE FROM gallery_changes WHERE changed_at < now() - %s"
            " RETURNING seq) SELECT max(seq) FROM gone",
            (CHANGE_LOG_RETENTION,),
        ).fetchone()
        if row is not None and row[0] is not None:
            conn.execute(
                "UPDATE gallery_state SET pruned_through = greatest(pruned_through, %s)", (row[0],)
            )


def _lock_state(conn: psycopg.Connection[Any]) -> int:
    """Lock the state row until the transaction ends (every writer queues here); the log
    position."""
    row = conn.execute("SELECT last_seq FROM gallery_state FOR UPDATE").fetchone()
    assert row is not None
    return int(row[0])


def _insert_embeddings(
    conn: psycopg.Connection[Any], owners: Sequence[str], model_id: str, vectors: Vectors
) -> np.ndarray[Any, np.dtype[np.int64]]:
    """Insert one row per vector (owners[i] owns vectors[i]); their ids, in order."""
    labels = np.array(
        [
            row[0]
            for row in conn.execute(
                "SELECT nextval('embeddings_id_seq') FROM generate_series(1, %s) ORDER BY 1",
                (len(vectors),),
            )
        ],
        np.int64,
    )
    blobs = [vector.astype(np.float32).tobytes() for vector in vectors]
    conn.execute(
        "INSERT INTO embeddings (id, identity_id, vector, model_id)"
        " SELECT u.*, %s FROM unnest(%s::bigint[], %s::text[], %s::bytea[]) AS u",
        (model_id, labels.tolist(), list(owners), blobs),
    )
    return labels


def _log_changes(
    conn: psycopg.Connection[Any],
    position: int,
    model_id: str,
    labels: np.ndarray[Any, np.dtype[np.int64]],
    *,
    added: bool,
    identities: int,
) -> int:
    """Append one log row per label after ``position``, move the state (position, totals) and
    notify at commit; the new position."""
    after = position + len(labels)
    # One statement (one round trip): the log rows, the state, the notification at commit.
    conn.execute(
        "WITH logged AS (INSERT INTO gallery_changes (seq, model_id, embedding_id, added)"
        " SELECT u.seq, %s, u.embedding_id, %s FROM unnest(%s::bigint[], %s::bigint[])"
        " AS u(seq, embedding_id)),"
        " moved AS (UPDATE gallery_state SET last_seq = %s, identities = identities + %s,"
        " embeddings = embeddings + %s)"
        " SELECT pg_notify(%s, %s)",
        (
            model_id, added, list(range(position + 1, after + 1)), labels.tolist(),
            after, identities, len(labels) if added else -len(labels),
            CHANNEL, str(after),
        ),
    )  # fmt: skip
    return after
