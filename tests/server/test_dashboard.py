"""The dashboard on a real server: telemetry in, snapshots and SSE out, each with the scope it
needs; the browser's way in (a link token exchanged for a session cookie); and keys added,
rotated and revoked with ``activeface keys`` while the server runs."""

from __future__ import annotations

import base64
import contextlib
import io
import json
import time
from collections.abc import Iterator

import httpx
import numpy as np
import pytest
from PIL import Image

from activeface.cli import main
from activeface.process import ServerProcess

pytestmark = [
    pytest.mark.integration,
    pytest.mark.parametrize("server", [("onnx", "mmod")], indirect=True),
]


def _keys(server: ServerProcess, *args: str) -> str:
    """``activeface keys ARGS`` on the running server's keys file; what it printed."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["keys", *args, "--data-dir", str(server.data_dir)]) == 0
    return out.getvalue().strip()


@pytest.fixture(scope="module")
def view(server: ServerProcess) -> dict[str, str]:
    """A ground station's key (scope view)."""
    return {"X-API-Key": _keys(server, "add", "--name", "dash-view", "--scope", "view")}


@pytest.fixture(scope="module")
def edge(server: ServerProcess) -> dict[str, str]:
    """An edge's key (scope recognize)."""
    return {"X-API-Key": _keys(server, "add", "--name", "dash-edge", "--scope", "recognize")}


def _jpeg_b64(width: int = 40, height: int = 30) -> str:
    buffer = io.BytesIO()
    pixels = np.random.default_rng(0).integers(0, 255, (height, width, 3), dtype=np.uint8)
    Image.fromarray(pixels).save(buffer, format="JPEG")
    return base64.b64encode(buffer.getvalue()).decode()


def _batch(drone: str, first_frame: int, **extra: object) -> dict[str, object]:
    now = time.time()
    return {
        "drone": drone,
        "commands": [
            {
                "stamp_s": now,
                "frame_id": first_frame,
                "action": "forward",
                "policy_ms": 0.7,
                "frame_to_cmd_ms": 2.5,
            },
            {
                "stamp_s": now,
                "frame_id": first_frame + 1,
                "action": "stay",
                "policy_ms": 0.8,
                "frame_to_cmd_ms": 2.9,
            },
        ],
        "recognitions": [
            {
                "stamp_s": now,
                "frame_id": first_frame + 1,
                "identity": "alice",
                "confidence": 0.61,
                "round_trip_ms": 420.0,
            },
        ],
        **extra,
    }


def test_posted_telemetry_shows_in_snapshots_and_the_frame(
    server: ServerProcess, view: dict[str, str], edge: dict[str, str]
) -> None:
    url = f"{server.url}/v1/telemetry"
    before = httpx.get(url, headers=view).json()["seq"]
    response = httpx.post(
        url, json=_batch("d-snap", 10, frame_jpeg_b64=_jpeg_b64(), frame_id=11), headers=edge
    )
    assert response.status_code == 204, response.text
    snapshot = httpx.get(url, params={"after": before}, headers=view).json()
    assert snapshot["series"]["policy_ms"]["value"] == [0.7, 0.8]
    assert snapshot["series"]["frame_to_cmd_ms"]["value"] == [2.5, 2.9]
    assert snapshot["series"]["recognition_ms"]["value"] == [420.0]
    assert snapshot["drones"]["d-snap"] == 2
    assert snapshot["last_action"] == "stay"
    assert snapshot["last_recognition"]["identity"] == "alice"
    frame = httpx.get(f"{url}/frame.jpg", headers=view)
    assert frame.headers["content-type"] == "image/jpeg"
    assert Image.open(io.BytesIO(frame.content)).size == (40, 30)
    # Asking after the latest seq returns no old points.
    latest = httpx.get(url, params={"after": snapshot["seq"]}, headers=view).json()
    assert latest["series"] == {}


def _error_code(response: httpx.Response) -> tuple[int, str]:
    return response.status_code, response.json()["error"]["code"]


def test_telemetry_needs_the_right_key_and_a_valid_body(
    server: ServerProcess, view: dict[str, str], edge: dict[str, str]
) -> None:
    url = f"{server.url}/v1/telemetry"
    assert _error_code(httpx.post(url, json=_batch("d1", 0))) == (401, "missing_api_key")
    wrong = httpx.post(url, json=_batch("d1", 0), headers={"X-API-Key": "wrong"})
    assert _error_code(wrong) == (403, "wrong_api_key")
    # The ground station reads, the edge writes; neither does the other's part.
    by_viewer = httpx.post(url, json=_batch("d1", 0), headers=view)
    assert _error_code(by_viewer) == (403, "insufficient_scope")
    for path in ("", "/frame.jpg", "/stream"):
        assert _error_code(httpx.get(url + path, headers=edge)) == (403, "insufficient_scope")
        assert _error_code(httpx.get(url + path)) == (401, "missing_api_key")
    cases = [
        _batch("d1", 0, frame_jpeg_b64="not base64!"),
        _batch("d1", 0, frame_jpeg_b64=base64.b64encode(b"\x89PNG not a jpeg").decode()),
        _batch("bad/drone", 0),
        {
            **_batch("d1", 0),
            "commands": [
                {"stamp_s": 1, "frame_id": -1, "action": "x", "policy_ms": 1, "frame_to_cmd_ms": 1}
            ],
        },
    ]
    before = httpx.get(url, headers=view).json()["seq"]
    for body in cases:
        response = httpx.post(url, json=body, headers=edge)
        assert response.status_code == 422, (body, response.text)
        assert set(response.json()["error"]) >= {"code", "message"}
    invalid_json = httpx.post(
        url, content=b"{", headers={**edge, "Content-Type": "application/json"}
    )
    assert invalid_json.status_code == 422
    assert httpx.get(url, headers=view).json()["seq"] == before  # nothing rejected was kept


def test_identify_adds_server_stage_timings(
    server: ServerProcess, hopper_jpeg: bytes, view: dict[str, str], edge: dict[str, str]
) -> None:
    url = f"{server.url}/v1/telemetry"
    before = httpx.get(url, headers=view).json()["seq"]
    httpx.post(
        f"{server.url}/v1/identify",
        content=hopper_jpeg,
        headers={**edge, "Content-Type": "image/jpeg"},
        timeout=60,
    ).raise_for_status()
    series = httpx.get(url, params={"after": before}, headers=view).json()["series"]
    assert {"server_decode_ms", "server_detect_ms", "server_embed_ms", "server_match_ms"} <= set(
        series
    )
    assert series["server_detect_ms"]["value"][0] > 0


@contextlib.contextmanager
def _browser(server: ServerProcess, key: dict[str, str]) -> Iterator[httpx.Client]:
    """A client holding a dashboard session: a link made with ``key``, opened once."""
    link = httpx.post(f"{server.url}/v1/dashboard/tokens", headers=key)
    assert link.status_code == 201, link.text
    with httpx.Client(base_url=server.url, timeout=10, follow_redirects=True) as browser:
        opened = browser.get(link.json()["path"])  # follows the redirect, keeps the cookie
        assert opened.status_code == 200 and str(opened.url) == f"{server.url}/dashboard"
        assert [r.status_code for r in opened.history] == [303]
        yield browser


def test_the_stream_sends_what_is_new_as_server_sent_events(
    server: ServerProcess, view: dict[str, str], edge: dict[str, str]
) -> None:
    url = f"{server.url}/v1/telemetry"
    with _browser(server, view) as browser:
        start = browser.get("/v1/telemetry").json()["seq"]
        with browser.stream("GET", "/v1/telemetry/stream", params={"after": start}) as stream:
            lines = stream.iter_lines()
            first = json.loads(next(line for line in lines if line.startswith("data: "))[6:])
            assert first["seq"] == start and first["series"] == {}
            httpx.post(url, json=_batch("d-sse", 5), headers=edge)
            update = json.loads(next(line for line in lines if line.startswith("data: "))[6:])
    assert update["series"]["policy_ms"]["value"] == [0.7, 0.8]
    assert update["drones"]["d-sse"] == 2


def test_the_page_opens_from_a_link_holds_no_key_and_is_served_locally(
    server: ServerProcess, view: dict[str, str], api_key: str
) -> None:
    assert _error_code(httpx.get(f"{server.url}/dashboard")) == (401, "missing_api_key")
    with _browser(server, view) as browser:
        page = browser.get("/dashboard")
        assert page.status_code == 200 and "text/html" in page.headers["content-type"]
        assert "/dashboard/dashboard.js" in page.text
        assert "http://" not in page.text and "https://" not in page.text  # no CDN
        assert view["X-API-Key"] not in page.text and api_key not in page.text
        script = browser.get("/dashboard/dashboard.js")
        assert script.status_code == 200 and "EventSource" in script.text
        assert "X-API-Key" not in script.text  # the script sends no key: the cookie does


def test_keys_rotated_and_revoked_on_a_running_server_count_at_once(
    server: ServerProcess,
) -> None:
    url = f"{server.url}/v1/telemetry"
    first = {"X-API-Key": _keys(server, "add", "--name", "rotating", "--scope", "view")}
    assert httpx.get(url, headers=first).status_code == 200
    with _browser(server, first) as browser:
        second = {"X-API-Key": _keys(server, "rotate", "rotating")}
        assert httpx.get(url, headers=second).status_code == 200  # at once: no restart, no wait
        assert _error_code(httpx.get(url, headers=first)) == (403, "wrong_api_key")
        # The session that the old key opened ended with it.
        assert _error_code(browser.get("/v1/telemetry")) == (403, "wrong_token")
    _keys(server, "revoke", "rotating")
    assert _error_code(httpx.get(url, headers=second)) == (403, "wrong_api_key")
    listed = json.loads(_keys(server, "list", "--json"))["keys"]
    assert "rotating" not in {row["name"] for row in listed}
