"""Scoped keys on the app, with a real keys file on disk: every route refuses a missing or a
wrong key, each scope's key only its own routes; a key added, rotated or revoked on disk counts
for the next request; the dashboard's link token -> session cookie flow.

The app is the real one (``create_app``) with a backend that never loads, so nothing waits for
models: a request the key check lets through ends in 503 ``not_ready``, 404 or 422, never in
401/403. The operations are taken from the app's OpenAPI document, so a new route is covered
without editing here; the routes outside it are listed in :data:`UNDOCUMENTED`.
"""

from __future__ import annotations

import base64
import io
import json
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.routing import APIRoute
from fastapi.testclient import TestClient
from PIL import Image

from activeface.cli import main
from activeface.errors import ActivefaceError
from activeface.server.app import create_app
from activeface.server.keys import (
    SCOPES,
    KeysFile,
    KeysFileError,
    Scope,
    read_keys_file,
    update_keys_file,
)
from activeface.server.recognizer import FaceBackend
from activeface.server.security import RedactTokens, mint_token
from activeface.server.settings import ServerSettings

ADMIN_KEY = "env-admin-key-for-the-keys-tests"
OPEN = {"/healthz", "/readyz"}
"""The only API routes without a key (FastAPI's own /openapi.json and /docs are no APIRoute)."""
UNDOCUMENTED: dict[tuple[str, str], Scope] = {
    ("GET", "/dashboard"): "view",
    ("GET", "/dashboard/dashboard.js"): "view",
    ("GET", "/metrics"): "metrics",
}
"""Routes left out of the OpenAPI document, and the scope each needs."""
COOKIE_ROUTES = {
    "/dashboard",
    "/dashboard/dashboard.js",
    "/v1/telemetry",
    "/v1/telemetry/frame.jpg",
    "/v1/telemetry/stream",
}
"""The GET routes the dashboard page reads, where its session cookie counts as a view key."""
STREAMS = {"/v1/telemetry/stream"}
"""Never end when let through: checked for refusals only (the real-server tests read them)."""
COOKIE = "activeface_dashboard"


def _never_loads(release: threading.Event) -> FaceBackend:
    release.wait()
    raise RuntimeError("the keys tests need no models")


@pytest.fixture(scope="module")
def release() -> Iterator[threading.Event]:
    event = threading.Event()
    yield event
    event.set()  # the loader threads end


def _app(data_dir: Path, release: threading.Event, **settings: Any) -> FastAPI:
    return create_app(
        ServerSettings(data_dir=data_dir, api_key=ADMIN_KEY, **settings),
        lambda: _never_loads(release),
    )


def _add_key(path: Path, name: str, scope: Scope) -> str:
    made: list[str] = []

    def add(keys: KeysFile) -> KeysFile:
        changed, key = keys.with_key(name, scope)
        made.append(key)
        return changed

    update_keys_file(path, add)
    return made[0]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("keys")


@pytest.fixture(scope="module")
def keys(data_dir: Path) -> dict[Scope, str]:
    """One key of each scope in the keys file (admin: a file key, besides the env one)."""
    return {scope: _add_key(data_dir / "keys.json", f"key-{scope}", scope) for scope in SCOPES}


@pytest.fixture(scope="module")
def app(data_dir: Path, keys: dict[Scope, str], release: threading.Event) -> FastAPI:
    return _app(data_dir, release)


@pytest.fixture(scope="module")
def client(app: FastAPI) -> Iterator[TestClient]:
    with TestClient(app) as test_client:
        yield test_client


@pytest.fixture(scope="module")
def identity_id(app: FastAPI) -> str:
    """An enrolled identity (written to the gallery directly: no models here)."""
    embedding = np.random.default_rng(1).normal(size=(1, 128)).astype(np.float32)
    embedding /= np.linalg.norm(embedding)
    return app.state.runtime.gallery.enroll("victim", "test-model", embedding).id


def _jpeg() -> bytes:
    buffer = io.BytesIO()
    Image.new("RGB", (64, 48), (120, 90, 60)).save(buffer, format="JPEG")
    return buffer.getvalue()


def _telemetry_batch() -> dict[str, Any]:
    return {
        "drone": "d1",
        "commands": [
            {
                "stamp_s": time.time(),
                "frame_id": 1,
                "action": "stay",
                "policy_ms": 1.0,
                "frame_to_cmd_ms": 2.0,
            },
        ],
        "recognitions": [],
        "frame_jpeg_b64": base64.b64encode(_jpeg()).decode(),
        "frame_id": 1,
    }


def _scope_of(operation: dict[str, Any]) -> Scope:
    scopes = {scope for requirement in operation.get("security", []) for scope in
              next(iter(requirement.values()))}  # fmt: skip
    assert len(scopes) == 1, (operation["operationId"], scopes)
    scope = scopes.pop()
    assert scope in SCOPES
    return scope  # type: ignore[return-value]


def _operations(app: FastAPI) -> list[tuple[str, str, Scope, dict[str, Any]]]:
    """Every operation: (method, path template, the scope it needs, its OpenAPI operation)."""
    documented = [
        (method.upper(), path, _scope_of(operation), operation)
        for path, methods in app.openapi()["paths"].items()
        for method, operation in methods.items()
    ]
    return documented + [(m, p, scope, {}) for (m, p), scope in UNDOCUMENTED.items()]


def _request(method: str, path: str, operation: dict[str, Any], identity_id: str) -> dict[str, Any]:
    """A request that would do its work if the key were not checked: real fields, an image."""
    request: dict[str, Any] = {"method": method, "url": path.replace("{identity_id}", identity_id)}
    assert "{" not in request["url"], f"a path parameter this test does not know: {path}"
    content = operation.get("requestBody", {}).get("content", {})
    if path in ("/v1/identify", "/v1/detect"):
        request.update(content=_jpeg(), headers={"Content-Type": "image/jpeg"})
    elif "multipart/form-data" in content:
        request["files"] = [("images", ("face.jpg", _jpeg(), "image/jpeg"))]
        request["data"] = {"name": f"intruder-{method.lower()}"}
    elif "application/json" in content:
        request["json"] = _telemetry_batch()
    return request


def _cookie(value: str) -> dict[str, str]:
    """The dashboard cookie as a request's header (the client's own jar stays empty)."""
    return {"Cookie": f"{COOKIE}={value}"}


def _call(client: TestClient, request: dict[str, Any], **extra: Any) -> httpx.Response:
    """The response to ``request`` (plus ``extra``), within 10 s: the test client reads a whole
    body, so an event stream let through by mistake would never answer."""
    headers = {**request.get("headers", {}), **extra.pop("headers", {})}
    answers: list[httpx.Response] = []
    caller = threading.Thread(
        target=lambda: answers.append(client.request(**{**request, "headers": headers, **extra})),
        daemon=True,  # one that never ends must not keep the test run alive
    )
    caller.start()
    caller.join(timeout=10)
    if not answers:
        pytest.fail(f"{request['method']} {request['url']} got no answer: let through?")
    return answers[0]


def assert_error(response: httpx.Response, status: int, code: str) -> None:
    assert response.status_code == status, (response.request.url, response.text[:300])
    assert response.headers["content-type"].startswith("application/json")
    assert response.json()["error"]["code"] == code, response.text[:300]


def _state(app: FastAPI) -> tuple[object, int]:
    runtime = app.state.runtime
    identities = [(r.id, r.name, r.num_images) for r in runtime.gallery.list()]
    return identities, runtime.telemetry.seq


def test_every_route_but_the_probes_needs_a_key(app: FastAPI) -> None:
    """ "By default": an API route of the app that is not in the list of operations (each with
    one scope) or the probes fails here."""
    listed = {(method, path) for method, path, _, _ in _operations(app)}
    for route in app.routes:
        if isinstance(route, APIRoute) and route.path not in OPEN:
            for method in route.methods - {"HEAD"}:
                assert (method, route.path) in listed, (method, route.path)
    assert len(listed) >= 14


def test_every_route_refuses_a_missing_or_wrong_key_and_changes_nothing(
    app: FastAPI, client: TestClient, keys: dict[Scope, str], identity_id: str, subtests: Any
) -> None:
    refusals: list[tuple[dict[str, Any], int, str]] = [
        ({}, 401, "missing_api_key"),
        ({"headers": {"X-API-Key": ""}}, 401, "missing_api_key"),
        # (Never in a query string: access logs keep URLs.)
        ({"params": {"api_key": ADMIN_KEY}}, 401, "missing_api_key"),
        ({"headers": {"Authorization": f"Basic {ADMIN_KEY}"}}, 401, "missing_api_key"),
        ({"headers": {"X-API-Key": "wrong"}}, 403, "wrong_api_key"),
        ({"headers": {"X-API-Key": ADMIN_KEY[:-1]}}, 403, "wrong_api_key"),
        ({"headers": {"X-API-Key": ADMIN_KEY.upper()}}, 403, "wrong_api_key"),
        ({"headers": {"X-API-Key": keys["admin"] + "x"}}, 403, "wrong_api_key"),
        ({"headers": {"Authorization": "Bearer wrong"}}, 403, "wrong_api_key"),
        # A key's hash (what the keys file holds) is no key.
        ({"headers": {"X-API-Key": read_keys_file(app.state.runtime.keys.path).keys[0].sha256}},
         403, "wrong_api_key"),
    ]  # fmt: skip
    before = _state(app)
    for method, path, _, operation in _operations(app):
        request = _request(method, path, operation, identity_id)
        with subtests.test(operation=f"{method} {path}"):
            for extra, status, code in refusals:
                assert_error(_call(client, request, **extra), status, code)
            # A forged dashboard cookie: refused where the cookie counts, ignored elsewhere.
            forged = _call(client, request, headers=_cookie("session.0.0.forged"))
            if method == "GET" and path in COOKIE_ROUTES:
                assert_error(forged, 403, "wrong_token")
            else:
                assert_error(forged, 401, "missing_api_key")
    assert _state(app) == before


def test_a_key_of_one_scope_cannot_use_another_scopes_routes(
    app: FastAPI, client: TestClient, keys: dict[Scope, str], subtests: Any
) -> None:
    before = _state(app)[0]
    for method, path, required, operation in _operations(app):
        # A missing identity: a write let through finds nothing to change.
        request = _request(method, path, operation, "no-such-identity")
        with subtests.test(operation=f"{method} {path}", required=required):
            for scope, key in {**keys, "env-admin": ADMIN_KEY}.items():
                granted: Scope = "admin" if scope == "env-admin" else scope  # type: ignore[assignment]
                if granted in (required, "admin"):  # the rule, stated here on its own
                    if path not in STREAMS:
                        response = _call(client, request, headers={"X-API-Key": key})
                        assert response.status_code not in (401, 403), (scope, response.text)
                else:
                    response = _call(client, request, headers={"Authorization": f"Bearer {key}"})
                    assert_error(response, 403, "insufficient_scope")
    assert _state(app)[0] == before


def test_scopes_per_route_are_the_documented_ones(app: FastAPI) -> None:
    scopes = {(method, path): scope for method, path, scope, _ in _operations(app)}
    assert {path for (_, path), scope in scopes.items() if scope == "admin"} == {
        "/v1/identities", "/v1/identities/{identity_id}", "/v1/identities/{identity_id}/images",
    }  # fmt: skip
    assert scopes[("POST", "/v1/identify")] == scopes[("POST", "/v1/detect")] == "recognize"
    assert scopes[("POST", "/v1/telemetry")] == "recognize"
    assert scopes[("GET", "/v1/telemetry")] == scopes[("GET", "/v1/telemetry/stream")] == "view"
    assert scopes[("POST", "/v1/dashboard/tokens")] == "view"
    assert scopes[("GET", "/metrics")] == "metrics"


def test_refusals_are_counted_by_reason_and_route(
    client: TestClient, keys: dict[Scope, str]
) -> None:
    client.get("/v1/identities")
    client.get("/v1/identities", headers={"X-API-Key": "wrong"})
    client.get("/v1/identities", headers={"X-API-Key": keys["view"]})
    text = client.get("/metrics", headers={"Authorization": f"Bearer {keys['metrics']}"}).text
    for reason in ("missing", "wrong", "scope"):
        line = f'activeface_auth_refusals_total{{reason="{reason}",route="/v1/identities"}}'
        (found,) = [row for row in text.splitlines() if row.startswith(line)]
        assert float(found.split()[-1]) >= 1
    assert 'reason="wrong",route="/dashboard"' in text  # the forged cookies above


def test_a_key_changed_on_disk_counts_for_the_next_request(
    tmp_path: Path, release: threading.Event
) -> None:
    keys_path = tmp_path / "keys.json"
    app = _app(tmp_path, release)
    url = "/v1/telemetry"

    def status(key: str) -> int:
        return client.get(url, headers={"X-API-Key": key}).status_code

    with TestClient(app) as client:
        first = _add_key(keys_path, "ops", "view")
        assert status(first) == 200  # no restart, no wait
        rotated: list[str] = []

        def rotate(keys: KeysFile) -> KeysFile:
            changed, key = keys.without_key("ops").with_key("ops", "view")
            rotated.append(key)
            return changed

        update_keys_file(keys_path, rotate)
        assert status(rotated[0]) == 200
        assert_error(client.get(url, headers={"X-API-Key": first}), 403, "wrong_api_key")
        update_keys_file(keys_path, lambda keys: keys.without_key("ops"))
        assert_error(client.get(url, headers={"X-API-Key": rotated[0]}), 403, "wrong_api_key")

        # A broken keys file fails closed (none of its keys); the env admin key still works.
        again = _add_key(keys_path, "again", "view")
        good = keys_path.read_text()
        keys_path.write_text("{not json")
        assert status(again) == 403 and status(ADMIN_KEY) == 200
        os.unlink(keys_path)
        assert status(again) == 403 and status(ADMIN_KEY) == 200
        keys_path.write_text(good)
        assert status(again) == 200


def test_the_keys_file_is_private_holds_only_hashes_and_no_temporaries(
    data_dir: Path, keys: dict[Scope, str], app: FastAPI
) -> None:
    keys_path = data_dir / "keys.json"
    assert keys_path.stat().st_mode & 0o777 == 0o600
    text = keys_path.read_text()
    assert not any(key in text for key in [*keys.values(), ADMIN_KEY])
    stored = json.loads(text)
    assert stored["version"] == 1 and len(base64.urlsafe_b64decode(stored["token_secret"])) == 32
    assert {entry["scope"] for entry in stored["keys"]} == set(SCOPES)
    # Only the keys file, its writers' lock and the gallery: no temporary left, no api_key file
    # (ACTIVEFACE_API_KEY is set).
    assert not [p.name for p in data_dir.iterdir() if p.name.startswith(".")]
    assert not (data_dir / "api_key").exists()


def test_a_malformed_keys_file_stops_the_start_in_one_line(
    tmp_path: Path, release: threading.Event
) -> None:
    (tmp_path / "keys.json").write_text(json.dumps({"version": 1, "token_secret": "", "keys": []}))
    with pytest.raises(ActivefaceError, match=r"keys\.json: token_secret is shorter"):
        _app(tmp_path, release)
    (tmp_path / "keys.json").write_text(json.dumps({"version": 7}))
    with pytest.raises(KeysFileError, match="format version 7"):
        _app(tmp_path, release)


def test_the_local_admin_key_is_generated_only_where_no_admin_key_exists(
    tmp_path: Path, release: threading.Event
) -> None:
    def settings(data_dir: Path) -> ServerSettings:
        return ServerSettings(data_dir=data_dir, api_key=None)

    local = tmp_path / "local"
    with TestClient(create_app(settings(local), lambda: _never_loads(release))) as client:
        key = (local / "api_key").read_text().strip()
        assert (local / "api_key").stat().st_mode & 0o777 == 0o600
        assert client.get("/v1/identities", headers={"X-API-Key": key}).status_code == 200
    managed = tmp_path / "managed"
    admin = _add_key(managed / "keys.json", "ops-admin", "admin")
    with TestClient(create_app(settings(managed), lambda: _never_loads(release))) as client:
        assert not (managed / "api_key").exists()
        assert client.get("/v1/identities", headers={"X-API-Key": admin}).status_code == 200


# -- the dashboard: link token -> session cookie ----------------------------------------------


def _link(client: TestClient, key: str) -> str:
    response = client.post("/v1/dashboard/tokens", headers={"X-API-Key": key})
    assert response.status_code == 201, response.text
    body = response.json()
    assert body["path"] == f"/dashboard?token={body['token']}"
    assert body["expires_at"] - time.time() == pytest.approx(300, abs=5)
    return str(body["path"])


def _tampered(token: str) -> str:
    return token[:-1] + ("A" if token[-1] != "A" else "B")


def test_a_dashboard_link_becomes_a_session_cookie_and_a_clean_url(
    client: TestClient, keys: dict[Scope, str]
) -> None:
    link = _link(client, keys["view"])
    with TestClient(client.app) as browser:  # a fresh cookie jar
        exchange = browser.get(link, follow_redirects=False)
        assert exchange.status_code == 303 and exchange.headers["location"] == "/dashboard"
        assert exchange.headers["referrer-policy"] == "no-referrer"
        cookie = exchange.headers["set-cookie"]
        assert cookie.startswith(f"{COOKIE}=session.")
        flags = {part.strip().lower() for part in cookie.split(";")[1:]}
        assert {"httponly", "samesite=strict", "path=/", "max-age=43200"} <= flags
        assert "secure" not in flags  # plain http here; see the https case below
        page = browser.get("/dashboard")
        assert page.status_code == 200 and "/dashboard/dashboard.js" in page.text
        assert not any(secret in page.text for secret in [*keys.values(), ADMIN_KEY, link])
        assert browser.get("/dashboard/dashboard.js").status_code == 200
        assert browser.get("/v1/telemetry").status_code == 200
        # The cookie is a view session, nothing more: no gallery, no writes, no new links.
        assert_error(browser.get("/v1/identities"), 401, "missing_api_key")
        assert_error(browser.post("/v1/telemetry", json=_telemetry_batch()), 401, "missing_api_key")
        assert_error(browser.post("/v1/dashboard/tokens"), 401, "missing_api_key")
        assert_error(browser.get("/metrics"), 401, "missing_api_key")


def test_only_view_and_admin_keys_make_dashboard_links(
    client: TestClient, keys: dict[Scope, str]
) -> None:
    _link(client, keys["admin"])
    _link(client, ADMIN_KEY)
    for scope in ("recognize", "metrics"):
        response = client.post("/v1/dashboard/tokens", headers={"X-API-Key": keys[scope]})
        assert_error(response, 403, "insufficient_scope")
    assert_error(client.post("/v1/dashboard/tokens"), 401, "missing_api_key")


def test_tampered_foreign_and_expired_tokens_are_refused(
    app: FastAPI, client: TestClient, keys: dict[Scope, str]
) -> None:
    ring = app.state.runtime.keys
    viewer = ring.find(keys["view"])
    link = _link(client, keys["view"]).split("=", 1)[1]
    session = mint_token(ring, "session", viewer, 60).text
    with TestClient(app) as browser:
        for token, code in (
            (_tampered(link), "wrong_token"),
            (session, "wrong_token"),  # a session is no link
            ("link.0123456789abcdef.9999999999.forged", "wrong_token"),
            (mint_token(ring, "link", viewer, -1).text, "expired_token"),
        ):
            status = 401 if code == "expired_token" else 403
            assert_error(browser.get("/dashboard", params={"token": token}), status, code)
        assert COOKIE not in browser.cookies
        for cookie, code in (
            (_tampered(session), "wrong_token"),
            (link, "wrong_token"),  # a link is no session
            (mint_token(ring, "session", viewer, -1).text, "expired_token"),
        ):
            status = 401 if code == "expired_token" else 403
            assert_error(browser.get("/v1/telemetry", headers=_cookie(cookie)), status, code)
        assert browser.get("/v1/telemetry", headers=_cookie(session)).status_code == 200


def test_revoking_the_key_that_made_a_link_ends_its_sessions(
    tmp_path: Path, release: threading.Event
) -> None:
    keys_path = tmp_path / "keys.json"
    with TestClient(_app(tmp_path, release)) as browser:
        key = _add_key(keys_path, "ground-station", "view")
        browser.get(_link(browser, key))  # follows the redirect, keeps the cookie
        assert browser.get("/v1/telemetry").status_code == 200
        update_keys_file(keys_path, lambda keys: keys.without_key("ground-station"))
        assert_error(browser.get("/v1/telemetry"), 403, "wrong_token")


def test_replicas_sharing_the_keys_file_accept_each_others_tokens(
    tmp_path: Path, release: threading.Event
) -> None:
    key = _add_key(tmp_path / "shared" / "keys.json", "viewer", "view")
    shared = {"keys_file": tmp_path / "shared" / "keys.json"}
    with (
        TestClient(_app(tmp_path / "a", release, **shared)) as replica_a,
        TestClient(_app(tmp_path / "b", release, **shared)) as replica_b,
    ):
        link = _link(replica_a, key)
        exchange = replica_b.get(link, follow_redirects=False)
        assert exchange.status_code == 303
        session = exchange.cookies[COOKIE]
        assert replica_a.get("/v1/telemetry", headers=_cookie(session)).status_code == 200


def test_the_cookie_is_secure_over_https_or_when_configured(
    tmp_path: Path, release: threading.Event
) -> None:
    key = _add_key(tmp_path / "keys.json", "viewer", "view")
    for settings, base_url in (({}, "https://testserver"), ({"cookie_secure": True}, None)):
        app = _app(tmp_path, release, **settings)
        with TestClient(app, **({"base_url": base_url} if base_url else {})) as browser:
            exchange = browser.get(_link(browser, key), follow_redirects=False)
            flags = {p.strip().lower() for p in exchange.headers["set-cookie"].split(";")}
            assert "secure" in flags


def test_link_tokens_are_redacted_from_the_access_log() -> None:
    import logging

    record = logging.LogRecord(
        "uvicorn.access", logging.INFO, __file__, 1, '%s - "%s %s HTTP/%s" %d',
        ("127.0.0.1:5", "GET", "/dashboard?token=link.abc.123.sig&x=1&API_KEY=k3y", "1.1", 303),
        None,
    )  # fmt: skip
    assert RedactTokens().filter(record)
    assert "link.abc" not in record.getMessage() and "k3y" not in record.getMessage()
    assert "/dashboard?token=<redacted>&x=1&API_KEY=<redacted>" in record.getMessage()


# -- activeface keys --------------------------------------------------------------------------


def _keys_cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    status = main(["keys", *args])
    out, err = capsys.readouterr()
    return status, out, err


def test_the_keys_command_adds_lists_rotates_and_revokes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], release: threading.Event
) -> None:
    where = ("--keys-file", str(tmp_path / "keys.json"))
    status, out, _ = _keys_cli(capsys, "add", "--name", "drone-1", "--scope", "recognize", *where)
    assert status == 0
    key = out.strip()
    assert len(key) == 43 and out.count("\n") == 1
    status, out, _ = _keys_cli(capsys, "list", "--json", *where)
    listed = json.loads(out)
    assert listed["keys_file"] == where[1]
    (row,) = listed["keys"]
    assert row["name"] == "drone-1" and row["scope"] == "recognize" and row["created_at"]
    assert key not in out and "sha256" not in out
    with TestClient(_app(tmp_path, release)) as client:
        # Let through: 503 while models load, not 401/403.
        assert_error(client.post("/v1/detect", content=_jpeg(),
                                 headers={"X-API-Key": key, "Content-Type": "image/jpeg"}),
                     503, "not_ready")  # fmt: skip
        status, out, _ = _keys_cli(capsys, "rotate", "drone-1", *where)
        new_key = out.strip()
        assert status == 0 and new_key != key
        auth = {"Content-Type": "image/jpeg"}
        old = client.post("/v1/detect", content=_jpeg(), headers={**auth, "X-API-Key": key})
        assert_error(old, 403, "wrong_api_key")
        new = client.post("/v1/detect", content=_jpeg(), headers={**auth, "X-API-Key": new_key})
        assert new.status_code == 503
        assert _keys_cli(capsys, "revoke", "drone-1", *where)[0] == 0
        gone = client.post("/v1/detect", content=_jpeg(), headers={**auth, "X-API-Key": new_key})
        assert_error(gone, 403, "wrong_api_key")
    assert _keys_cli(capsys, "list", *where)[1] == ""


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["add", "--name", "drone-1", "--scope", "recognize"], "exists"),
        (["add", "--name", "../etc", "--scope", "view"], "invalid key name"),
        (["revoke", "nobody"], "no key named"),
        (["rotate", "nobody"], "no key named"),
    ],
)
def test_a_refused_keys_change_is_one_line_and_changes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], named: str
) -> None:
    keys_path = tmp_path / "keys.json"
    _add_key(keys_path, "drone-1", "recognize")
    before = keys_path.read_text()
    status, out, err = _keys_cli(capsys, *args, "--keys-file", str(keys_path))
    assert status == 2 and out == ""
    assert err.count("\n") == 1 and named in err and "Traceback" not in err
    assert keys_path.read_text() == before
