"""The typed client: real calls against the server, plus retry rules on a fake transport."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest

from activeface.client.http import RecognitionClient, ServiceError, ServiceUnavailable
from activeface.process import ServerProcess, free_port
from activeface.samples import load_photo, to_array, variant

pytestmark = pytest.mark.integration


def test_client_round_trip_against_the_real_server(server: ServerProcess, api_key: str) -> None:
    with RecognitionClient(server.url, api_key=api_key, timeout_s=60) as client:
        assert client.ready().status == "ready"
        identity = client.enroll("client_hopper", [to_array(load_photo("grace_hopper"))])
        try:
            assert client.get_identity(identity.id).num_images == 1
            assert identity.id in {i.id for i in client.list_identities()}
            result = client.identify(to_array(variant(load_photo("grace_hopper"))))
            assert result.faces[0].identity in {"client_hopper", "grace_hopper"}
        finally:
            client.delete_identity(identity.id)
        with pytest.raises(ServiceError) as raised:
            client.get_identity(identity.id)
        assert raised.value.status == 404 and raised.value.code == "identity_not_found"


def test_client_without_key_gets_a_typed_401(server: ServerProcess) -> None:
    with RecognitionClient(server.url) as client, pytest.raises(ServiceError) as raised:
        client.enroll("nobody", [to_array(load_photo("grace_hopper"))])
    assert raised.value.status == 401 and raised.value.code == "missing_api_key"


def test_connection_refused_is_retried_then_reported() -> None:
    client = RecognitionClient(f"http://127.0.0.1:{free_port()}", retries=2, backoff_s=0.01)
    with pytest.raises(ServiceUnavailable, match="3 tries"):
        client.list_identities()


def test_retryable_statuses_are_retried_until_success() -> None:
    answers = [503, 502, 200]
    seen: list[int] = []

    def fake_server(request: httpx.Request) -> httpx.Response:
        status = answers[len(seen)]
        seen.append(status)
        return httpx.Response(
            status,
            json={"identities": [], "next_cursor": None, "total": 0}
            if status == 200
            else {"error": {"code": "x", "message": "busy"}},
        )

    client = RecognitionClient(
        "http://fake", retries=3, backoff_s=0.0, transport=httpx.MockTransport(fake_server)
    )
    assert client.list_identities() == []
    assert seen == [503, 502, 200]


def test_client_errors_are_not_retried() -> None:
    calls: list[httpx.Request] = []

    def fake_server(request: httpx.Request) -> httpx.Response:
        calls.append(request)
        return httpx.Response(422, json={"error": {"code": "undecodable_image", "message": "bad"}})

    client = RecognitionClient("http://fake", transport=httpx.MockTransport(fake_server))
    with pytest.raises(ServiceError) as raised:
        client.identify(b"\xff\xd8\xffnot-really")
    assert raised.value.code == "undecodable_image"
    assert len(calls) == 1


@pytest.mark.parametrize(
    ("command", "tries"),
    [(["identify", "IMAGE"], 4), (["gallery", "list"], 4), (["gallery", "delete", "x"], 1),
     (["gallery", "enroll", "someone", "IMAGE"], 1)],
    ids=["identify", "gallery list", "gallery delete", "gallery enroll"],
)  # fmt: skip
def test_timeout_s_ends_each_request_a_silent_service_never_answers(
    command: list[str], tries: int, tmp_path: Path
) -> None:
    """``--timeout-s 1`` against a service that takes the connection and never answers: each
    try ends after 1 s; reads are retried (3 times, with backoff), writes are not (an
    enrolment or deletion may have been applied); then one line and exit 2."""
    import os
    import subprocess
    import time

    from silent_server import SilentServer

    from activeface.process import python_argv
    from activeface.samples import to_jpeg

    image = tmp_path / "face.jpg"
    image.write_bytes(to_jpeg(load_photo("grace_hopper")))
    args = [str(image) if word == "IMAGE" else word for word in command]
    with SilentServer() as silent:
        started = time.monotonic()
        done = subprocess.run(
            python_argv("-m", "activeface", *args, "--server", silent.url, "--timeout-s", "1"),
            capture_output=True, text=True, timeout=120,
            env={**os.environ, "ACTIVEFACE_API_KEY": "a-key"},
        )  # fmt: skip
        elapsed_s = time.monotonic() - started
        connections = silent.connections
    assert done.returncode == 2, done.stderr
    (line,) = done.stderr.splitlines()
    assert line.startswith("activeface: error:") and "ReadTimeout" in line, line
    assert connections == tries
    backoff_s = sum(0.2 * 2**i for i in range(tries - 1))  # RecognitionClient's defaults
    # At least the timeouts and back-offs; the process's start on a busy machine may add tens.
    assert tries * 1.0 + backoff_s <= elapsed_s < tries * 1.0 + backoff_s + 30, elapsed_s
