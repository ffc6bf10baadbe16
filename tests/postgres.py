"""A private PostgreSQL cluster for the tests: Debian's server binaries in a temporary directory.

The cluster listens on 127.0.0.1 alone (a free port) and keeps its unix socket in its own
directory; local and loopback connections are trusted, nothing else is allowed. fsync stays on:
the fault tests kill clients with SIGKILL and expect every acknowledged write to survive.
"""

from __future__ import annotations

import atexit
import glob
import os
import shutil
import socket
import subprocess
import tempfile
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import psycopg
from psycopg import sql

SUPERUSER = "postgres"
# The seconds pg_ctl waits for the server to accept connections, or to stop.
START_TIMEOUT_S = 30
STOP_TIMEOUT_S = 30
# Another process may take the free port between our probe and the server's bind: retry.
START_ATTEMPTS = 3


def find_bindir() -> Path:
    """The folder of PostgreSQL's server binaries (initdb, pg_ctl, postgres).

    ``pg_config --bindir`` first (libpq-dev's pg_config may name a folder without the server),
    else the newest of Debian's ``/usr/lib/postgresql/<major>/bin``.
    """
    candidates: list[Path] = []
    pg_config = shutil.which("pg_config")
    if pg_config is not None:
        result = subprocess.run(
            [pg_config, "--bindir"], capture_output=True, text=True, check=False
        )
        if result.returncode == 0 and result.stdout.strip():
            candidates.append(Path(result.stdout.strip()))
    debian = sorted(
        glob.glob("/usr/lib/postgresql/*/bin"),
        key=lambda path: int(Path(path).parent.name) if Path(path).parent.name.isdigit() else 0,
        reverse=True,
    )
    candidates.extend(Path(path) for path in debian)
    for bindir in candidates:
        if (bindir / "initdb").is_file() and (bindir / "pg_ctl").is_file():
            return bindir
    raise RuntimeError(
        "PostgreSQL's server binaries (initdb, pg_ctl) were not found (pg_config --bindir, "
        "/usr/lib/postgresql/*/bin): run `make test`, which installs them, or "
        "`apt-get install postgresql`"
    )


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port: int = probe.getsockname()[1]
        return port


class PostgresCluster:
    """A PostgreSQL cluster of its own in a temporary directory, for one test run.

    As root (initdb refuses to run as root) the server binaries run as Debian's ``postgres``
    user, which owns the cluster directory; otherwise as the current user. The superuser role
    is ``postgres`` either way, trusted without a password.
    """

    def __init__(self) -> None:
        self.bindir = find_bindir()
        self.root = Path(tempfile.mkdtemp(prefix="activeface-pg-"))
        self.data_dir = self.root / "data"
        self.log_file = self.root / "server.log"
        self.port = 0
        self._running = False
        self._as_root = os.geteuid() == 0
        if self._as_root:
            shutil.chown(self.root, user=SUPERUSER, group=SUPERUSER)
        atexit.register(self.close)

    def _run(self, program: str, *args: str) -> subprocess.CompletedProcess[str]:
        """Run one of the server binaries (as ``postgres`` when we are root)."""
        command = [str(self.bindir / program), *args]
        if self._as_root:
            command = ["runuser", "-u", SUPERUSER, "--", *command]
        return subprocess.run(command, capture_output=True, text=True, check=False, cwd=self.root)

    def _check(self, result: subprocess.CompletedProcess[str], what: str) -> None:
        if result.returncode != 0:
            log = self.log_file.read_text() if self.log_file.exists() else ""
            raise RuntimeError(
                f"PostgreSQL {what} failed ({result.returncode}):\n{result.stdout}{result.stderr}"
                f"\n{log}"
            )

    def _initdb(self) -> None:
        result = self._run(
            "initdb",
            "--pgdata",
            str(self.data_dir),
            "--username",
            SUPERUSER,
            "--encoding",
            "UTF8",
            "--locale",
            "C",
            "--no-sync",  # the cluster is thrown away after the run; the server itself fsyncs
            "--auth-local",
            "trust",
            "--auth-host",
            "trust",
        )
        self._check(result, "initdb")
        # initdb's own pg_hba.conf also trusts ::1 and replication; allow exactly these two.
        (self.data_dir / "pg_hba.conf").write_text(
            "local all all trust\nhost all all 127.0.0.1/32 trust\n"
        )

    def start(self) -> None:
        """Create the cluster on first use and start its server; return once it accepts
        connections."""
        if self._running:
            return
        if not self.data_dir.exists():
            self._initdb()
        for attempt in range(START_ATTEMPTS):
            # A restart keeps its port (clients reconnect to the same URL) while it is free.
            self.port = self.port if attempt == 0 and self.port else free_port()
            options = {
                "listen_addresses": "'127.0.0.1'",
                "port": str(self.port),
                "unix_socket_directories": f"'{self.root}'",
                "max_connections": "200",
                "fsync": "on",
                "synchronous_commit": "on",
            }
            result = self._run(
                "pg_ctl",
                "start",
                "--wait",
                f"--timeout={START_TIMEOUT_S}",
                "--pgdata",
                str(self.data_dir),
                "--log",
                str(self.log_file),
                "-o",
                " ".join(f"-c {name}={value}" for name, value in options.items()),
            )
            if result.returncode == 0:
                break
            if attempt == START_ATTEMPTS - 1:
                self._check(result, "start")
        self._running = True

    def stop(self) -> None:
        """Fast shutdown: open sessions are cut, committed data stays (``start`` again)."""
        if self._running:
            self._running = False
            result = self._run(
                "pg_ctl",
                "stop",
                "--wait",
                f"--timeout={STOP_TIMEOUT_S}",
                "--mode",
                "fast",
                "--pgdata",
                str(self.data_dir),
            )
            self._check(result, "stop")

    def close(self) -> None:
        """Stop the server and remove the cluster directory (also at interpreter exit)."""
        atexit.unregister(self.close)
        try:
            self.stop()
        finally:
            shutil.rmtree(self.root, ignore_errors=True)

    def url(self, dbname: str) -> str:
        """The URL of database ``dbname`` on this cluster, as the superuser over TCP."""
        return f"postgresql://{SUPERUSER}@127.0.0.1:{self.port}/{dbname}"

    def create_database(self, name: str | None = None) -> str:
        """Create a database (a fresh unique name when ``name`` is None); return its URL."""
        dbname = name if name is not None else f"test_{uuid.uuid4().hex[:16]}"
        with psycopg.connect(self.url("postgres"), autocommit=True) as connection:
            connection.execute(sql.SQL("CREATE DATABASE {}").format(sql.Identifier(dbname)))
        return self.url(dbname)

    def drop_database(self, name: str) -> None:
        """Drop database ``name``, ending the sessions still connected to it."""
        with psycopg.connect(self.url("postgres"), autocommit=True) as connection:
            connection.execute(
                sql.SQL("DROP DATABASE IF EXISTS {} WITH (FORCE)").format(sql.Identifier(name))
            )

    @contextmanager
    def fresh_database(self) -> Iterator[str]:
        """The URL of a new empty database, dropped on leaving (the ``postgres_url`` fixture)."""
        url = self.create_database()
        try:
            yield url
        finally:
            self.drop_database(url.rsplit("/", 1)[1])

    def __enter__(self) -> PostgresCluster:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
