"""The gallery outlives the server process: a clean restart and a kill -9 after an enrollment."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import httpx

from activeface.process import ServerProcess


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
        listed = httpx.get(f"{second.url}/v1/identities").json()
        assert [(i["name"], i["num_images"]) for i in listed] == [("grace_hopper", 1)]
        face = httpx.post(
            f"{second.url}/v1/identify",
            content=hopper_variant_jpeg,
            headers={"Content-Type": "image/jpeg"},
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
