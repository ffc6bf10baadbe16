"""The PostgreSQL fixtures (tests/conftest.py, tests/postgres.py): a real private server, a fresh
database per test, loopback only, durable writes."""

from __future__ import annotations

import socket
from pathlib import Path

import psycopg
import pytest
from postgres import PostgresCluster

pytestmark = pytest.mark.integration

# The database of test_table_stays_in_its_database, which the test after it expects gone.
earlier_database: list[str] = []


def dbname(url: str) -> str:
    return url.rsplit("/", 1)[1]


def test_database_accepts_a_connection(postgres_url: str) -> None:
    with psycopg.connect(postgres_url) as connection:
        row = connection.execute("SELECT current_database(), current_setting('server_encoding')")
        assert row.fetchone() == (dbname(postgres_url), "UTF8")


def test_table_stays_in_its_database(postgres_url: str, postgres_cluster: PostgresCluster) -> None:
    with psycopg.connect(postgres_url) as connection:
        connection.execute("CREATE TABLE faces (name text)")
        connection.execute("INSERT INTO faces VALUES ('hopper')")
    other_url = postgres_cluster.create_database()
    try:
        assert dbname(other_url) != dbname(postgres_url)
        with psycopg.connect(other_url) as connection:
            assert connection.execute("SELECT to_regclass('faces')").fetchone() == (None,)
    finally:
        postgres_cluster.drop_database(dbname(other_url))
    earlier_database.append(dbname(postgres_url))


def test_next_test_gets_a_new_database_and_the_old_one_is_dropped(
    postgres_url: str, postgres_cluster: PostgresCluster
) -> None:
    if not earlier_database:
        pytest.skip("runs after test_table_stays_in_its_database")
    with psycopg.connect(postgres_url) as connection:
        assert connection.execute("SELECT to_regclass('faces')").fetchone() == (None,)
    with psycopg.connect(postgres_cluster.url("postgres")) as connection:
        names = {row[0] for row in connection.execute("SELECT datname FROM pg_database")}
    assert dbname(postgres_url) in names
    assert earlier_database[0] not in names


def listening_addresses(port: int) -> set[str]:
    """The local IPv4/IPv6 addresses (hex, as /proc/net/tcp* writes them) listening on ``port``."""
    addresses: set[str] = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            address, port_hex = fields[1].split(":")
            if fields[3] == "0A" and int(port_hex, 16) == port:  # 0A: TCP_LISTEN
                addresses.add(address)
    return addresses


def test_server_listens_on_loopback_only(
    postgres_url: str, postgres_cluster: PostgresCluster
) -> None:
    with psycopg.connect(postgres_url) as connection:
        assert connection.execute("SHOW listen_addresses").fetchone() == ("127.0.0.1",)
        socket_dirs = connection.execute("SHOW unix_socket_directories").fetchone()
    # 127.0.0.1 as /proc/net/tcp writes it: little-endian hex.
    loopback = socket.inet_aton("127.0.0.1")[::-1].hex().upper()
    assert listening_addresses(postgres_cluster.port) == {loopback}
    assert socket_dirs == (str(postgres_cluster.root),)


def test_writes_are_durable(postgres_url: str) -> None:
    with psycopg.connect(postgres_url) as connection:
        settings = {
            name: connection.execute(f"SHOW {name}").fetchone()
            for name in ("fsync", "synchronous_commit", "full_page_writes")
        }
    assert settings == {name: ("on",) for name in settings}
