"""Readiness while models load, and a failed load, with a fake backend (the app is under test)."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from activeface.server.app import create_app
from activeface.server.recognizer import DlibBackend, FaceBackend
from activeface.server.settings import ServerSettings

pytestmark = pytest.mark.slow


def _settings(tmp_path: Path) -> ServerSettings:
    return ServerSettings(data_dir=tmp_path, api_key="k")


def test_readyz_is_503_until_the_models_are_loaded(tmp_path: Path) -> None:
    release = threading.Event()

    def slow_factory() -> FaceBackend:
        release.wait(timeout=30)
        return DlibBackend(detector="hog")

    with TestClient(create_app(_settings(tmp_path), slow_factory)) as client:
        response = client.get("/readyz")
        assert response.status_code == 503
        assert response.json()["error"]["code"] == "not_ready"
        identify = client.post("/v1/identify", content=b"x", headers={"X-API-Key": "k"})
        assert identify.status_code == 503
        assert client.get("/healthz").status_code == 200
        release.set()
        for _ in range(300):
            if client.get("/readyz").status_code == 200:
                break
            threading.Event().wait(0.1)
        assert client.get("/readyz").json()["status"] == "ready"


def test_a_failed_model_load_keeps_the_service_unready(tmp_path: Path) -> None:
    def broken_factory() -> FaceBackend:
        raise RuntimeError("fake: model file missing")

    with TestClient(create_app(_settings(tmp_path), broken_factory)) as client:
        for _ in range(50):
            body = client.get("/readyz").json()
            if "failed" in body["error"]["message"]:
                break
            threading.Event().wait(0.05)
        assert body["error"] == {
            "code": "not_ready",
            "message": "the recognition models failed to load",
        }


@pytest.mark.parametrize("origin_allowed", [False, True])
def test_cors_is_closed_unless_configured(tmp_path: Path, origin_allowed: bool) -> None:
    origins = ["https://ops.example"] if origin_allowed else []
    settings = ServerSettings(data_dir=tmp_path, api_key="k", cors_origins=origins)
    with TestClient(create_app(settings, lambda: DlibBackend(detector="hog"))) as client:
        response = client.get("/healthz", headers={"Origin": "https://ops.example"})
        allowed = response.headers.get("access-control-allow-origin")
        assert allowed == ("https://ops.example" if origin_allowed else None)
