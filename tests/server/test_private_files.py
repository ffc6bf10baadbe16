"""Private by default: a real server process on a fresh data dir makes it 0700 and every file in
it 0600 (the gallery, its WAL and SHM, the keys file and its lock, the admin key, the server
lock) under the umasks 022 and 000 alike; it refuses to start, in one line with exit 2, on a
keys file or admin key file that group or others may write; and a PostgreSQL password never
reaches its log."""

from __future__ import annotations

import stat
import subprocess
from pathlib import Path

import httpx
import pytest

from activeface.process import ChildProcess, ServerProcess, free_port, python_argv
from activeface.samples import load_photo, to_jpeg

pytestmark = pytest.mark.integration


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.mark.parametrize("umask", [0o022, 0o000], ids=["umask-022", "umask-000"])
def test_a_fresh_data_dir_is_0700_and_every_file_in_it_0600(tmp_path: Path, umask: int) -> None:
    data_dir = tmp_path / "fresh" / "data"  # neither folder exists: the server makes both
    server = ServerProcess(
        data_dir,
        extra_args=["--detector", "hog"],
        env={"ACTIVEFACE_API_KEY": ""},  # the server generates data_dir/api_key
        log_path=tmp_path / "server.log",
        umask=umask,
    )
    with server:
        key = (data_dir / "api_key").read_text().strip()
        enrolled = httpx.post(
            f"{server.url}/v1/identities",
            data={"name": "grace"},
            files=[("images", ("grace.jpg", to_jpeg(load_photo("grace_hopper")), "image/jpeg"))],
            headers={"X-API-Key": key},
            timeout=120,
        )
        assert enrolled.status_code == 201, enrolled.text
        keys = ChildProcess(
            ["keys", "add", "--name", "drone-1", "--scope", "recognize",
             "--data-dir", str(data_dir)],
            tmp_path / "keys.log", umask=umask,
        )  # fmt: skip
        with keys:
            assert keys.wait(timeout_s=60) == 0
        files = sorted(p for p in data_dir.rglob("*"))
        modes = {p.name: oct(_mode(p)) for p in files}
    names = set(modes)
    # The gallery with its WAL and SHM open, both key files, and both locks.
    assert {"gallery.sqlite3", "gallery.sqlite3-wal", "gallery.sqlite3-shm", "api_key",
            "keys.json", "keys.json.lock", "server.lock"} <= names, names  # fmt: skip
    assert oct(_mode(data_dir)) == oct(0o700) and oct(_mode(data_dir.parent)) == oct(0o700)
    assert all(p.is_file() for p in files), modes  # no folder in it
    assert modes == dict.fromkeys(names, oct(0o600)), modes
    # After the server exits, what stays is still private.
    assert {oct(_mode(p)) for p in data_dir.iterdir()} == {oct(0o600)}


def _start_refused(data_dir: Path, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    import os

    return subprocess.run(
        python_argv("-m", "activeface", "server", "--data-dir", str(data_dir),
                    "--port", str(free_port()), "--detector", "hog"),
        capture_output=True, text=True, timeout=120,
        env={**os.environ, "ACTIVEFACE_LOG_LEVEL": "warning", **env},
    )  # fmt: skip


def _error_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("activeface: error:")]


@pytest.mark.parametrize("name", ["keys.json", "api_key"])
def test_a_secret_others_may_write_stops_the_server_in_one_line(tmp_path: Path, name: str) -> None:
    from activeface.server.keys import KeysFile

    data_dir = tmp_path / "data"
    data_dir.mkdir(mode=0o700)
    secret = data_dir / name
    secret.write_text(KeysFile.new().to_json() if name == "keys.json" else "a-planted-key\n")
    secret.chmod(0o666)
    env = {"ACTIVEFACE_API_KEY": "" if name == "api_key" else "an-env-key-1234567890"}
    done = _start_refused(data_dir, env)
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr
    (line,) = _error_lines(done.stderr)
    assert str(secret) in line and "writable by group or others" in line and "0666" in line
    assert "chmod 600" in line
    assert _mode(secret) == 0o666  # left as it is: the owner decides
    # Made private by its owner, the same server starts.
    secret.chmod(0o600)
    with ServerProcess(data_dir, extra_args=["--detector", "hog"], env=env,
                       log_path=tmp_path / "server.log"):  # fmt: skip
        pass


def test_a_postgresql_password_never_reaches_the_log_or_the_error(tmp_path: Path) -> None:
    password = "s3cr3t-Pa55word"
    closed = f"postgresql://activeface:{password}@127.0.0.1:{free_port()}/gallery"
    done = _start_refused(
        tmp_path / "data",
        {"ACTIVEFACE_API_KEY": "an-env-key-1234567890", "ACTIVEFACE_GALLERY": closed,
         "ACTIVEFACE_LOG_LEVEL": "debug"},
    )  # fmt: skip
    assert done.returncode == 2, done.stderr
    (line,) = _error_lines(done.stderr)
    assert "postgresql://activeface@127.0.0.1" in line
    assert password not in done.stderr + done.stdout


def test_a_running_server_on_postgresql_logs_no_password(tmp_path: Path, postgres_url: str) -> None:
    # Trusted local connections (tests/postgres.py): the password is sent and ignored.
    password = "an0ther-s3cr3t"
    user, _, rest = postgres_url.removeprefix("postgresql://").partition("@")
    url = f"postgresql://{user}:{password}@{rest}"
    log_path = tmp_path / "server.log"
    with ServerProcess(
        tmp_path / "data", extra_args=["--detector", "hog", "--log-level", "debug"],
        env={"ACTIVEFACE_API_KEY": "an-env-key-1234567890", "ACTIVEFACE_GALLERY": url},
        log_path=log_path,
    ):  # fmt: skip
        pass
    log = log_path.read_text()
    assert "gallery" in log and password not in log
