"""Per-request ``min_face_px`` and ``max_faces`` on /v1/identify and /v1/detect: the largest faces
first, the smaller ones dropped, and values outside the server's bounds refused with a 422 JSON
error before the image is read."""

from __future__ import annotations

import httpx
import pytest
from PIL import Image

from activeface.client.http import RecognitionClient, ServiceError
from activeface.process import ServerProcess
from activeface.samples import load_photo, to_jpeg

JPEG = {"Content-Type": "image/jpeg"}


@pytest.fixture(scope="module")
def two_people_jpeg() -> bytes:
    """Grace Hopper's face about twice the height of Eileen Collins', side by side."""
    canvas = Image.new("RGB", (960, 540), (128, 128, 128))
    hopper, collins = load_photo("grace_hopper"), load_photo("eileen_collins")
    canvas.paste(hopper.resize((int(hopper.width * 500 / hopper.height), 500)), (20, 20))
    canvas.paste(collins.resize((int(collins.width * 260 / collins.height), 260)), (640, 200))
    return to_jpeg(canvas)


def _heights(body: dict[str, object]) -> list[int]:
    faces = body["faces"]
    assert isinstance(faces, list)
    return [face["box"][3] - face["box"][1] for face in faces]


@pytest.mark.parametrize("route", ["/v1/detect", "/v1/identify"])
def test_the_largest_faces_first_and_no_more_than_asked(
    http: httpx.Client, two_people_jpeg: bytes, route: str
) -> None:
    every = http.post(route, content=two_people_jpeg, headers=JPEG)
    assert every.status_code == 200, every.text
    heights = _heights(every.json())
    assert len(heights) == 2 and heights[0] > 1.5 * heights[1]
    one = http.post(route, params={"max_faces": 1}, content=two_people_jpeg, headers=JPEG).json()
    assert _heights(one) == heights[:1]
    # Faces below the requested size are not returned; at or above it they are.
    between = (heights[0] + heights[1]) // 2
    large = http.post(route, params={"min_face_px": between}, content=two_people_jpeg, headers=JPEG)
    # Grace Hopper's (left) alone; its box may come from another pyramid level than before.
    [kept] = large.json()["faces"]
    x1, y1, x2, y2 = kept["box"]
    assert x2 < 480 and min(x2 - x1, y2 - y1) >= between
    # Below the server's floor-free default, 40 px also starts detection there (the HOG band,
    # docs/models.md): both faces again, largest first, boxes from that detector.
    small = http.post(route, params={"min_face_px": 40}, content=two_people_jpeg, headers=JPEG)
    small_heights = _heights(small.json())
    assert len(small_heights) == 2 and small_heights == sorted(small_heights, reverse=True)


@pytest.mark.parametrize("route", ["/v1/detect", "/v1/identify"])
@pytest.mark.parametrize(
    ("params", "code"),
    [
        ({"max_faces": 0}, "invalid_request"),
        ({"max_faces": -3}, "invalid_request"),
        ({"max_faces": "many"}, "invalid_request"),
        ({"max_faces": 17}, "invalid_parameter"),  # above the server's --max-faces (16)
        ({"min_face_px": -1}, "invalid_request"),
        ({"min_face_px": 1.5}, "invalid_request"),
        ({"min_face_px": 10**6}, "invalid_request"),
    ],
)
def test_a_bad_bound_is_a_422_with_a_json_error(
    http: httpx.Client, route: str, params: dict[str, object], code: str
) -> None:
    # The body is not even an image: the parameters are refused before it is read.
    response = http.post(route, params=params, content=b"not read", headers=JPEG)
    assert response.status_code == 422, response.text
    error = response.json()["error"]
    assert error["code"] == code and "Traceback" not in response.text
    assert next(iter(params)) in error["message"]


def test_the_python_client_passes_the_bounds(
    server: ServerProcess, api_key: str, two_people_jpeg: bytes
) -> None:
    with RecognitionClient(server.url, api_key=api_key) as client:
        assert len(client.identify(two_people_jpeg).faces) == 2
        assert len(client.identify(two_people_jpeg, max_faces=1).faces) == 1
        assert len(client.detect(two_people_jpeg, max_faces=1).faces) == 1
        with pytest.raises(ServiceError) as refused:
            client.detect(two_people_jpeg, max_faces=99)
    assert (refused.value.status, refused.value.code) == (422, "invalid_parameter")
