"""The gallery outlives the server process: a clean restart and a kill -9 after an enrollment."""

from __future__ import annotations

import os
import sqlite3
import subprocess
from pathlib import Path

import httpx
import pytest

from activeface.process import ServerProcess, free_port, python_argv
from activeface.server.data_dir_lock import DataDirLock, DataDirLocked

pytestmark = pytest.mark.integration


def _server(data_dir: Path, api_key: str) -> ServerProcess:
    return ServerProcess(
        data_dir, extra_args=["--detector", "hog"], env={"ACTIVEFACE_API_KEY": api_key}
    )


def test_acknowledged_enrollment_survives_kill_and_restart(
    tmp_path: Path, api_key: str, hopper_jpeg: bytes, hopper_variant_jpeg: bytes
) -> None:
    first = _server(tmp_path, api_key).start()
    try:
        response = httpx.post(
            f"{first.url}/v1/identities",
            data={"name": "grace_hopper"},
            files=[("images", ("h.jpg", hopper_jpeg, "image/jpeg"))],
            headers={"X-API-Key": api_key},
            timeout=60,
        )
        assert response.status_code == 201
    finally:
        first.kill()  # SIGKILL right after the acknowledgement: no shutdown hooks run

    db = sqlite3.connect(tmp_path / "gallery.sqlite3")
    assert db.execute("PRAGMA integrity_check").fetchone() == ("ok",)
    db.close()

    with _server(tmp_path, api_key) as second:
        page = httpx.get(f"{second.url}/v1/identities", headers={"X-API-Key": api_key}).json()
        listed = page["identities"]
        assert [(i["name"], i["num_images"]) for i in listed] == [("grace_hopper", 1)]
        face = httpx.post(
            f"{second.url}/v1/identify",
            content=hopper_variant_jpeg,
            headers={"Content-Type": "image/jpeg", "X-API-Key": api_key},
            timeout=60,
        ).json()["faces"][0]
        assert face["identity"] == "grace_hopper"


def test_generated_key_is_private_and_never_logged(tmp_path: Path) -> None:
    with ServerProcess(tmp_path, extra_args=["--detector", "hog"], env={"ACTIVEFACE_API_KEY": ""}):
        key_file = tmp_path / "api_key"
        assert key_file.stat().st_mode & 0o777 == 0o600
        key = key_file.read_text().strip()
        assert len(key) >= 32
    log = (tmp_path / "server.log").read_text()
    assert str(key_file) in log
    assert key not in log


def test_second_server_on_the_same_data_dir_exits_2_naming_the_holder(
    tmp_path: Path, api_key: str
) -> None:
    first = _server(tmp_path, api_key).start()
    try:
        lock_file = tmp_path / "server.lock"
        assert lock_file.read_text().strip() == str(first.pid)
        second = subprocess.run(
            python_argv("-m", "activeface", "server", "--detector", "hog",
                        "--port", str(free_port()), "--data-dir", str(tmp_path)),
            env={**_env_without_activeface(), "ACTIVEFACE_API_KEY": api_key},
            capture_output=True,
            text=True,
            timeout=60,
        )  # fmt: skip
        assert second.returncode == 2, (second.returncode, second.stderr)
        lines = second.stderr.splitlines()
        assert len(lines) == 1, second.stderr
        assert lines[0].startswith("activeface: error: ")
        assert f"pid {first.pid}" in lines[0] and str(tmp_path) in lines[0]
        assert "Traceback" not in second.stderr and second.stdout == ""
        # The first server is untouched: it answers, and its lock file still names it.
        assert first.returncode is None
        assert httpx.get(f"{first.url}/healthz", timeout=10).json() == {"status": "ok"}
        assert httpx.get(f"{first.url}/readyz", timeout=10).status_code == 200
        assert lock_file.read_text().strip() == str(first.pid)
        with pytest.raises(DataDirLocked) as locked:
            DataDirLock(tmp_path).acquire()
        assert locked.value.pid == first.pid
    finally:
        first.kill()  # SIGKILL: no shutdown code runs, the kernel still releases the lock

    with DataDirLock(tmp_path) as lock:
        assert lock.path.read_text().strip() == str(os.getpid())
    assert lock.path.read_text() == ""


def _env_without_activeface() -> dict[str, str]:
    """This environment without ACTIVEFACE_* variables that could point elsewhere."""
    return {k: v for k, v in os.environ.items() if not k.startswith("ACTIVEFACE_")}
