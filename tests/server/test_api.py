"""The HTTP API over a real socket against a real server process with the real dlib models."""

from __future__ import annotations

import io
import json
import re
import unicodedata
from typing import Any

import httpx
import pytest
from PIL import Image
from prometheus_checks import check_exposition

pytestmark = pytest.mark.integration


def _png(width: int, height: int, color: tuple[int, int, int] = (120, 120, 120)) -> bytes:
    buffer = io.BytesIO()
    Image.new("RGB", (width, height), color).save(buffer, format="PNG")
    return buffer.getvalue()


def _assert_error(response: httpx.Response, status: int, code: str) -> dict[str, object]:
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith("application/json")
    body = response.json()
    assert body["error"]["code"] == code
    assert isinstance(body["error"]["message"], str) and body["error"]["message"]
    assert "Traceback" not in response.text
    return dict(body["error"])


def test_health_and_readiness(http: httpx.Client) -> None:
    assert http.get("/healthz").json() == {"status": "ok"}
    ready = http.get("/readyz").json()
    assert ready["status"] == "ready"
    assert ready["model"] == "dlib_face_recognition_resnet_model_v1"
    assert (ready["backend"], ready["detector"]) in {("onnx", "mmod"), ("dlib", "hog")}


def test_enrolled_person_is_identified_from_another_image(
    http: httpx.Client, hopper_id: str, hopper_variant_jpeg: bytes
) -> None:
    response = http.post(
        "/v1/identify", content=hopper_variant_jpeg, headers={"Content-Type": "image/jpeg"}
    )
    assert response.status_code == 200
    body = response.json()
    face = body["faces"][0]
    assert face["identity"] == "grace_hopper"
    assert face["identity_id"] == hopper_id
    assert 0 < face["distance"] < 0.6
    assert face["confidence"] == pytest.approx(1 - face["distance"] / 0.6)
    assert len(face["landmarks"]) == 5
    x1, y1, x2, y2 = face["box"]
    assert 0 <= x1 < x2 <= body["image"]["width"] and 0 <= y1 < y2 <= body["image"]["height"]
    assert set(body["timing_ms"]) == {"decode", "detect", "embed", "match", "total"}
    assert body["timing_ms"]["total"] >= body["timing_ms"]["detect"]
    assert body["model"] == "dlib_face_recognition_resnet_model_v1"


def test_stranger_is_not_identified(
    http: httpx.Client, hopper_id: str, collins_jpeg: bytes
) -> None:
    body = http.post(
        "/v1/identify", content=collins_jpeg, headers={"Content-Type": "image/jpeg"}
    ).json()
    assert body["faces"], "the stranger's face should still be detected"
    face = body["faces"][0]
    assert face["identity"] is None and face["identity_id"] is None
    assert face["confidence"] == 0.0
    assert face["distance"] >= 0.6


def test_identify_accepts_multipart(
    http: httpx.Client, hopper_id: str, hopper_variant_jpeg: bytes
) -> None:
    response = http.post(
        "/v1/identify", files={"image": ("q.jpg", hopper_variant_jpeg, "image/jpeg")}
    )
    assert response.status_code == 200
    assert response.json()["faces"][0]["identity"] == "grace_hopper"


def test_no_face_is_not_an_error(http: httpx.Client) -> None:
    response = http.post(
        "/v1/identify", content=_png(64, 48), headers={"Content-Type": "image/png"}
    )
    assert response.status_code == 200
    assert response.json()["faces"] == []
    assert response.json()["image"] == {"width": 64, "height": 48}


def test_detect_returns_boxes_and_landmarks(http: httpx.Client, hopper_jpeg: bytes) -> None:
    body = http.post(
        "/v1/detect", content=hopper_jpeg, headers={"Content-Type": "image/jpeg"}
    ).json()
    assert len(body["faces"]) == 1
    assert len(body["faces"][0]["landmarks"]) == 5
    assert "identity" not in body["faces"][0]


def test_runner_up_names_the_other_identity(
    auth: dict[str, str],
    http: httpx.Client,
    hopper_id: str,
    collins_jpeg: bytes,
    hopper_variant_jpeg: bytes,
) -> None:
    created = http.post(
        "/v1/identities",
        data={"name": "eileen_collins"},
        files=[("images", ("collins.jpg", collins_jpeg, "image/jpeg"))],
        headers=auth,
    )
    assert created.status_code == 201
    try:
        face = http.post(
            "/v1/identify", content=hopper_variant_jpeg, headers={"Content-Type": "image/jpeg"}
        ).json()["faces"][0]
        assert face["identity"] == "grace_hopper"
        assert face["runner_up"]["identity"] == "eileen_collins"
        assert face["runner_up"]["distance"] > face["distance"]
    finally:
        http.delete(f"/v1/identities/{created.json()['id']}", headers=auth)


def test_unknown_face_names_nobody(
    auth: dict[str, str],
    http: httpx.Client,
    hopper_id: str,
    hopper_variant_jpeg: bytes,
    collins_jpeg: bytes,
) -> None:
    """With two identities enrolled, a stranger's face gets neither the nearest identity nor a
    runner-up: nothing in the response names (or points at) anyone enrolled."""
    created = http.post(
        "/v1/identities",
        data={"name": "hopper_again"},
        files=[("images", ("v.jpg", hopper_variant_jpeg, "image/jpeg"))],
        headers=auth,
    )
    assert created.status_code == 201, created.text
    second_id = created.json()["id"]
    try:
        response = http.post(
            "/v1/identify", content=collins_jpeg, headers={"Content-Type": "image/jpeg"}
        )
        assert response.status_code == 200
        face = response.json()["faces"][0]
        assert face["distance"] >= 0.6, "the stranger must be unknown for this test"
        assert face["identity"] is None and face["identity_id"] is None
        assert face["runner_up"] is None
        for enrolled in ("grace_hopper", "hopper_again", hopper_id, second_id):
            assert enrolled not in response.text, enrolled
    finally:
        http.delete(f"/v1/identities/{second_id}", headers=auth)


def test_gallery_listing_and_lookup(http: httpx.Client, hopper_id: str) -> None:
    listed = http.get("/v1/identities").json()["identities"]
    entry = next(item for item in listed if item["id"] == hopper_id)
    assert set(entry) == {"id", "name", "num_images", "created_at"}
    assert http.get(f"/v1/identities/{hopper_id}").json()["name"] == "grace_hopper"
    _assert_error(http.get("/v1/identities/does-not-exist"), 404, "identity_not_found")


def test_add_images_to_an_identity(
    auth: dict[str, str], http: httpx.Client, hopper_id: str, hopper_variant_jpeg: bytes
) -> None:
    before = http.get(f"/v1/identities/{hopper_id}").json()["num_images"]
    response = http.post(
        f"/v1/identities/{hopper_id}/images",
        files=[("images", ("v.jpg", hopper_variant_jpeg, "image/jpeg"))],
        headers=auth,
    )
    assert response.status_code == 200, response.text
    assert response.json()["num_images"] == before + 1


def test_enrollment_with_a_faceless_image_is_rejected_and_stores_nothing(
    auth: dict[str, str], http: httpx.Client, collins_jpeg: bytes
) -> None:
    before = http.get("/v1/identities").json()
    response = http.post(
        "/v1/identities",
        data={"name": "nobody"},
        files=[
            ("images", ("face.jpg", collins_jpeg, "image/jpeg")),
            ("images", ("wall.png", _png(200, 200), "image/png")),
        ],
        headers=auth,
    )
    error = _assert_error(response, 422, "enrollment_rejected")
    assert "wall.png" in str(error["message"])
    assert error["details"] == [{"index": 1, "image": "wall.png", "reason": "no face found"}]
    assert http.get("/v1/identities").json() == before


def test_duplicate_name_is_a_conflict(
    auth: dict[str, str], http: httpx.Client, hopper_id: str, hopper_jpeg: bytes
) -> None:
    response = http.post(
        "/v1/identities",
        data={"name": "grace_hopper"},
        files=[("images", ("h.jpg", hopper_jpeg, "image/jpeg"))],
        headers=auth,
    )
    _assert_error(response, 409, "duplicate_name")


def test_names_equal_in_nfc_are_a_conflict(
    auth: dict[str, str], http: httpx.Client, hopper_jpeg: bytes
) -> None:
    files = [("images", ("h.jpg", hopper_jpeg, "image/jpeg"))]
    nfc = unicodedata.normalize("NFC", "José")
    nfd = unicodedata.normalize("NFD", "José")
    assert nfc != nfd
    created = http.post("/v1/identities", data={"name": nfc}, files=files, headers=auth)
    assert created.status_code == 201, created.text
    try:
        assert created.json()["name"] == nfc
        error = _assert_error(
            http.post("/v1/identities", data={"name": nfd}, files=files, headers=auth),
            409,
            "duplicate_name",
        )
        assert "José" in str(error["message"])
        names = [item["name"] for item in http.get("/v1/identities").json()["identities"]]
        assert names.count(nfc) == 1 and nfd not in names
    finally:
        http.delete(f"/v1/identities/{created.json()['id']}", headers=auth)


def test_names_equal_under_case_folding_are_a_conflict(
    auth: dict[str, str], http: httpx.Client, hopper_id: str, hopper_jpeg: bytes
) -> None:
    files = [("images", ("h.jpg", hopper_jpeg, "image/jpeg"))]
    before = http.get("/v1/identities").json()
    for name in ("Grace_Hopper", "GRACE_HOPPER"):
        _assert_error(
            http.post("/v1/identities", data={"name": name}, files=files, headers=auth),
            409,
            "duplicate_name",
        )
    assert http.get("/v1/identities").json() == before


@pytest.mark.parametrize(
    "name",
    ["\u0430lice", "gr\u0430ce_hopper", "Alic\u03b5", "Li \u674e"],
    ids=["cyrillic-a", "cyrillic-in-enrolled", "greek-epsilon", "latin-cjk"],
)
def test_names_mixing_scripts_are_refused(
    auth: dict[str, str], http: httpx.Client, hopper_jpeg: bytes, name: str
) -> None:
    before = http.get("/v1/identities").json()
    files = [("images", ("h.jpg", hopper_jpeg, "image/jpeg"))]
    response = http.post("/v1/identities", data={"name": name}, files=files, headers=auth)
    error = _assert_error(response, 422, "invalid_name")
    assert set(response.json()) == {"error"}
    assert "mixes letters of different scripts" in str(error["message"])
    assert http.get("/v1/identities").json() == before


def test_the_gallery_and_recognition_need_a_key(
    http: httpx.Client, anonymous: httpx.Client, hopper_id: str, hopper_jpeg: bytes
) -> None:
    files = [("images", ("h.jpg", hopper_jpeg, "image/jpeg"))]
    _assert_error(
        anonymous.post("/v1/identities", data={"name": "x"}, files=files), 401, "missing_api_key"
    )
    _assert_error(
        http.post("/v1/identities", data={"name": "x"}, files=files, headers={"X-API-Key": "no"}),
        403,
        "wrong_api_key",
    )
    _assert_error(anonymous.delete(f"/v1/identities/{hopper_id}"), 401, "missing_api_key")
    _assert_error(
        http.post(f"/v1/identities/{hopper_id}/images", files=files, headers={"X-API-Key": "no"}),
        403,
        "wrong_api_key",
    )
    # An unauthenticated request is refused before its form is validated.
    _assert_error(anonymous.post("/v1/identities", files=files), 401, "missing_api_key")
    # Reading the watch list, and matching faces against it, need a key too.
    _assert_error(anonymous.get("/v1/identities"), 401, "missing_api_key")
    _assert_error(anonymous.get(f"/v1/identities/{hopper_id}"), 401, "missing_api_key")
    image = {"content": hopper_jpeg, "headers": {"Content-Type": "image/jpeg"}}
    _assert_error(anonymous.post("/v1/identify", **image), 401, "missing_api_key")
    _assert_error(anonymous.post("/v1/detect", **image), 401, "missing_api_key")
    assert http.get(f"/v1/identities/{hopper_id}").status_code == 200


def test_unsupported_content_type_is_415(http: httpx.Client, hopper_jpeg: bytes) -> None:
    _assert_error(
        http.post("/v1/identify", content=hopper_jpeg, headers={"Content-Type": "text/plain"}),
        415,
        "unsupported_media_type",
    )
    gif = io.BytesIO()
    Image.new("RGB", (8, 8)).save(gif, format="GIF")
    _assert_error(
        http.post("/v1/identify", content=gif.getvalue(), headers={"Content-Type": "image/png"}),
        415,
        "unsupported_media_type",
    )


def test_undecodable_image_is_422(http: httpx.Client, hopper_jpeg: bytes) -> None:
    _assert_error(
        http.post(
            "/v1/identify", content=hopper_jpeg[:2000], headers={"Content-Type": "image/jpeg"}
        ),
        422,
        "undecodable_image",
    )
    _assert_error(
        http.post("/v1/identify", content=b"garbage", headers={"Content-Type": "image/jpeg"}),
        422,
        "undecodable_image",
    )


def test_body_over_the_limit_is_413(http: httpx.Client) -> None:
    oversized = b"\xff\xd8\xff" + bytes(11 * 1024 * 1024)
    _assert_error(
        http.post("/v1/identify", content=oversized, headers={"Content-Type": "image/jpeg"}),
        413,
        "payload_too_large",
    )


def test_streamed_body_over_the_limit_is_413(http: httpx.Client) -> None:
    def chunks() -> object:
        for _ in range(12):
            yield bytes(1024 * 1024)

    response = http.post("/v1/identify", content=chunks(), headers={"Content-Type": "image/jpeg"})
    _assert_error(response, 413, "payload_too_large")


def test_decompression_bomb_is_413(http: httpx.Client) -> None:
    bomb = _png(8000, 6000)  # 48 MP of one colour: a small file over the 40 MP limit
    assert len(bomb) < 1024 * 1024
    _assert_error(
        http.post("/v1/identify", content=bomb, headers={"Content-Type": "image/png"}),
        413,
        "image_too_large",
    )


def test_invalid_requests_get_json_errors(auth: dict[str, str], http: httpx.Client) -> None:
    _assert_error(http.get("/v1/nowhere"), 404, "not_found")
    _assert_error(http.put("/v1/identify"), 405, "method_not_allowed")
    _assert_error(
        http.post("/v1/identities", data={"name": "x"}, headers=auth), 422, "invalid_request"
    )
    _assert_error(
        http.post("/v1/identify", files={"other": ("a", b"x", "image/png")}),
        422,
        "undecodable_image",
    )


def test_metrics_report_routes_stages_and_gallery(http: httpx.Client, hopper_id: str) -> None:
    http.post("/v1/identify", content=_png(32, 32), headers={"Content-Type": "image/png"})
    text = http.get("/metrics").text
    assert 'activeface_http_requests_total{method="POST",route="/v1/identify",status="200"}' in text
    assert 'activeface_pipeline_stage_duration_seconds_bucket{le="0.0001",stage="match"}' in text
    assert "activeface_gallery_identities" in text
    check_exposition(text, "server")


OPS_ROUTES = ("/healthz", "/readyz", "/metrics")
"""For probes and scrapers: served, but left out of the OpenAPI document."""


def _operations(spec: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    return [
        (method.upper(), path, operation)
        for path, operations in spec["paths"].items()
        for method, operation in operations.items()
    ]


def test_openapi_documents_every_route(http: httpx.Client) -> None:
    spec = http.get("/openapi.json").json()
    assert {
        "/v1/identify",
        "/v1/detect",
        "/v1/identities",
        "/v1/identities/{identity_id}",
        "/v1/identities/{identity_id}/images",
        "/v1/telemetry",
        "/v1/telemetry/frame.jpg",
        "/v1/telemetry/stream",
    } <= set(spec["paths"])
    identify_body = spec["paths"]["/v1/identify"]["post"]["requestBody"]["content"]
    assert {"image/jpeg", "image/png", "image/webp", "multipart/form-data"} <= set(identify_body)
    json.dumps(spec)


def test_every_operation_has_a_unique_operation_id_and_a_500(http: httpx.Client) -> None:
    spec = http.get("/openapi.json").json()
    operations = _operations(spec)
    assert len(operations) >= 11
    ids = [operation.get("operationId") for _, _, operation in operations]
    assert all(isinstance(i, str) and re.fullmatch(r"[a-z][A-Za-z]+", i) for i in ids), ids
    assert len(set(ids)) == len(ids), ids
    assert {
        "identifyFaces",
        "detectFaces",
        "enrollIdentity",
        "listIdentities",
        "getIdentity",
        "addIdentityImages",
        "deleteIdentity",
    } <= set(ids)
    error_ref = {"$ref": "#/components/schemas/ErrorResponse"}
    for method, path, operation in operations:
        internal = operation["responses"].get("500")
        assert internal is not None, (method, path)
        assert internal["content"]["application/json"]["schema"] == error_ref, (method, path)


def test_ops_routes_answer_but_are_not_in_the_openapi_document(http: httpx.Client) -> None:
    spec = http.get("/openapi.json").json()
    assert not set(OPS_ROUTES) & set(spec["paths"])
    assert "ops" not in {tag for _, _, op in _operations(spec) for tag in op.get("tags", [])}
    assert http.get("/healthz").json() == {"status": "ok"}
    assert http.get("/readyz").json()["status"] == "ready"
    metrics = http.get("/metrics")
    assert metrics.status_code == 200
    assert metrics.headers["content-type"].startswith("text/plain")
    assert "activeface_build_info" in metrics.text
