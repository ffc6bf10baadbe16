"""The dashboard's data path on a real server: telemetry in, snapshots and SSE out."""

from __future__ import annotations

import base64
import io
import json
import time

import httpx
import numpy as np
import pytest
from PIL import Image

from activeface.process import ServerProcess

pytestmark = [
    pytest.mark.integration,
    pytest.mark.parametrize("server", [("onnx", "mmod")], indirect=True),
]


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
    server: ServerProcess, api_key: str
) -> None:
    before = httpx.get(f"{server.url}/v1/telemetry").json()["seq"]
    response = httpx.post(
        f"{server.url}/v1/telemetry",
        json=_batch("d-snap", 10, frame_jpeg_b64=_jpeg_b64(), frame_id=11),
        headers={"X-API-Key": api_key},
    )
    assert response.status_code == 204, response.text
    snapshot = httpx.get(f"{server.url}/v1/telemetry", params={"after": before}).json()
    assert snapshot["series"]["policy_ms"]["value"] == [0.7, 0.8]
    assert snapshot["series"]["frame_to_cmd_ms"]["value"] == [2.5, 2.9]
    assert snapshot["series"]["recognition_ms"]["value"] == [420.0]
    assert snapshot["drones"]["d-snap"] == 2
    assert snapshot["last_action"] == "stay"
    assert snapshot["last_recognition"]["identity"] == "alice"
    frame = httpx.get(f"{server.url}/v1/telemetry/frame.jpg")
    assert frame.headers["content-type"] == "image/jpeg"
    assert Image.open(io.BytesIO(frame.content)).size == (40, 30)
    # Asking after the latest seq returns no old points.
    assert (
        httpx.get(f"{server.url}/v1/telemetry", params={"after": snapshot["seq"]}).json()["series"]
        == {}
    )


def test_telemetry_needs_the_key_and_a_valid_body(server: ServerProcess, api_key: str) -> None:
    url = f"{server.url}/v1/telemetry"
    assert httpx.post(url, json=_batch("d1", 0)).status_code == 401
    assert httpx.post(url, json=_batch("d1", 0), headers={"X-API-Key": "wrong"}).status_code == 403
    key = {"X-API-Key": api_key}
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
    before = httpx.get(url).json()["seq"]
    for body in cases:
        response = httpx.post(url, json=body, headers=key)
        assert response.status_code == 422, (body, response.text)
        assert set(response.json()["error"]) >= {"code", "message"}
    invalid_json = httpx.post(
        url, content=b"{", headers={**key, "Content-Type": "application/json"}
    )
    assert invalid_json.status_code == 422
    assert httpx.get(url).json()["seq"] == before  # nothing rejected was kept


def test_identify_adds_server_stage_timings(server: ServerProcess, hopper_jpeg: bytes) -> None:
    before = httpx.get(f"{server.url}/v1/telemetry").json()["seq"]
    httpx.post(
        f"{server.url}/v1/identify",
        content=hopper_jpeg,
        headers={"Content-Type": "image/jpeg"},
        timeout=60,
    ).raise_for_status()
    series = httpx.get(f"{server.url}/v1/telemetry", params={"after": before}).json()["series"]
    assert {"server_decode_ms", "server_detect_ms", "server_embed_ms", "server_match_ms"} <= set(
        series
    )
    assert series["server_detect_ms"]["value"][0] > 0


def test_the_stream_sends_what_is_new_as_server_sent_events(
    server: ServerProcess, api_key: str
) -> None:
    url = f"{server.url}/v1/telemetry"
    start = httpx.get(url).json()["seq"]
    with httpx.stream("GET", f"{url}/stream", params={"after": start}, timeout=10) as stream:
        lines = stream.iter_lines()
        first = json.loads(next(line for line in lines if line.startswith("data: "))[6:])
        assert first["seq"] == start and first["series"] == {}
        httpx.post(url, json=_batch("d-sse", 5), headers={"X-API-Key": api_key})
        update = json.loads(next(line for line in lines if line.startswith("data: "))[6:])
    assert update["series"]["policy_ms"]["value"] == [0.7, 0.8]
    assert update["drones"]["d-sse"] == 2


def test_the_dashboard_page_and_script_are_served_locally(server: ServerProcess) -> None:
    page = httpx.get(f"{server.url}/dashboard")
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    assert "/dashboard/dashboard.js" in page.text
    assert "http://" not in page.text and "https://" not in page.text  # no CDN
    script = httpx.get(f"{server.url}/dashboard/dashboard.js")
    assert script.status_code == 200 and "EventSource" in script.text
