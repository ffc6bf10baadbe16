"""Security of the service over real HTTP: the keys, their absence from logs, CORS, and that
nothing a request names as a path is ever opened or written.

The operations are taken from the served OpenAPI document, so a new route is covered without
editing here (tests/server/test_keys.py checks every route and scope on the app itself).
"""

from __future__ import annotations

import re
import secrets
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from activeface.process import ServerProcess
from activeface.samples import photo_path

pytestmark = pytest.mark.integration

OPS_ORIGIN = "https://ops.example"
FOREIGN_ORIGIN = "https://evil.example"


def assert_json_error(response: httpx.Response, status: int, code: str) -> None:
    assert response.status_code == status, (response.status_code, response.text[:300])
    assert response.headers["content-type"].startswith("application/json")
    assert response.json()["error"]["code"] == code, response.text[:300]
    assert "Traceback" not in response.text


@pytest.fixture(scope="module")
def secret_key() -> str:
    return "env-" + secrets.token_urlsafe(24)


@pytest.fixture(scope="module")
def log_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # Outside the data dir, so that the data dir holds only what the server itself writes.
    return tmp_path_factory.mktemp("security-log") / "server.log"


@pytest.fixture(scope="module")
def server(
    tmp_path_factory: pytest.TempPathFactory, secret_key: str, log_path: Path
) -> Iterator[ServerProcess]:
    data_dir = tmp_path_factory.mktemp("security-data")
    with ServerProcess(
        data_dir,
        extra_args=["--detector", "hog", "--log-level", "debug"],
        # Unbuffered: the log file is complete while the server still runs.
        env={"ACTIVEFACE_API_KEY": secret_key, "PYTHONUNBUFFERED": "1"},
        log_path=log_path,
    ) as process:
        yield process


@pytest.fixture(scope="module")
def http(server: ServerProcess) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, timeout=60.0) as client:
        yield client


@pytest.fixture(scope="module")
def victim_id(http: httpx.Client, secret_key: str, hopper_jpeg: bytes) -> str:
    """An enrolled identity: the target a write without the key must not reach."""
    response = http.post(
        "/v1/identities",
        data={"name": "victim"},
        files=[("images", ("v.jpg", hopper_jpeg, "image/jpeg"))],
        headers={"X-API-Key": secret_key},
    )
    assert response.status_code == 201, response.text
    return str(response.json()["id"])


def _operations(spec: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    return [
        (method.upper(), path, operation)
        for path, operations in spec["paths"].items()
        for method, operation in operations.items()
    ]


def _resolve(spec: dict[str, Any], schema: dict[str, Any]) -> dict[str, Any]:
    node: Any = schema
    if "$ref" in schema:
        node = spec
        for part in schema["$ref"].removeprefix("#/").split("/"):
            node = node[part]
    return dict(node)


def _is_file(prop: dict[str, Any]) -> bool:
    item = prop.get("items", prop)
    return item.get("format") == "binary" or "contentMediaType" in item


def _build_request(
    spec: dict[str, Any], method: str, path: str, operation: dict[str, Any], identity_id: str,
    image: bytes,
) -> dict[str, Any]:  # fmt: skip
    """A request that would succeed if the key were not checked: real fields, a real face."""
    url = path.replace("{identity_id}", identity_id)
    assert "{" not in url, f"a path parameter this test does not know: {path}"
    request: dict[str, Any] = {"method": method, "url": url}
    content = operation.get("requestBody", {}).get("content", {})
    if "multipart/form-data" in content:
        schema = _resolve(spec, content["multipart/form-data"]["schema"])
        properties: dict[str, dict[str, Any]] = schema.get("properties", {})
        request["files"] = [
            (name, ("face.jpg", image, "image/jpeg"))
            for name, prop in properties.items()
            if _is_file(prop)
        ]
        request["data"] = {
            name: f"intruder-{method.lower()}"
            for name, prop in properties.items()
            if not _is_file(prop)
        }
    elif "application/json" in content:
        request["json"] = {}
    return request


def test_openapi_marks_every_operation_with_the_scope_it_needs(http: httpx.Client) -> None:
    spec = http.get("/openapi.json").json()
    schemes = spec["components"]["securitySchemes"]
    assert schemes["APIKeyHeader"]["type"] == "apiKey"
    assert schemes["APIKeyHeader"]["in"] == "header"
    assert schemes["APIKeyHeader"]["name"] == "X-API-Key"
    assert schemes["HTTPBearer"]["scheme"] == "bearer"
    assert schemes["APIKeyCookie"]["in"] == "cookie"
    operations = _operations(spec)
    assert {(m, p) for m, p, _ in operations} >= {
        ("POST", "/v1/identify"),
        ("GET", "/v1/identities"),
        ("POST", "/v1/identities"),
        ("POST", "/v1/identities/{identity_id}/images"),
        ("DELETE", "/v1/identities/{identity_id}"),
        ("GET", "/v1/telemetry/stream"),
    }
    for method, path, operation in operations:
        security = operation.get("security", [])
        # The key (as X-API-Key or bearer token), each with the one scope the operation needs.
        (scope,) = {tuple(scopes) for requirement in security for scopes in requirement.values()}
        assert {"APIKeyHeader": list(scope)} in security, (method, path, security)
        assert {"HTTPBearer": list(scope)} in security, (method, path, security)
        if path.startswith("/v1/identities"):
            assert scope == ("admin",), (method, path)
        assert {"401", "403"} <= set(operation["responses"]), (method, path)


def test_every_operation_refuses_a_missing_or_wrong_key(
    http: httpx.Client, secret_key: str, victim_id: str, hopper_jpeg: bytes, subtests: Any
) -> None:
    auth = {"X-API-Key": secret_key}
    spec = http.get("/openapi.json").json()
    before = http.get("/v1/identities", headers=auth).json()
    refusals: list[tuple[dict[str, str], dict[str, str], int, str]] = [
        ({}, {}, 401, "missing_api_key"),
        ({"X-API-Key": ""}, {}, 401, "missing_api_key"),
        ({"Authorization": f"Basic {secret_key}"}, {}, 401, "missing_api_key"),
        # (Not the key in a query string: access logs keep URLs, so that would log it.)
        ({}, {"api_key": secret_key}, 401, "missing_api_key"),
        ({"X-API-Key": "wrong"}, {}, 403, "wrong_api_key"),
        ({"X-API-Key": secret_key[:-1]}, {}, 403, "wrong_api_key"),
        ({"X-API-Key": secret_key + "x"}, {}, 403, "wrong_api_key"),
        ({"X-API-Key": secret_key.upper()}, {}, 403, "wrong_api_key"),
        ({"X-API-Key": f"Bearer {secret_key}"}, {}, 403, "wrong_api_key"),
        ({"Authorization": f"Bearer {secret_key}x"}, {}, 403, "wrong_api_key"),
    ]
    for method, path, operation in _operations(spec):
        request = _build_request(spec, method, path, operation, victim_id, hopper_jpeg)
        with subtests.test(operation=f"{method} {path}"):
            for headers, params, status, code in refusals:
                response = http.request(**request, headers=headers, params=params)
                assert_json_error(response, status, code)
    assert http.get("/v1/identities", headers=auth).json() == before
    # The key also works as a bearer token (what Prometheus sends).
    bearer = http.get("/v1/identities", headers={"Authorization": f"Bearer {secret_key}"})
    assert bearer.status_code == 200


def test_cors_is_closed_by_default(http: httpx.Client, secret_key: str, victim_id: str) -> None:
    preflight = http.options(
        "/v1/identities",
        headers={
            "Origin": FOREIGN_ORIGIN,
            "Access-Control-Request-Method": "POST",
            "Access-Control-Request-Headers": "x-api-key",
        },
    )
    assert "access-control-allow-origin" not in preflight.headers
    assert_json_error(preflight, 405, "method_not_allowed")
    for origin in (FOREIGN_ORIGIN, OPS_ORIGIN, "null"):
        response = http.get(
            f"/v1/identities/{victim_id}", headers={"Origin": origin, "X-API-Key": secret_key}
        )
        assert response.status_code == 200
        assert not any(name.startswith("access-control-") for name in response.headers)


def test_cors_opens_only_to_configured_origins(tmp_path: Path, secret_key: str) -> None:
    with (
        ServerProcess(
            tmp_path,
            extra_args=["--detector", "hog"],
            env={"ACTIVEFACE_API_KEY": secret_key, "ACTIVEFACE_CORS_ORIGINS": f'["{OPS_ORIGIN}"]'},
        ) as server,
        httpx.Client(base_url=server.url, timeout=60.0) as http,
    ):
        for method in ("POST", "DELETE"):
            allowed = http.options(
                "/v1/identities/some-id",
                headers={
                    "Origin": OPS_ORIGIN,
                    "Access-Control-Request-Method": method,
                    "Access-Control-Request-Headers": "x-api-key, content-type",
                },
            )
            assert allowed.status_code == 200, allowed.text
            assert allowed.headers["access-control-allow-origin"] == OPS_ORIGIN
            assert method in allowed.headers["access-control-allow-methods"]
            assert "x-api-key" in allowed.headers["access-control-allow-headers"].lower()
        auth = {"X-API-Key": secret_key}
        simple = http.get("/v1/identities", headers={"Origin": OPS_ORIGIN, **auth})
        assert simple.headers["access-control-allow-origin"] == OPS_ORIGIN

        refused = http.options(
            "/v1/identities",
            headers={"Origin": FOREIGN_ORIGIN, "Access-Control-Request-Method": "POST"},
        )
        assert_json_error(refused, 400, "cors_refused")
        assert "access-control-allow-origin" not in refused.headers
        foreign = http.get("/v1/identities", headers={"Origin": FOREIGN_ORIGIN, **auth})
        assert foreign.status_code == 200
        assert "access-control-allow-origin" not in foreign.headers
        # A header outside the allowed ones is refused even from the configured origin.
        odd_header = http.options(
            "/v1/identities",
            headers={
                "Origin": OPS_ORIGIN,
                "Access-Control-Request-Method": "POST",
                "Access-Control-Request-Headers": "x-forwarded-host",
            },
        )
        assert_json_error(odd_header, 400, "cors_refused")


def test_paths_in_requests_are_never_opened_or_written(
    http: httpx.Client,
    server: ServerProcess,
    secret_key: str,
    victim_id: str,
    hopper_jpeg: bytes,
    tmp_path: Path,
) -> None:
    auth = {"X-API-Key": secret_key}
    token = secrets.token_hex(6)
    planted = [
        tmp_path / f"absolute-{token}.jpg",
        server.data_dir / f"inside-{token}.jpg",
        server.data_dir.parent / f"parent-{token}.jpg",
    ]
    filenames = [
        str(planted[0]),
        f"inside-{token}.jpg",
        f"../parent-{token}.jpg",
        f"../../../../../../../..{planted[0]}",
        "/etc/passwd",
        "..\\..\\windows\\win.ini",
    ]
    # Names are text, stored as such: path-like ones enrol like any other.
    for name in ("../../etc/passwd", f"/tmp/{token}", "..\\..\\boot.ini", "a/b/../../c"):
        response = http.post(
            "/v1/identities",
            data={"name": name},
            files=[("images", (filenames[0], hopper_jpeg, "image/jpeg"))],
            headers=auth,
        )
        assert response.status_code == 201, response.text
        assert response.json()["name"] == name
    page = http.get("/v1/identities", headers=auth, params={"limit": 1000}).json()
    listed = {item["name"] for item in page["identities"]}
    assert {"../../etc/passwd", f"/tmp/{token}", "..\\..\\boot.ini", "a/b/../../c"} <= listed

    for filename in filenames:
        response = http.post(
            f"/v1/identities/{victim_id}/images",
            files=[("images", (filename, hopper_jpeg, "image/jpeg"))],
            headers=auth,
        )
        assert response.status_code == 200, response.text
        # A file name is a label for error messages only, never a place to read from.
        sample = str(photo_path("grace_hopper"))
        response = http.post(
            "/v1/identify", files={"image": (sample, b"not an image", "image/jpeg")}, headers=auth
        )
        assert_json_error(response, 422, "undecodable_image")

    # Bodies that are paths or URLs of real files: the bytes are the image, never a location.
    sample_path = str(photo_path("grace_hopper"))
    for body in (sample_path, f"file://{sample_path}", "/etc/passwd", "../../../etc/passwd"):
        for content_type in ("image/jpeg", "image/png"):
            response = http.post(
                "/v1/identify",
                content=body.encode(),
                headers={"Content-Type": content_type, **auth},
            )
            assert_json_error(response, 422, "undecodable_image")
        response = http.post(
            "/v1/identities",
            data={"name": f"path-body-{token}"},
            files=[("images", ("x.jpg", body.encode(), "image/jpeg"))],
            headers=auth,
        )
        assert_json_error(response, 422, "undecodable_image")
    for identity_id in ("..%2F..%2Fetc%2Fpasswd", "..", "%2Fetc%2Fpasswd"):
        assert http.get(f"/v1/identities/{identity_id}", headers=auth).status_code == 404
        assert http.delete(f"/v1/identities/{identity_id}", headers=auth).status_code == 404

    for path in planted:
        assert not path.exists(), path
    # The data dir holds the SQLite database, its WAL files, the keys file, the server's lock
    # and the saved index's slot lock (docs/gallery.md), nothing else.
    written = {entry.name for entry in server.data_dir.iterdir()}
    assert {"gallery.sqlite3", "server.lock", "keys.json"} <= written
    written -= {name for name in written if re.fullmatch(r"index-[0-9a-f]{32}\.r\d+\.lock", name)}
    assert written <= {
        "gallery.sqlite3",
        "gallery.sqlite3-wal",
        "gallery.sqlite3-shm",
        "keys.json",
        "server.lock",
    }, written


def test_key_from_the_environment_is_never_logged(
    http: httpx.Client, secret_key: str, victim_id: str, hopper_jpeg: bytes, log_path: Path
) -> None:
    """Runs last: after the refused and accepted writes of the tests above, at debug level."""
    near_miss = secret_key[:-1] + ("A" if secret_key[-1] != "A" else "B")
    files = [("images", ("h.jpg", hopper_jpeg, "image/jpeg"))]
    refused = http.post(
        f"/v1/identities/{victim_id}/images", files=files, headers={"X-API-Key": near_miss}
    )
    assert refused.status_code == 403
    accepted = http.post(
        f"/v1/identities/{victim_id}/images", files=files, headers={"X-API-Key": secret_key}
    )
    assert accepted.status_code == 200
    link = http.post("/v1/dashboard/tokens", headers={"X-API-Key": secret_key}).json()
    assert http.get(link["path"], follow_redirects=False).status_code == 303
    log = log_path.read_text()
    # A link token in the access log would be a dashboard for whoever reads it.
    assert "GET /dashboard?token=<redacted>" in log
    assert link["token"] not in log
    # The log is being written (requests are logged), and holds neither key.
    assert f"POST /v1/identities/{victim_id}/images" in log
    assert "403" in log and "401" in log
    assert secret_key not in log
    assert near_miss not in log
    assert secret_key not in refused.text + accepted.text
