"""The ONNX conversion of dlib's networks against dlib-bin itself, on real photos and drawings.

Acceptance of the ONNX backend: embeddings within 1e-4 (max-abs) on >= 50 aligned chips with the
same gallery decisions, and MMOD detections with the same count and IoU >= 0.9 on frames of
different scales (here one of each of 7 sizes; the 21-frame sample is ``bench recognizer
--parity-frames 21``, docs/benchmarks.md).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from PIL import Image, ImageDraw, ImageEnhance, ImageOps

from activeface.decision import DEFAULT_CUTOFF_DISTANCE
from activeface.digests import sha256_file
from activeface.samples import load_photo, to_array
from activeface.server import model_files
from activeface.server.onnx.dlib_format import read_mmod, read_resnet
from activeface.server.onnx.dlib_layers import DlibFormatError
from activeface.server.onnx.model_cache import ensure_models, read_manifest
from activeface.server.onnx.parity import SIZES, iou, mmod_parity, parity_frames
from activeface.server.onnx.runtime import MmodDetector
from activeface.server.recognizer import (
    DlibBackend,
    Landmarks,
    OnnxBackend,
    Recognizer,
    align_chip,
)

pytestmark = pytest.mark.slow

PEOPLE = ("grace_hopper", "eileen_collins")


@pytest.fixture(scope="module")
def model_paths(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return ensure_models(tmp_path_factory.mktemp("cache"))


@pytest.fixture(scope="module")
def dlib_mmod() -> DlibBackend:
    return DlibBackend(detector="mmod")


@pytest.fixture(scope="module")
def onnx_mmod(model_paths: dict[str, Path]) -> OnnxBackend:
    return OnnxBackend(model_paths, threads=2)


def _jpeg(image: Image.Image, quality: int) -> Image.Image:
    buffer = io.BytesIO()
    image.save(buffer, format="JPEG", quality=quality)
    return Image.open(io.BytesIO(buffer.getvalue())).convert("RGB")


def _variants(photo: Image.Image) -> list[Image.Image]:
    """26 images of one face: scales, rotations, crops, mirror, light, JPEG, noise, grey."""
    w, h = photo.size
    rng = np.random.default_rng(3)
    noisy = np.clip(np.asarray(photo, dtype=np.float32) + rng.normal(0, 12, (h, w, 3)), 0, 255)
    out = [photo, ImageOps.mirror(photo), ImageOps.grayscale(photo).convert("RGB")]
    out += [photo.resize((int(w * s), int(h * s))) for s in (0.6, 0.8, 1.25, 1.5)]
    out += [photo.rotate(a, expand=True, fillcolor=(40, 40, 40)) for a in (-20, -10, 5, 10, 20)]
    out += [photo.crop((0, 0, int(w * 0.85), int(h * 0.9))), photo.crop((w // 8, h // 10, w, h))]
    out += [ImageEnhance.Brightness(photo).enhance(f) for f in (0.55, 0.8, 1.3)]
    out += [ImageEnhance.Contrast(photo).enhance(f) for f in (0.5, 1.5)]
    out += [ImageEnhance.Color(photo).enhance(f) for f in (0.3, 1.8)]
    out += [_jpeg(photo, q) for q in (15, 40, 75)]
    out += [Image.fromarray(noisy.astype(np.uint8)), _jpeg(ImageOps.mirror(photo).rotate(12), 35)]
    return out


def _drawn_chips(count: int) -> list[np.ndarray]:
    """Chips with no real face: flat, noise, gradients and drawn faces."""
    rng = np.random.default_rng(11)
    chips = [np.zeros((150, 150, 3), np.uint8), np.full((150, 150, 3), 255, np.uint8)]
    chips.append(rng.integers(0, 256, (150, 150, 3), dtype=np.uint8))
    while len(chips) < count:
        image = Image.new("RGB", (150, 150), tuple(int(v) for v in rng.integers(0, 256, 3)))
        draw = ImageDraw.Draw(image)
        draw.ellipse((30, 15, 120, 140), fill=tuple(int(v) for v in rng.integers(120, 240, 3)))
        for x in (58, 92):
            draw.ellipse((x - 8, 60, x + 8, 72), fill=(250, 250, 250))
            draw.ellipse((x - 3, 62, x + 3, 70), fill=(30, 20, 10))
        draw.arc((55, 95, 95, 120), 10, 170, fill=(150, 40, 40), width=4)
        chips.append(np.asarray(image, dtype=np.uint8).copy())
    return chips


@pytest.fixture(scope="module")
def chips_by_person(dlib_mmod: DlibBackend) -> dict[str, list[np.ndarray]]:
    hog = Recognizer(DlibBackend(detector="hog"))
    chips: dict[str, list[np.ndarray]] = {}
    for person in PEOPLE:
        chips[person] = []
        for image in _variants(load_photo(person)):
            array = to_array(image)
            faces = hog.run(array, embed=False).faces
            if faces:
                landmarks: Landmarks = faces[0].landmarks
                chips[person].append(align_chip(array, faces[0].detection, landmarks))
    return chips


def test_embeddings_match_dlib_within_1e_4(
    chips_by_person: dict[str, list[np.ndarray]], dlib_mmod: DlibBackend, onnx_mmod: OnnxBackend
) -> None:
    chips = [chip for person in PEOPLE for chip in chips_by_person[person]] + _drawn_chips(10)
    assert len(chips) >= 50
    reference = dlib_mmod.embed(chips)
    converted = onnx_mmod.embed(chips)
    assert converted.shape == reference.shape == (len(chips), 128)
    assert float(np.abs(converted - reference).max()) <= 1e-4
    # One at a time too: the batch dimension must not change the numbers.
    single = np.concatenate([onnx_mmod.embed([chip]) for chip in chips[:5]])
    assert float(np.abs(single - reference[:5]).max()) <= 1e-4


def test_gallery_decisions_are_the_same(
    chips_by_person: dict[str, list[np.ndarray]], dlib_mmod: DlibBackend, onnx_mmod: OnnxBackend
) -> None:
    decisions = []
    for backend in (dlib_mmod, onnx_mmod):
        gallery = backend.embed([chips_by_person[p][0] for p in PEOPLE])
        for person in PEOPLE:
            queries = backend.embed(chips_by_person[person][1:])
            distances = np.linalg.norm(queries[:, None, :] - gallery[None, :, :], axis=2)
            nearest = distances.argmin(axis=1)
            accepted = distances.min(axis=1) < DEFAULT_CUTOFF_DISTANCE
            decisions.append(list(zip(nearest.tolist(), accepted.tolist(), strict=True)))
    half = len(decisions) // 2
    assert decisions[:half] == decisions[half:]
    # And the decisions are meaningful: most variants are recognised as their own person.
    for index, person_decisions in enumerate(decisions[:half]):
        correct = [nearest == index and ok for nearest, ok in person_decisions]
        assert sum(correct) >= 0.8 * len(correct)


def test_mmod_detections_match_dlib_on_frames_of_different_scales(
    dlib_mmod: DlibBackend, onnx_mmod: OnnxBackend, model_paths: dict[str, Path]
) -> None:
    """One frame of each size (``bench recognizer --parity-frames 21``: three of each)."""
    exact = MmodDetector(model_paths["mmod"], 2, pyramid="numpy")
    report = mmod_parity(dlib_mmod, onnx_mmod, exact, parity_frames(len(SIZES)))
    assert report["counts_equal"] and report["agree"], report
    assert report["faces"] >= len(SIZES) and report["iou_min"] >= 0.9


def test_manifest_records_both_models_with_checksums(
    model_paths: dict[str, Path], tmp_path: Path
) -> None:
    cache_dir = model_paths["resnet"].parent.parent
    manifest = read_manifest(cache_dir)
    assert set(manifest) == {"resnet", "mmod"}
    for name, record in manifest.items():
        assert record.sha256 == sha256_file(model_paths[name])
        assert len(record.source_sha256) == 64
        assert record.source_file.endswith(".dat")


def test_an_altered_model_file_is_converted_again(tmp_path: Path) -> None:
    paths = ensure_models(tmp_path)
    original = paths["resnet"].read_bytes()
    paths["resnet"].write_bytes(original[:-10] + b"0123456789")
    repaired = ensure_models(tmp_path)
    assert repaired["resnet"].read_bytes() == original


def test_min_face_speed_mode_keeps_large_faces_and_drops_small_ones(
    model_paths: dict[str, Path], onnx_mmod: OnnxBackend
) -> None:
    pruned = OnnxBackend(model_paths, threads=2, min_face_px=140, max_face_px=480)
    photo = load_photo("grace_hopper")
    large = to_array(photo.resize((410, 480)))  # face ~135 px
    small = Image.new("RGB", (640, 480), (128, 128, 128))
    small.paste(photo.resize((256, 300)), (40, 40))  # face ~85 px
    full_large = onnx_mmod.detect(large)
    assert len(full_large) == 1
    [found] = pruned.detect(large)
    reference = full_large[0]
    assert (
        iou(
            (found.x1, found.y1, found.x2, found.y2),
            (reference.x1, reference.y1, reference.x2, reference.y2),
        )
        >= 0.6
    )
    assert len(onnx_mmod.detect(to_array(small))) == 1
    assert pruned.detect(to_array(small)) == []
    # And the other end: levels for faces over ~85 px dropped keeps only the small face.
    small_only = OnnxBackend(model_paths, threads=2, max_face_px=85)
    assert small_only.detect(large) == []
    assert len(small_only.detect(to_array(small))) == 1


@pytest.mark.parametrize("cut", [0, 10, 1000, -7])
def test_truncated_or_foreign_files_raise_a_format_error(cut: int) -> None:

    data = model_files.mmod_dat().read_bytes()
    broken = b"" if cut == 0 else data[:cut]
    with pytest.raises(DlibFormatError):
        read_mmod(broken)
    with pytest.raises(DlibFormatError):
        read_resnet(data)  # a detector file is not an embedding network
