"""The PostgreSQL fixtures (tests/conftest.py, tests/postgres.py): a real private server, a fresh
database per test, loopback only, durable writes."""

from __future__ import annotations

import socket
from pathlib import Path

import psycopg
import pytest
from postgres import PostgresCluster

pytestmark = pytest.mark.integration


def dbname(url: str) -> str:
    return url.rsplit("/", 1)[1]


def test_database_accepts_a_connection(postgres_url: str) -> None:
    with psycopg.connect(postgres_url) as connection:
        row = connection.execute("SELECT current_database(), current_setting('server_encoding')")
        assert row.fetchone() == (dbname(postgres_url), "UTF8")


def database_names(cluster: PostgresCluster) -> set[str]:
    with psycopg.connect(cluster.url("postgres")) as connection:
        return {row[0] for row in connection.execute("SELECT datname FROM pg_database")}


def test_table_stays_in_its_database(postgres_url: str, postgres_cluster: PostgresCluster) -> None:
    with psycopg.connect(postgres_url) as connection:
        connection.execute("CREATE TABLE faces (name text)")
        connection.execute("INSERT INTO faces VALUES ('hopper')")
    with postgres_cluster.fresh_database() as other_url:
        assert dbname(other_url) != dbname(postgres_url)
        with psycopg.connect(other_url) as connection:
            assert connection.execute("SELECT to_regclass('faces')").fetchone() == (None,)


def test_each_database_is_new_and_dropped_after_its_test(postgres_cluster: PostgresCluster) -> None:
    # The fixture's own context manager, entered twice in turn as two tests would.
    with postgres_cluster.fresh_database() as first_url:
        with psycopg.connect(first_url) as connection:
            connection.execute("CREATE TABLE faces (name text)")
        assert dbname(first_url) in database_names(postgres_cluster)
    assert dbname(first_url) not in database_names(postgres_cluster)
    with postgres_cluster.fresh_database() as second_url:
        assert dbname(second_url) != dbname(first_url)
        with psycopg.connect(second_url) as connection:
            assert connection.execute("SELECT to_regclass('faces')").fetchone() == (None,)
    assert dbname(second_url) not in database_names(postgres_cluster)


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
