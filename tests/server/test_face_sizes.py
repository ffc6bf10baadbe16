"""The server's default detector on the shipped photos' faces from 40 px, on images of 320x240 to
1920x1080: recall, empty backgrounds, and a group of people each identified (issue #33)."""

from __future__ import annotations

import itertools
from collections.abc import Iterator

import pytest
from face_scenes import PHOTO_FACE_BOX, PastedFace, background, paste_face
from fastapi.testclient import TestClient
from PIL import Image
from waiting import within

from activeface.samples import load_photo, to_array, to_jpeg, variant
from activeface.server.app import create_app
from activeface.server.onnx.model_cache import ensure_models
from activeface.server.recognizer import OnnxBackend, Recognizer, create_backend
from activeface.server.settings import ServerSettings

pytestmark = pytest.mark.slow

FACE_HEIGHTS_PX = (40, 50, 60, 80)
IMAGE_SIZES = ((320, 240), (640, 480), (1280, 720), (1920, 1080))
PEOPLE = tuple(PHOTO_FACE_BOX)
#: Where a face goes, as fractions of the image's width and height (one per case, in turn).
PLACES = ((0.5, 0.5), (0.25, 0.35), (0.72, 0.62), (0.4, 0.7), (0.8, 0.3))
ADMIN_KEY = "test-admin-key"


@pytest.fixture(scope="module")
def settings(tmp_path_factory: pytest.TempPathFactory) -> ServerSettings:
    """The server's defaults (detector, upsample, detection copy size) with `--min-face-px 40`:
    the HOG band (docs/models.md, Detector settings; not yet the default, for its cost)."""
    return ServerSettings(
        data_dir=tmp_path_factory.mktemp("data"), api_key=ADMIN_KEY, min_face_px=40
    )


@pytest.fixture(scope="module")
def recognizer(settings: ServerSettings) -> Recognizer:
    return Recognizer(create_backend(settings), settings.detect_max_pixels)


def _boxes(recognizer: Recognizer, image: Image.Image) -> list[tuple[int, int, int, int]]:
    faces = recognizer.run(to_array(image), embed=False).faces
    return [(f.detection.x1, f.detection.y1, f.detection.x2, f.detection.y2) for f in faces]


def test_the_photos_faces_are_where_the_scenes_expect_them(settings: ServerSettings) -> None:
    every_level = Recognizer(OnnxBackend(ensure_models(settings.cache_dir)))  # MMOD, as dlib
    for person, box in PHOTO_FACE_BOX.items():
        (found,) = _boxes(every_level, load_photo(person))
        assert max(abs(a - b) for a, b in zip(found, box, strict=True)) <= 3


def _one_face_scenes() -> Iterator[tuple[str, Image.Image, PastedFace]]:
    cases = itertools.product(FACE_HEIGHTS_PX, IMAGE_SIZES, PEOPLE, (False, True))
    for index, (face_px, (width, height), person, mirrored) in enumerate(cases):
        canvas = background(width, height, seed=index)
        fx, fy = PLACES[index % len(PLACES)]
        pasted = paste_face(canvas, person, face_px, (fx * width, fy * height), mirrored)
        label = f"{person}{' mirrored' if mirrored else ''} {face_px} px in {width}x{height}"
        yield label, canvas, pasted


def test_faces_from_40_px_are_found_on_images_of_every_size(recognizer: Recognizer) -> None:
    missed, strays, total = [], [], 0
    for label, image, pasted in _one_face_scenes():
        boxes = _boxes(recognizer, image)
        total += 1
        if not any(pasted.holds(box) for box in boxes):
            missed.append(label)
        strays += [f"{label}: {box}" for box in boxes if not pasted.holds(box)]
    assert len(missed) <= 0.05 * total, f"missed {len(missed)} of {total}: {missed}"
    assert strays == []


@pytest.mark.parametrize("size", IMAGE_SIZES, ids=[f"{w}x{h}" for w, h in IMAGE_SIZES])
def test_an_image_without_a_face_stays_empty(recognizer: Recognizer, size: tuple[int, int]) -> None:
    width, height = size
    for seed, cell_px in enumerate((4, 16, 64)):
        assert _boxes(recognizer, background(width, height, seed + 100, cell_px)) == []
    # The photos' clothes and backdrops without their faces, tiled over the image.
    for person, (_, _, _, face_bottom) in PHOTO_FACE_BOX.items():
        photo = load_photo(person)
        below_face = photo.crop((0, face_bottom + 10, photo.width, photo.height))
        tiled = Image.new("RGB", size)
        for x, y in itertools.product(
            range(0, width, below_face.width), range(0, height, below_face.height)
        ):
            tiled.paste(below_face, (x, y))
        assert _boxes(recognizer, tiled) == [], person


def _group(width: int, height: int) -> tuple[Image.Image, list[PastedFace]]:
    """Six faces of ~55 px (52-58), both people at three sizes, some mirrored, in a 3x2 grid."""
    canvas = background(width, height, seed=7)
    faces = []
    layout = itertools.product(PEOPLE, ((52, False), (55, True), (58, False)))
    for index, (person, (face_px, mirrored)) in enumerate(layout):
        column, row = index % 3, index // 3
        centre = ((column + 0.5) * width / 3, (row + 0.4) * height / 2)
        faces.append(paste_face(canvas, person, face_px, centre, mirrored))
    return canvas, faces


@pytest.fixture(scope="module")
def client(settings: ServerSettings) -> Iterator[TestClient]:
    """The service with its defaults, both people enrolled from another image of them (each
    photo re-framed, mirrored, tilted and relit: :func:`variant`)."""
    with TestClient(create_app(settings), headers={"X-API-Key": ADMIN_KEY}) as client:
        within(120, lambda: client.get("/readyz").status_code == 200, poll_s=0.1)
        for person in PEOPLE:
            enrolled = client.post(
                "/v1/identities",
                data={"name": person},
                files=[("images", ("v.jpg", to_jpeg(variant(load_photo(person))), "image/jpeg"))],
            )
            assert enrolled.status_code == 201, enrolled.text
        yield client


@pytest.mark.parametrize("size", [(640, 480), (1280, 720)], ids=["640x480", "1280x720"])
def test_every_face_of_a_group_is_detected_and_identified(
    client: TestClient, size: tuple[int, int]
) -> None:
    image, pasted = _group(*size)
    jpeg = to_jpeg(image)
    body = client.post("/v1/identify", content=jpeg, headers={"Content-Type": "image/jpeg"})
    assert body.status_code == 200, body.text
    faces = body.json()["faces"]
    assert len(faces) == len(pasted)
    for expected in pasted:
        (match,) = [face for face in faces if expected.holds(tuple(face["box"]))]
        assert match["identity"] == expected.person, match
    # The quality hints, largest first.
    sizes = [face["face_px"] for face in faces]
    assert sizes == sorted(sizes, reverse=True)
    for face in faces:
        x1, y1, x2, y2 = face["box"]
        assert face["face_px"] == min(x2 - x1, y2 - y1)
        assert face["detected_by"] in ("mmod", "hog") and face["detection_score"] > 0
    detected = client.post("/v1/detect", content=jpeg, headers={"Content-Type": "image/jpeg"})
    assert [face["box"] for face in detected.json()["faces"]] == [face["box"] for face in faces]
