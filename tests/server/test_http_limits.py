"""HTTP limits of a real server process: oversized heads, slow clients, aborts, overload, SIGTERM.

Raw sockets play the hostile clients (httpx would not send a malformed or stalled request).
"""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest

from activeface.process import ServerProcess, free_port
from activeface.samples import framed, load_photo, to_jpeg

pytestmark = pytest.mark.integration

TIMEOUT_S = 1.0


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, api_key: str) -> Iterator[ServerProcess]:
    env = {
        "ACTIVEFACE_API_KEY": api_key,
        "ACTIVEFACE_HEADER_TIMEOUT_S": str(TIMEOUT_S),
        "ACTIVEFACE_BODY_TIMEOUT_S": str(TIMEOUT_S),
        # Every image runs alone and none may wait: concurrent requests meet a full queue.
        "ACTIVEFACE_MAX_INFLIGHT_PIXELS": "1",
        "ACTIVEFACE_MAX_QUEUED_IMAGES": "0",
    }
    data_dir = tmp_path_factory.mktemp("limits")
    with ServerProcess(data_dir, extra_args=["--detector", "hog"], env=env) as running:
        yield running


def _connect(server: ServerProcess) -> socket.socket:
    return socket.create_connection((server.host, server.port), timeout=10)


def _read_response(sock: socket.socket) -> tuple[int, dict[str, str], bytes]:
    """Status, headers and body of the one response the server sends before it closes."""
    data = b""
    while chunk := sock.recv(65536):
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = dict(line.split(": ", 1) for line in lines[1:])
    return int(lines[0].split()[1]), {k.lower(): v for k, v in headers.items()}, body


def _assert_json_error(headers: dict[str, str], body: bytes, code: str) -> None:
    assert headers["content-type"] == "application/json"
    assert json.loads(body)["error"]["code"] == code


def test_a_1_mb_header_is_431_and_other_clients_are_not_held_up(server: ServerProcess) -> None:
    healthz_ms: list[float] = []
    stop = threading.Event()

    def probe() -> None:
        with httpx.Client(base_url=server.url) as client:
            while not stop.is_set():
                started = time.perf_counter()
                assert client.get("/healthz").status_code == 200
                healthz_ms.append((time.perf_counter() - started) * 1000)
                time.sleep(0.01)

    prober = threading.Thread(target=probe)
    prober.start()
    while len(healthz_ms) < 3:  # the other client is being served
        time.sleep(0.01)
    try:
        with _connect(server) as sock:
            started = time.perf_counter()
            sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * 1024 * 1024)
            status, headers, body = _read_response(sock)
            elapsed_s = time.perf_counter() - started
        time.sleep(0.1)
    finally:
        stop.set()
        prober.join()
    assert status == 431
    _assert_json_error(headers, body, "headers_too_large")
    assert elapsed_s <= 1.0, elapsed_s
    assert healthz_ms and max(healthz_ms) <= 100, max(healthz_ms)


def test_a_head_that_never_completes_is_408_after_the_timeout(server: ServerProcess) -> None:
    with _connect(server) as sock:
        started = time.monotonic()
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")  # ...and the blank line never
        status, headers, body = _read_response(sock)
        elapsed_s = time.monotonic() - started
    assert status == 408 and TIMEOUT_S * 0.9 <= elapsed_s < TIMEOUT_S + 2
    _assert_json_error(headers, body, "request_timeout")


def _key_line(api_key: str) -> bytes:
    return f"X-API-Key: {api_key}\r\n".encode()


def test_a_stalled_body_is_408_and_closed_after_the_timeout(
    server: ServerProcess, api_key: str
) -> None:
    with _connect(server) as sock:
        started = time.monotonic()
        sock.sendall(
            b"POST /v1/identify HTTP/1.1\r\nHost: x\r\nContent-Type: image/jpeg\r\n"
            + _key_line(api_key)
            + b"Content-Length: 100000\r\n\r\n"
            + b"\xff\xd8\xff"
            + b"\x00" * 100
        )
        status, headers, body = _read_response(sock)  # returns once the server closes
        elapsed_s = time.monotonic() - started
    assert status == 408 and TIMEOUT_S * 0.9 <= elapsed_s < TIMEOUT_S + 2
    _assert_json_error(headers, body, "request_timeout")


@pytest.mark.parametrize(
    "request_bytes",
    [
        b"POST /v1/identify HTTP/1.1\r\nHost: x\r\nContent-Length: ten\r\n\r\n",
        b"POST /v1/identify HTTP/1.1\r\nHost: x\r\nContent-Length: 5\r\nContent-Length: 6\r\n\r\n",
        b"GET /healthz HTTP/1.1\r\nBad Header\r\n\r\n",
        b"\x16\x03\x01\x00\xa5\x01\x00\x00\xa1\x03\x03",  # a TLS hello on the plain port
    ],
    ids=["bad-content-length", "two-content-lengths", "bad-header-line", "tls-hello"],
)
def test_malformed_requests_get_a_json_400(server: ServerProcess, request_bytes: bytes) -> None:
    with _connect(server) as sock:
        sock.sendall(request_bytes)
        status, headers, body = _read_response(sock)
    assert status == 400
    _assert_json_error(headers, body, "bad_request")


def _metric_lines(server: ServerProcess, api_key: str, name: str) -> list[str]:
    text = httpx.get(f"{server.url}/metrics", headers={"X-API-Key": api_key}).text
    return [line for line in text.splitlines() if line.startswith(name)]


def test_a_client_abort_mid_upload_is_no_5xx_and_no_traceback(
    server: ServerProcess, api_key: str
) -> None:
    with _connect(server) as sock:
        sock.sendall(
            b"POST /v1/identify HTTP/1.1\r\nHost: x\r\nContent-Type: image/jpeg\r\n"
            + _key_line(api_key)
            + b"Content-Length: 100000\r\n\r\n"
            + b"\xff\xd8\xff"
            + b"\x00" * 5000
        )
        time.sleep(0.3)  # the app is reading the body
    deadline = time.monotonic() + 5
    while not any(
        'status="499"' in line for line in _metric_lines(server, api_key, "activeface_http_req")
    ):
        assert time.monotonic() < deadline, "the abort was not counted"
        time.sleep(0.1)
    requests = _metric_lines(server, api_key, 'activeface_http_requests_total{method="POST"')
    assert not [line for line in requests if 'status="5' in line], requests
    assert "Traceback" not in server.log_path.read_text()


def test_when_the_queue_is_full_requests_get_503_with_retry_after(
    server: ServerProcess, api_key: str
) -> None:
    image = to_jpeg(framed(load_photo("grace_hopper"), 1600, 1200))

    def identify(_: int) -> httpx.Response:
        return httpx.post(
            f"{server.url}/v1/identify", content=image,
            headers={"Content-Type": "image/jpeg", "X-API-Key": api_key}, timeout=60,
        )  # fmt: skip

    with ThreadPoolExecutor(6) as pool:
        responses = list(pool.map(identify, range(6)))
    statuses = sorted(response.status_code for response in responses)
    assert set(statuses) == {200, 503}, statuses
    for response in responses:
        if response.status_code == 503:
            assert int(response.headers["retry-after"]) >= 1
            assert response.json()["error"]["code"] == "overloaded"
        else:
            assert len(response.json()["faces"]) == 1


def test_sigterm_with_event_streams_and_a_stalled_upload_exits_within_10_s(
    tmp_path: Path, api_key: str
) -> None:
    """Default shutdown settings: the streams and the upload are ended at once, not waited for."""
    server = ServerProcess(
        tmp_path / "data", port=free_port(), extra_args=["--detector", "hog"],
        env={"ACTIVEFACE_API_KEY": api_key},
    )  # fmt: skip
    opened = threading.Semaphore(0)

    def watch() -> None:  # a dashboard tab: the stream never ends by itself
        try:
            with httpx.stream(
                "GET", f"{server.url}/v1/telemetry/stream", headers={"X-API-Key": api_key},
                timeout=30,
            ) as response:  # fmt: skip
                opened.release()
                for _ in response.iter_lines():
                    pass
        except httpx.HTTPError:
            pass  # closed by the server as it shut down

    with server:
        streams = [threading.Thread(target=watch, daemon=True) for _ in range(3)]
        for stream in streams:
            stream.start()
        for _ in streams:
            assert opened.acquire(timeout=30)
        with _connect(server) as upload:
            upload.sendall(
                b"POST /v1/identify HTTP/1.1\r\nHost: x\r\nContent-Type: image/jpeg\r\n"
                + _key_line(api_key)
                + b"Content-Length: 100000\r\n\r\n"
                + b"\xff\xd8\xff"
            )
            time.sleep(0.3)
            started = time.monotonic()
            server.stop(grace_s=30)
            elapsed_s = time.monotonic() - started
    assert elapsed_s <= 10, elapsed_s
    assert server.returncode in (0, -15)  # it exited by itself, not killed
    for stream in streams:
        stream.join(timeout=5)
        assert not stream.is_alive()
