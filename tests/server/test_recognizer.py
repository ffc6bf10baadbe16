"""The real dlib models on real photos: detection, landmarks, alignment and embeddings."""

from __future__ import annotations

import numpy as np
import pytest

from activeface.samples import framed, load_photo, to_array, variant
from activeface.server.recognizer import DlibBackend, Recognizer


@pytest.fixture(scope="module")
def hog() -> Recognizer:
    return Recognizer(DlibBackend(detector="hog"))


def _embedding(recognizer: Recognizer, image: np.ndarray) -> np.ndarray:
    faces = recognizer.run(image).faces
    assert faces, "expected a face"
    assert faces[0].embedding is not None
    return faces[0].embedding


def test_pipeline_finds_one_face_with_five_landmarks_inside_its_box(hog: Recognizer) -> None:
    result = hog.run(to_array(load_photo("grace_hopper")))
    assert len(result.faces) == 1
    face = result.faces[0]
    assert face.landmarks.shape == (5, 2)
    d = face.detection
    assert (face.landmarks[:, 0] >= d.x1).all() and (face.landmarks[:, 0] <= d.x2).all()
    assert (face.landmarks[:, 1] >= d.y1).all() and (face.landmarks[:, 1] <= d.y2).all()
    assert face.embedding is not None and face.embedding.shape == (128,)
    assert result.detect_ms > 0 and result.embed_ms > 0


def test_same_person_is_close_and_strangers_are_far(hog: Recognizer) -> None:
    hopper = _embedding(hog, to_array(load_photo("grace_hopper")))
    hopper_again = _embedding(hog, to_array(variant(load_photo("grace_hopper"))))
    collins = _embedding(hog, to_array(load_photo("eileen_collins")))
    assert float(np.linalg.norm(hopper - hopper_again)) < 0.4
    assert float(np.linalg.norm(hopper - collins)) > 0.6


def test_faces_come_largest_first(hog: Recognizer) -> None:
    small = load_photo("grace_hopper").resize((256, 300))
    canvas = framed(load_photo("grace_hopper"), 1400, 600)
    canvas.paste(small, (0, 0))
    faces = hog.run(to_array(canvas)).faces
    assert len(faces) == 2
    assert faces[0].detection.area_px > faces[1].detection.area_px


def test_blank_image_has_no_faces(hog: Recognizer) -> None:
    assert hog.run(np.full((240, 320, 3), 127, dtype=np.uint8)).faces == []


def test_mmod_detector_finds_the_face_the_hog_detector_finds(hog: Recognizer) -> None:
    image = to_array(load_photo("grace_hopper").resize((384, 450)))
    mmod_faces = Recognizer(DlibBackend(detector="mmod")).run(image, embed=False).faces
    hog_faces = hog.run(image, embed=False).faces
    assert len(mmod_faces) == len(hog_faces) == 1
    a, b = mmod_faces[0].detection, hog_faces[0].detection
    inter = max(0, min(a.x2, b.x2) - max(a.x1, b.x1)) * max(0, min(a.y2, b.y2) - max(a.y1, b.y1))
    assert inter / (a.area_px + b.area_px - inter) > 0.5
    assert mmod_faces[0].embedding is None


def test_hog_mmod_runs_mmod_only_where_hog_finds_nothing() -> None:
    from activeface.server.recognizer import Detection, _DlibStages

    stages = _DlibStages(upsample=0)
    fake_mmod_calls: list[tuple[int, ...]] = []
    fake_box = Detection(1, 2, 30, 40, 0.9)

    def fake_mmod(image: np.ndarray) -> list[Detection]:
        fake_mmod_calls.append(image.shape)
        return [fake_box]

    photo = to_array(load_photo("grace_hopper").resize((384, 450)))
    blank = np.full((200, 200, 3), 127, dtype=np.uint8)
    assert stages.detect(photo, "hog+mmod", fake_mmod) == stages.detect_hog(photo)
    assert fake_mmod_calls == []
    assert stages.detect(blank, "hog+mmod", fake_mmod) == [fake_box]
    assert stages.detect(blank, "hog", fake_mmod) == []
    assert stages.detect(photo, "mmod", fake_mmod) == [fake_box]
    assert len(fake_mmod_calls) == 2
