"""``GET /v1/identities`` pages (a real server on the test run's PostgreSQL; the identities are
enrolled beside it by this process, as another replica would): every identity exactly once,
the total from the store, and bad ``limit`` / ``cursor`` values refused with the JSON error
body."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import httpx
import numpy as np
import pytest

from activeface.process import ServerProcess
from activeface.server.gallery.gallery import Gallery, open_store
from activeface.server.recognizer import DLIB_RESNET_MODEL_ID

if TYPE_CHECKING:
    from postgres import PostgresCluster

pytestmark = pytest.mark.integration

IDENTITIES = 2500


@pytest.fixture(scope="module")
def paged(
    tmp_path_factory: pytest.TempPathFactory, postgres_cluster: PostgresCluster, api_key: str
) -> Iterator[tuple[httpx.Client, list[str]]]:
    url = postgres_cluster.create_database()
    data_dir: Path = tmp_path_factory.mktemp("paging")
    vectors = np.random.default_rng(7).normal(size=(IDENTITIES, 128)).astype(np.float32)
    writer = Gallery(open_store(url), index="exact")
    with ServerProcess(
        data_dir,
        extra_args=["--detector", "hog", "--gallery", url],
        env={"ACTIVEFACE_API_KEY": api_key},
    ) as server:
        people = [(f"person {i:05d}", vectors[i][None, :]) for i in range(IDENTITIES)]
        ids = [record.id for record in writer.enroll_many(people, DLIB_RESNET_MODEL_ID)]
        with httpx.Client(
            base_url=server.url, headers={"X-API-Key": api_key}, timeout=60
        ) as client:
            yield client, ids
    writer.close()


def test_pages_return_every_identity_once_with_the_stores_total(
    paged: tuple[httpx.Client, list[str]],
) -> None:
    client, ids = paged
    seen: list[str] = []
    params: dict[str, str | int] = {"limit": 1000}
    pages = 0
    while True:
        response = client.get("/v1/identities", params=params)
        assert response.status_code == 200, response.text
        page = response.json()
        assert page["total"] == IDENTITIES
        assert len(page["identities"]) <= 1000
        seen += [item["id"] for item in page["identities"]]
        pages += 1
        if page["next_cursor"] is None:
            break
        params["cursor"] = page["next_cursor"]
    assert pages == 3 and len(seen) == len(set(seen)) and set(seen) == set(ids)
    assert seen == ids  # enrolment order
    first = client.get("/v1/identities").json()  # no limit: the default page
    assert len(first["identities"]) == 100 and first["next_cursor"] is not None


@pytest.mark.parametrize(
    ("params", "status", "code"),
    [
        ({"limit": 0}, 422, "invalid_request"),
        ({"limit": 1001}, 422, "invalid_request"),
        ({"limit": "ten"}, 422, "invalid_request"),
        ({"cursor": "%%%"}, 400, "invalid_cursor"),
        ({"cursor": "bm90IGEgY3Vyc29y"}, 400, "invalid_cursor"),
        ({"cursor": "x" * 513}, 422, "invalid_request"),
    ],
)
def test_bad_paging_values_are_refused(
    paged: tuple[httpx.Client, list[str]], params: dict[str, str | int], status: int, code: str
) -> None:
    client, _ = paged
    response = client.get("/v1/identities", params=params)
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith("application/json")
    assert set(response.json()) == {"error"} and response.json()["error"]["code"] == code


def test_a_forged_cursor_is_refused_and_a_handed_out_one_is_not(
    paged: tuple[httpx.Client, list[str]],
) -> None:
    """A cursor is the gallery's position signed by the server (server/cursors.py): a position
    written by a client, a signature of another service, or an edited cursor is 400."""
    from datetime import datetime, timezone

    from activeface.server.cursors import sign_cursor
    from activeface.server.gallery.store import encode_cursor

    client, ids = paged
    first = client.get("/v1/identities", params={"limit": 10}).json()
    handed_out = first["next_cursor"]
    assert client.get("/v1/identities", params={"cursor": handed_out}).status_code == 200
    # The position just before the 2000th identity, as a client could write it.
    position = encode_cursor(datetime(2000, 1, 1, tzinfo=timezone.utc), ids[1999])
    inner, _, signature = handed_out.rpartition(".")
    edited = inner[:-2] + ("A" if inner[-2] != "A" else "B") + inner[-1]
    for forged in (
        position,
        sign_cursor(b"another service's key, not ours!", position),
        f"{position}.{signature}",
        f"{edited}.{signature}",
        handed_out + "x",
        "." + signature,
    ):
        response = client.get("/v1/identities", params={"cursor": forged})
        assert response.status_code == 400, (forged, response.text)
        assert response.json()["error"]["code"] == "invalid_cursor"
