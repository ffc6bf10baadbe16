"""Fixtures shared by the server tests; each module picks its own ``server`` process."""

from __future__ import annotations

from collections.abc import Iterator

import httpx
import pytest

from activeface.process import ServerProcess


@pytest.fixture(scope="module")
def auth(api_key: str) -> dict[str, str]:
    return {"X-API-Key": api_key}


@pytest.fixture(scope="module")
def http(server: ServerProcess, auth: dict[str, str]) -> Iterator[httpx.Client]:
    """A client of ``server`` that sends its admin key (a request's own X-API-Key wins)."""
    with httpx.Client(base_url=server.url, timeout=120.0, headers=auth) as client:
        yield client


@pytest.fixture(scope="module")
def anonymous(server: ServerProcess) -> Iterator[httpx.Client]:
    """A client of ``server`` without a key."""
    with httpx.Client(base_url=server.url, timeout=120.0) as client:
        yield client


@pytest.fixture(scope="module")
def hopper_id(auth: dict[str, str], http: httpx.Client, hopper_jpeg: bytes) -> str:
    """Grace Hopper enrolled from one photo; her identity id."""
    response = http.post(
        "/v1/identities",
        data={"name": "grace_hopper"},
        files=[("images", ("hopper.jpg", hopper_jpeg, "image/jpeg"))],
        headers=auth,
    )
    assert response.status_code == 201, response.text
    body = response.json()
    assert body["name"] == "grace_hopper" and body["num_images"] == 1
    return str(body["id"])
