"""The real dlib models on real photos: detection, landmarks, alignment and embeddings."""

from __future__ import annotations

import numpy as np
import pytest
from face_scenes import background, paste_face

from activeface.samples import framed, load_photo, to_array, variant
from activeface.server.recognizer import Detection, DlibBackend, Recognizer, hog_levels_skipped

pytestmark = pytest.mark.slow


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
    fake_box = Detection(1, 2, 30, 40, 0.9, "mmod")

    def fake_mmod(image: np.ndarray, min_face_px: float) -> list[Detection]:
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


def _iou(a: Detection, b: Detection) -> float:
    inter = max(0, min(a.x2, b.x2) - max(a.x1, b.x1)) * max(0, min(a.y2, b.y2) - max(a.y1, b.y1))
    return inter / (a.area_px + b.area_px - inter)


def test_hog_skips_only_levels_below_the_minimum_face_size() -> None:
    assert hog_levels_skipped(0, 1) == 0
    assert hog_levels_skipped(40, 1) == 0  # 80 px at 2x: the first level is the one needed
    # Each skipped level's boxes (80 px x 1.2**k, at 2x) are smaller than the bound, and the
    # first kept one is the slack level just below it.
    for min_face_px in (60, 100, 250):
        skipped = hog_levels_skipped(min_face_px, 1)
        assert skipped > 0
        assert 80 * 1.2**skipped < 2 * min_face_px <= 80 * 1.2 ** (skipped + 1)


@pytest.mark.parametrize("backend", ["dlib-hog", "onnx-hog+mmod"])
def test_a_minimum_face_size_still_finds_a_face_above_it(backend: str) -> None:
    """The speed hint: levels that only find smaller faces are skipped, the face stays (its
    cost is measured by `bench cache`, not here)."""
    from activeface.paths import default_cache_dir
    from activeface.server.onnx.model_cache import ensure_models
    from activeface.server.recognizer import OnnxBackend

    upsampled: DlibBackend | OnnxBackend = (
        DlibBackend(detector="hog", upsample=1)
        if backend == "dlib-hog"
        else OnnxBackend(ensure_models(default_cache_dir()), detector="hog+mmod", upsample=1)
    )
    recognizer = Recognizer(upsampled)
    image = to_array(load_photo("grace_hopper").resize((384, 450)))
    full = recognizer.run(image).faces
    hinted = recognizer.run(image, min_face_px=120).faces
    assert len(full) == len(hinted) == 1
    assert _iou(full[0].detection, hinted[0].detection) > 0.6  # same face, other level
    assert full[0].embedding is not None and hinted[0].embedding is not None
    assert float(np.linalg.norm(full[0].embedding - hinted[0].embedding)) < 0.1
    # A bound far above the face's size: no level searched can hold it.
    assert recognizer.run(image, min_face_px=2000).faces == []


def test_mmod_on_onnx_skips_levels_below_a_per_call_minimum() -> None:
    from activeface.paths import default_cache_dir
    from activeface.server.onnx.model_cache import ensure_models
    from activeface.server.onnx.runtime import MmodDetector

    detector = MmodDetector(ensure_models(default_cache_dir())["mmod"], 1)
    assert detector.level_range(10) == (0, 9)
    first, _ = detector.level_range(10, min_face_size=200)
    assert first > 0 and 80 * 1.2**first < 200 <= 80 * 1.2 ** (first + 1)
    image = to_array(load_photo("grace_hopper").resize((384, 450)))
    (face,) = detector.detect(image)
    (pruned,) = detector.detect(image, min_face_px=120)
    box, pruned_box = Detection(*face[:4], 1.0, "mmod"), Detection(*pruned[:4], 1.0, "mmod")
    assert _iou(box, pruned_box) > 0.6  # the same face, found at a neighbouring level


def test_a_pruned_mmod_run_shrinks_the_arena_by_the_image_it_detects_on(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A large image pruned to a first level under 1 MP still gives its arena back (the HOG
    band's pruned 1920x1080 copy kept ~0.4 GB, #33); a 640x480 image keeps it for reuse."""
    from activeface.paths import default_cache_dir
    from activeface.server.onnx import runtime
    from activeface.server.onnx.model_cache import ensure_models

    shrunk: list[tuple[int, bool]] = []
    run_scores = runtime._run_scores

    def recording(session: object, rgb: np.ndarray, shrink_arena: bool) -> np.ndarray:
        shrunk.append((rgb.shape[0] * rgb.shape[1], shrink_arena))
        return run_scores(session, rgb, shrink_arena)  # type: ignore[arg-type]

    monkeypatch.setattr(runtime, "_run_scores", recording)
    detector = runtime.MmodDetector(ensure_models(default_cache_dir())["mmod"], 1)
    for width, height in ((1280, 960), (640, 480)):
        detector.detect(to_array(framed(load_photo("grace_hopper"), width, height)), 0, 120)
    (large_level_px, large_shrunk), (_, small_shrunk) = shrunk
    assert large_level_px < 1_000_000 < 1280 * 960  # the run itself is under the threshold
    assert large_shrunk and not small_shrunk


def test_a_large_image_is_detected_on_a_bounded_copy_and_embedded_from_its_own_pixels(
    hog: Recognizer,
) -> None:
    """A 2400x1800 image detected on a 640x480 copy: the box comes back in the image's own
    pixels, the landmarks and embedding come from them (as from the full-size detection)."""
    image = to_array(framed(load_photo("grace_hopper"), 2400, 1800))
    full = hog.run(image).faces
    bounded = Recognizer(hog.backend, detect_max_pixels=640 * 480).run(image).faces
    assert len(full) == len(bounded) == 1
    box_full, box_bounded = full[0].detection, bounded[0].detection
    side = box_full.x2 - box_full.x1
    for a, b in zip(
        (box_full.x1, box_full.y1, box_full.x2, box_full.y2),
        (box_bounded.x1, box_bounded.y1, box_bounded.x2, box_bounded.y2),
        strict=True,
    ):
        assert abs(a - b) <= 0.15 * side  # detected at another scale: close, not equal
    landmark_shift = np.abs(full[0].landmarks - bounded[0].landmarks).max()
    assert landmark_shift <= 0.05 * side
    assert bounded[0].embedding is not None and full[0].embedding is not None
    # The same person by a wide margin (cut-off 0.6): the boxes differ a little, and so do the
    # landmarks fitted in them.
    assert float(np.linalg.norm(bounded[0].embedding - full[0].embedding)) < 0.15


def test_below_mmods_window_the_hog_band_adds_the_small_faces_mmod_does_not_find() -> None:
    """The one rule (``_DlibStages.detect``): the smallest face searched for, the backend's or
    the call's, prunes MMOD and, below MMOD's 80 px window, adds HOG upsampled once."""
    from activeface.server.recognizer import BAND_MMOD_MIN_FACE_PX, _DlibStages

    mmod_floors: list[float] = []
    mmod_boxes: list[Detection] = []

    def fake_mmod(image: np.ndarray, min_face_px: float) -> list[Detection]:
        mmod_floors.append(min_face_px)
        return list(mmod_boxes)

    canvas = background(320, 240, seed=0)
    paste_face(canvas, "grace_hopper", 50, (160, 120))
    image = to_array(canvas)
    stages = _DlibStages(upsample=0, min_face_px=40)
    (small,) = stages.detect(image, "mmod", fake_mmod)
    assert small.detector == "hog" and 40 <= small.short_side_px <= 75
    assert mmod_floors == [BAND_MMOD_MIN_FACE_PX]  # MMOD from its larger levels only
    # A face MMOD found too is reported once, as MMOD's.
    mmod_boxes.append(Detection(small.x1 + 2, small.y1 - 3, small.x2 + 4, small.y2, 0.9, "mmod"))
    assert stages.detect(image, "mmod", fake_mmod) == mmod_boxes
    # From MMOD's window up (the call's floor, or none at all): MMOD alone, pruned by it.
    mmod_boxes.clear()
    assert stages.detect(image, "mmod", fake_mmod, min_face_px=80) == []
    assert _DlibStages(upsample=0).detect(image, "mmod", fake_mmod) == []
    assert mmod_floors[-2:] == [80, 0]
