"""Bad input over real HTTP: a 4xx JSON error every time, never a 5xx or a traceback.

One real server process (default backend and detector: ONNX MMOD) with the real models. The
generated bodies are mostly undecodable, so they cost no model time; the few real images are
the valid variants (grayscale, RGBA, 16-bit, palette, WebP, CMYK, EXIF-rotated), which must be
identified as the person enrolled from the upright colour photo.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import schemathesis
from crafted_images import encode, png_declaring
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from activeface.process import ServerProcess
from activeface.samples import load_photo

pytestmark = pytest.mark.integration

# Server round trips vary with the shared CPU: no per-example deadline; no example database
# written into the working tree.
FUZZ = settings(
    max_examples=25,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)
BODY_LIMIT_BYTES = 10 * 1024 * 1024
IMAGE_ROUTES = ("/v1/identify", "/v1/detect")
SUPPORTED_TYPES = ("image/jpeg", "image/png", "image/webp")


def assert_json_error(
    response: httpx.Response, status: int | None = None, code: str | None = None
) -> str:
    """A 4xx with the service's error shape and no traceback; returns the error code."""
    assert 400 <= response.status_code < 500, (response.status_code, response.text[:300])
    if status is not None:
        assert response.status_code == status, response.text[:300]
    assert response.headers["content-type"].startswith("application/json"), response.headers
    assert "Traceback" not in response.text
    body = response.json()
    assert set(body) == {"error"}, body
    assert set(body["error"]) <= {"code", "message", "details"}, body
    assert isinstance(body["error"]["code"], str) and body["error"]["code"]
    assert isinstance(body["error"]["message"], str) and body["error"]["message"]
    if code is not None:
        assert body["error"]["code"] == code, body
    return str(body["error"]["code"])


def assert_image_answer(response: httpx.Response) -> None:
    """200 with a recognition body, or a typed 4xx error."""
    if response.status_code == 200:
        body = response.json()
        assert isinstance(body["faces"], list)
        assert body["image"]["width"] > 0 and body["image"]["height"] > 0
    else:
        assert_json_error(response)


def _jpeg_declaring(width: int, height: int) -> bytes:
    """SOI, a baseline SOF0 segment declaring ``width`` x ``height`` (one channel), EOI."""
    sof = b"\xff\xc0" + struct.pack(">HBHHB", 11, 8, height, width, 1) + b"\x01\x11\x00"
    return b"\xff\xd8" + sof + b"\xff\xd9"


def _webp_declaring(width: int, height: int) -> bytes:
    """A RIFF/WEBP file with only a VP8X chunk declaring the canvas size."""
    payload = b"\x00" * 4 + (width - 1).to_bytes(3, "little") + (height - 1).to_bytes(3, "little")
    body = b"WEBP" + b"VP8X" + struct.pack("<I", len(payload)) + payload
    return b"RIFF" + struct.pack("<I", len(body)) + body


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, api_key: str) -> Iterator[ServerProcess]:
    data_dir: Path = tmp_path_factory.mktemp("bad-input")
    with ServerProcess(data_dir, env={"ACTIVEFACE_API_KEY": api_key}) as process:
        yield process


@pytest.fixture(scope="module")
def small_seeds() -> list[bytes]:
    """Small real images (a 48x56 face) in every accepted format and several modes."""
    photo = load_photo("grace_hopper").resize((48, 56))
    exif = Image.Exif()
    exif[0x0112] = 6
    exif[0x010F] = "camera"
    seeds = [
        encode(photo, "JPEG"),
        encode(photo, "JPEG", exif=exif.tobytes(), progressive=True),
        encode(photo.convert("L"), "PNG"),
        encode(photo.convert("RGBA"), "PNG", exif=exif.tobytes()),
        encode(photo.convert("P"), "PNG"),
        encode(photo, "WEBP", exif=exif.tobytes()),
    ]
    return seeds


# -- generated bodies ------------------------------------------------------------------------


@FUZZ
@given(
    body=st.binary(max_size=4096),
    content_type=st.sampled_from(
        [*SUPPORTED_TYPES, "image/jpeg; charset=binary", "", "text/plain", "application/json"]
    ),
    route=st.sampled_from(IMAGE_ROUTES),
)
def test_random_bytes_get_a_json_4xx(
    http: httpx.Client, body: bytes, content_type: str, route: str
) -> None:
    headers = {"Content-Type": content_type} if content_type else {}
    response = http.post(route, content=body, headers=headers)
    code = assert_json_error(response)
    assert code in {"undecodable_image", "unsupported_media_type"}, code


@FUZZ
@given(
    seed_index=st.integers(0, 5),
    flips=st.lists(st.tuples(st.integers(0, 2**20), st.integers(0, 255)), max_size=8),
    keep=st.one_of(st.none(), st.integers(0, 2**20)),
    route=st.sampled_from(IMAGE_ROUTES),
)
def test_corrupted_images_are_decoded_or_refused(
    http: httpx.Client,
    small_seeds: list[bytes],
    seed_index: int,
    flips: list[tuple[int, int]],
    keep: int | None,
    route: str,
) -> None:
    """Byte flips and truncations of real images (headers, EXIF blocks, pixel data)."""
    data = bytearray(small_seeds[seed_index])
    for position, value in flips:
        # Most flips land in the first 400 bytes: the headers and the EXIF block.
        data[position % min(len(data), 400) if position % 2 else position % len(data)] = value
    if keep is not None:
        data = data[: keep % len(data)]
    response = http.post(route, content=bytes(data), headers={"Content-Type": "image/png"})
    assert_image_answer(response)


@settings(FUZZ, max_examples=15)
@given(
    width=st.one_of(st.integers(1, 40), st.integers(1, 3000)),
    height=st.one_of(st.integers(1, 40), st.integers(1, 3000)),
)
def test_tiny_and_extreme_images_have_no_faces(http: httpx.Client, width: int, height: int) -> None:
    """1x1 up to 3000x1: MMOD refused such shapes with a 500 before (ONNX Runtime raised)."""
    image = Image.new("RGB", (width, height), (120, 110, 100))
    response = http.post(
        "/v1/identify", content=encode(image, "PNG"), headers={"Content-Type": "image/png"}
    )
    assert response.status_code == 200, response.text[:300]
    assert response.json()["faces"] == []
    assert response.json()["image"] == {"width": width, "height": height}


@pytest.mark.parametrize(
    ("body", "status", "code"),
    [
        (png_declaring(0, 0), 422, "undecodable_image"),
        (png_declaring(0, 480), 422, "undecodable_image"),
        (_jpeg_declaring(0, 0), 422, "undecodable_image"),
        (png_declaring(100_000, 100_000), 413, "image_too_large"),
        (png_declaring(2**31 - 1, 2**31 - 1), 413, "image_too_large"),
        (png_declaring(40_001, 1000), 413, "image_too_large"),
        (_jpeg_declaring(65_000, 65_000), 413, "image_too_large"),
        (_webp_declaring(16_384, 16_384), 413, "image_too_large"),
        (png_declaring(7000, 5000), 422, "undecodable_image"),  # 35 MP declared, no pixels
        (_jpeg_declaring(6000, 6000), 422, "undecodable_image"),
        (b"\x89PNG\r\n\x1a\n", 422, "undecodable_image"),
        (b"\xff\xd8\xff", 422, "undecodable_image"),
        (b"RIFF\x00\x00\x00\x00WEBP", 422, "undecodable_image"),
    ],
    ids=[
        "png-0x0",
        "png-0x480",
        "jpeg-0x0",
        "png-10-gigapixel",
        "png-max-int",
        "png-just-over-limit",
        "jpeg-4-gigapixel",
        "webp-268-megapixel",
        "png-35mp-no-data",
        "jpeg-36mp-no-data",
        "png-magic-only",
        "jpeg-magic-only",
        "webp-magic-only",
    ],
)
def test_declared_dimensions_are_checked(
    http: httpx.Client, body: bytes, status: int, code: str
) -> None:
    for route in IMAGE_ROUTES:
        assert_json_error(
            http.post(route, content=body, headers={"Content-Type": "image/png"}), status, code
        )


def test_truncated_real_photos_are_undecodable(
    http: httpx.Client, hopper_jpeg: bytes, hopper_id: str
) -> None:
    png = encode(load_photo("grace_hopper"), "PNG")
    webp = encode(load_photo("grace_hopper"), "WEBP")
    for data, mime in [(hopper_jpeg, "image/jpeg"), (png, "image/png"), (webp, "image/webp")]:
        for fraction in (0.01, 0.3, 0.9):
            cut = data[: int(len(data) * fraction)]
            response = http.post("/v1/identify", content=cut, headers={"Content-Type": mime})
            assert_json_error(response, 422, "undecodable_image")


# -- valid variants of a real photo ----------------------------------------------------------


def _exif_rotated(photo: Image.Image, orientation: int) -> bytes:
    """``photo`` stored turned, with the EXIF orientation that turns it upright again."""
    stored = {
        3: photo.transpose(Image.Transpose.ROTATE_180),
        6: photo.transpose(Image.Transpose.ROTATE_90),
        8: photo.transpose(Image.Transpose.ROTATE_270),
        2: photo.transpose(Image.Transpose.FLIP_LEFT_RIGHT),
    }[orientation]
    exif = Image.Exif()
    exif[0x0112] = orientation
    return encode(stored, "JPEG", quality=92, exif=exif.tobytes())


def _variants() -> dict[str, tuple[bytes, str]]:
    photo = load_photo("grace_hopper")
    gray16 = np.asarray(photo.convert("L"), dtype=np.uint16) * 257
    rgba = photo.convert("RGBA")
    rgba.putalpha(Image.new("L", photo.size, 255))
    # A transparent frame around the face: composited on white, the face is unchanged.
    framed = Image.new("RGBA", (photo.width + 80, photo.height + 80), (0, 0, 0, 0))
    framed.paste(rgba, (40, 40))
    return {
        "grayscale-jpeg": (encode(photo.convert("L"), "JPEG"), "image/jpeg"),
        "grayscale-png": (encode(photo.convert("L"), "PNG"), "image/png"),
        "16-bit-png": (encode(Image.fromarray(gray16), "PNG"), "image/png"),
        "rgba-png-transparent-frame": (encode(framed, "PNG"), "image/png"),
        "palette-png": (
            encode(photo.convert("P", palette=Image.Palette.ADAPTIVE), "PNG"),
            "image/png",
        ),
        "webp": (encode(photo, "WEBP", quality=90), "image/webp"),
        "cmyk-jpeg": (encode(photo.convert("CMYK"), "JPEG"), "image/jpeg"),
        "exif-rotate-90": (_exif_rotated(photo, 6), "image/jpeg"),
        "exif-rotate-180": (_exif_rotated(photo, 3), "image/jpeg"),
        "exif-rotate-270": (_exif_rotated(photo, 8), "image/jpeg"),
        "exif-mirrored": (_exif_rotated(photo, 2), "image/jpeg"),
    }


VARIANTS = _variants()


@pytest.fixture(scope="module")
def upright_box(http: httpx.Client, hopper_jpeg: bytes, hopper_id: str) -> list[int]:
    response = http.post(
        "/v1/identify", content=hopper_jpeg, headers={"Content-Type": "image/jpeg"}
    )
    faces = response.json()["faces"]
    assert len(faces) == 1 and faces[0]["identity"] == "grace_hopper"
    return list(faces[0]["box"])


@pytest.mark.parametrize("name", list(VARIANTS))
def test_valid_variants_are_identified(
    http: httpx.Client, hopper_id: str, upright_box: list[int], name: str
) -> None:
    data, mime = VARIANTS[name]
    response = http.post("/v1/identify", content=data, headers={"Content-Type": mime})
    assert response.status_code == 200, response.text[:300]
    body = response.json()
    assert len(body["faces"]) == 1, body["faces"]
    face = body["faces"][0]
    assert face["identity"] == "grace_hopper", face
    assert face["identity_id"] == hopper_id
    photo = load_photo("grace_hopper")
    offset = 40 if name == "rgba-png-transparent-frame" else 0
    # Boxes are in the upright image: its size is the photo's, the face where it was.
    assert body["image"] == {"width": photo.width + 2 * offset, "height": photo.height + 2 * offset}
    box = [value - offset for value in face["box"]]
    # MMOD boxes move in steps of 8 px with the input, and by a pyramid level (1.2x: IoU 0.69)
    # where the default skips MMOD's top levels (docs/models.md): compare by overlap.
    assert _iou(box, upright_box) > 0.6, (box, upright_box)


def _iou(a: list[int], b: list[int]) -> float:
    width = min(a[2], b[2]) - max(a[0], b[0])
    height = min(a[3], b[3]) - max(a[1], b[1])
    inter = max(0, width) * max(0, height)
    area = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1])
    return inter / (area - inter)


def _tiff_ifd(entries: list[tuple[int, int, int, bytes]]) -> bytes:
    """A little-endian TIFF header and one IFD of (tag, type, count, 4-byte value) entries."""
    out = b"II*\x00" + struct.pack("<I", 8) + struct.pack("<H", len(entries))
    for tag, kind, count, value in entries:
        out += struct.pack("<HHI", tag, kind, count) + value
    return out + struct.pack("<I", 0)


def test_corrupt_exif_still_decodes_and_turns_upright(http: httpx.Client, hopper_id: str) -> None:
    """Orientation 6 next to XResolution stored as text instead of a rational.

    Pillow's ImageOps.exif_transpose raised TypeError rewriting that block: a 500 before.
    """
    exif = _tiff_ifd(
        [
            (0x0112, 3, 1, struct.pack("<HH", 6, 0)),  # orientation: SHORT 6
            (0x011A, 2, 3, b"72\x00\x00"),  # XResolution as ASCII "72"
        ]
    )
    stored = load_photo("grace_hopper").transpose(Image.Transpose.ROTATE_90)
    data = encode(stored, "JPEG", quality=92, exif=b"Exif\x00\x00" + exif)
    response = http.post("/v1/identify", content=data, headers={"Content-Type": "image/jpeg"})
    assert response.status_code == 200, response.text[:300]
    body = response.json()
    assert body["image"] == {"width": stored.height, "height": stored.width}
    assert [face["identity"] for face in body["faces"]] == ["grace_hopper"]


def test_dlib_mmod_skips_images_too_small_for_its_network() -> None:
    """dlib-bin's MMOD raised on sides under ~10 px (and once corrupted its heap): now no faces.

    The ONNX backend's case is covered over HTTP above (ONNX Runtime raised on sides <= 6 px).
    """
    from activeface.server.recognizer import DlibBackend

    backend = DlibBackend(detector="mmod")
    for height, width in [(1, 1), (7, 7), (200, 9), (9, 200), (1000, 9), (31, 400)]:
        assert backend.detect(np.full((height, width, 3), 100, dtype=np.uint8)) == []
    # Large enough images still run the network.
    assert len(backend.detect(np.asarray(load_photo("grace_hopper")))) == 1


# -- content types, multipart and sizes ------------------------------------------------------


@pytest.mark.parametrize(
    "content_type",
    [
        "text/plain",
        "application/json",
        "application/octet-stream",
        "image/gif",
        "image/svg+xml",
        "multipart/form-data",  # no boundary
        "multipart/form-data; boundary=abc",  # the body is not multipart
        "application/x-www-form-urlencoded",
        "image",
        ";;;",
    ],
)
def test_wrong_content_types_are_refused(
    http: httpx.Client, hopper_jpeg: bytes, content_type: str
) -> None:
    for route in IMAGE_ROUTES:
        response = http.post(route, content=hopper_jpeg, headers={"Content-Type": content_type})
        assert_json_error(response)


def test_identify_without_content_type_is_415(http: httpx.Client, hopper_jpeg: bytes) -> None:
    request = http.build_request("POST", "/v1/identify", content=hopper_jpeg)
    assert "content-type" not in request.headers  # httpx sends raw bytes without one
    assert_json_error(http.send(request), 415, "unsupported_media_type")


def test_multipart_oddities_get_json_errors(
    http: httpx.Client, auth: dict[str, str], hopper_id: str
) -> None:
    garbage = ("x.jpg", b"not an image", "image/jpeg")
    cases: list[tuple[str, dict[str, Any], str]] = [
        # identify: the image field is text, missing, or empty
        (
            "/v1/identify",
            {"data": {"image": "text"}, "files": {"other": garbage}},
            "undecodable_image",
        ),
        ("/v1/identify", {"files": {"image": ("e.jpg", b"", "image/jpeg")}}, "undecodable_image"),
        # enrolment: no images, images as text, no name, garbage image
        ("/v1/identities", {"data": {"name": "n"}, "files": {"other": garbage}}, "invalid_request"),
        (
            "/v1/identities",
            {"data": {"name": "n", "images": "text"}, "files": {"o": garbage}},
            "invalid_request",
        ),
        ("/v1/identities", {"files": {"images": garbage}}, "invalid_request"),
        (
            "/v1/identities",
            {"data": {"name": "n"}, "files": {"images": garbage}},
            "undecodable_image",
        ),
        (f"/v1/identities/{hopper_id}/images", {"files": {"images": garbage}}, "undecodable_image"),
        (f"/v1/identities/{hopper_id}/images", {"files": {"other": garbage}}, "invalid_request"),
        ("/v1/identities/nope/images", {"files": {"images": garbage}}, "identity_not_found"),
    ]
    for route, kwargs, code in cases:
        assert_json_error(http.post(route, headers=auth, **kwargs), code=code)


def test_malformed_multipart_bodies_get_json_errors(
    http: httpx.Client, auth: dict[str, str], hopper_id: str
) -> None:
    bodies = [
        b'--abc\r\nContent-Disposition: form-data; name="image"\r\n\r\n',  # never ends
        b"--abc\r\nno headers at all",
        b"--abc--\r\n",
        b'--zzz\r\nContent-Disposition: form-data; name="image"; filename="a"\r\n\r\nx\r\n--zzz--',
        b"\xff\xfe" * 100,
        b'--abc\r\nContent-Disposition: form-data; name="name"\r\n\r\n\xff\xfe\xfd\r\n--abc--\r\n',
    ]
    for route in ("/v1/identify", "/v1/identities", f"/v1/identities/{hopper_id}/images"):
        for body in bodies:
            response = http.post(
                route,
                content=body,
                headers={**auth, "Content-Type": "multipart/form-data; boundary=abc"},
            )
            assert_json_error(response)


def test_non_utf8_name_is_refused(http: httpx.Client, auth: dict[str, str]) -> None:
    boundary = "b0undary"
    body = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="name"\r\n\r\n'.encode()
        + b"\xff\xfe\x00bad"
        + f'\r\n--{boundary}\r\nContent-Disposition: form-data; name="images"; '
        f'filename="a.jpg"\r\nContent-Type: image/jpeg\r\n\r\n'.encode()
        + b"garbage"
        + f"\r\n--{boundary}--\r\n".encode()
    )
    response = http.post(
        "/v1/identities",
        content=body,
        headers={**auth, "Content-Type": f"multipart/form-data; boundary={boundary}"},
    )
    # Undecodable bytes read as Latin-1: the NUL makes the name invalid before any image work.
    assert_json_error(response, 422, "invalid_name")


def test_oversized_uploads_are_413(
    http: httpx.Client, auth: dict[str, str], hopper_id: str
) -> None:
    big = b"\xff\xd8\xff" + bytes(BODY_LIMIT_BYTES + 1024)
    files = [("images", ("big.jpg", big, "image/jpeg"))]
    assert_json_error(
        http.post("/v1/identities", data={"name": "big"}, files=files, headers=auth),
        413,
        "payload_too_large",
    )
    assert_json_error(
        http.post(f"/v1/identities/{hopper_id}/images", files=files, headers=auth),
        413,
        "payload_too_large",
    )
    assert_json_error(
        http.post("/v1/identify", files={"image": ("big.jpg", big, "image/jpeg")}),
        413,
        "payload_too_large",
    )


def test_streamed_multipart_over_the_limit_is_413(http: httpx.Client, auth: dict[str, str]) -> None:
    """No Content-Length: the limit is enforced while the form is being parsed."""
    boundary = "streamed"
    head = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="name"\r\n\r\nbig\r\n'
        f'--{boundary}\r\nContent-Disposition: form-data; name="images"; filename="b.jpg"\r\n'
        "Content-Type: image/jpeg\r\n\r\n"
    ).encode()

    def chunks() -> Iterator[bytes]:
        yield head
        for _ in range(12):
            yield bytes(1024 * 1024)
        yield f"\r\n--{boundary}--\r\n".encode()

    response = http.post(
        "/v1/identities",
        content=chunks(),
        headers={**auth, "Content-Type": f"multipart/form-data; boundary={boundary}"},
    )
    assert_json_error(response, 413, "payload_too_large")


def test_too_many_parts_are_refused(http: httpx.Client, auth: dict[str, str]) -> None:
    files = [("images", (f"{i}.jpg", b"x", "image/jpeg")) for i in range(1100)]
    response = http.post("/v1/identities", data={"name": "many"}, files=files, headers=auth)
    assert_json_error(response)


# -- names -----------------------------------------------------------------------------------

_CONTROL = st.characters(categories=["Cc", "Cf", "Co", "Cn"], exclude_characters="\r\n")


@st.composite
def _invalid_names(draw: st.DrawFn) -> str:
    kind = draw(st.sampled_from(["blank", "control", "long"]))
    if kind == "blank":
        return draw(st.text(alphabet=" \t", max_size=5))
    if kind == "control":
        text = draw(st.text(min_size=1, max_size=20).filter(lambda t: t.strip()))
        at = draw(st.integers(0, len(text)))
        return text[:at] + draw(_CONTROL) + "x" + text[at:]
    return "n" * draw(st.integers(101, 5000))


@FUZZ
@given(name=_invalid_names())
def test_invalid_names_are_422(http: httpx.Client, auth: dict[str, str], name: str) -> None:
    files = [("images", ("x.jpg", b"not an image", "image/jpeg"))]
    response = http.post("/v1/identities", data={"name": name}, files=files, headers=auth)
    # FastAPI reads an empty form field as a missing one.
    assert_json_error(response, 422, "invalid_request" if name == "" else "invalid_name")


@FUZZ
@given(name=st.text(max_size=200))
def test_any_name_gets_a_typed_answer(http: httpx.Client, auth: dict[str, str], name: str) -> None:
    """Any text at all: refused as a name or (a valid name) for its undecodable image."""
    files = [("images", ("x.jpg", b"not an image", "image/jpeg"))]
    response = http.post("/v1/identities", data={"name": name}, files=files, headers=auth)
    assert_json_error(response, 422)


def test_rejected_requests_stored_nothing(http: httpx.Client, hopper_id: str) -> None:
    """Runs after the generated enrolments above (file order): only the fixture's identity."""
    listed = http.get("/v1/identities").json()["identities"]
    assert [(item["name"], item["num_images"]) for item in listed] == [("grace_hopper", 1)]


# -- the whole OpenAPI document, generated by schemathesis -----------------------------------


@pytest.fixture(scope="module")
def api_schema(server: ServerProcess) -> Any:
    schema = schemathesis.openapi.from_url(f"{server.url}/openapi.json")
    schema.config.generation.update(max_examples=12, deterministic=True)
    return schema


# Event streams never end: a generated request to one would wait forever.
schema = schemathesis.pytest.from_fixture("api_schema").exclude(path_regex=r"/stream$")


@schema.parametrize()
@settings(deadline=None, database=None, suppress_health_check=list(HealthCheck))
def test_openapi_operations_never_fail_on_generated_requests(
    case: schemathesis.Case, api_key: str
) -> None:
    """Every documented operation with generated (valid and invalid) parameters and bodies."""
    response = case.call(headers={"X-API-Key": api_key}, timeout=120)
    assert response.status_code < 500, (
        case.method,
        case.path,
        response.status_code,
        response.text[:300],
    )
    assert "Traceback" not in response.text
    if response.status_code >= 400:
        body = response.json()
        assert set(body) == {"error"} and body["error"]["code"] and body["error"]["message"], body
