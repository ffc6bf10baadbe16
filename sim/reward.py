"""The real recognizer on simulated frames: the gallery of simulated people and eq. 3's reward.

The pipeline is the service's (``hog+mmod`` detector upsampled once, dlib's ResNet by ONNX
Runtime; see :mod:`activeface.decision` for the simulated-people settings). The gallery is one
frontal recognition-camera frame per person at 1 m in the default light, as in ``humans check``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from activeface.decision import SIMULATED_DETECTOR, SIMULATED_UPSAMPLE, confidence
from activeface.digests import sha256_file
from activeface.paths import default_cache_dir
from activeface.server import model_files
from activeface.server.onnx.model_cache import CONVERTER_VERSION, ensure_models
from activeface.server.recognizer import OnnxBackend, Recognizer
from activeface.server.settings import DetectorName
from activeface.sim.person_scene import Light
from activeface.sim.settings import RecognitionMode, WorldConfig
from activeface.sim.world import GridPose, Scene, World, face_height_px

GALLERY_RADIUS_STEPS = 10  # 1 m

#: In the face window, the detectors (HOG and MMOD) skip the pyramid levels that only find faces
#: below this fraction of :func:`face_height_px` (the simulated people's face boxes measured
#: 0.49-0.97 of it; one level of slack is kept below the bound, so faces down to ~0.33 of it are
#: still searched). The face sits at the window's centre at a size the pose decides, so those
#: levels could only find smaller faces that are not there; near the person they are most of
#: the detectors' cost (the upsampled levels of an 800 px window).
WINDOW_MIN_FACE_FRACTION = 0.4


@dataclass(frozen=True)
class Recognition:
    """The recognizer's answer for one frame (largest face only, as the edge reports it)."""

    faces: int
    nearest: int | None
    """Gallery index of the identity nearest to the largest face; None without a face."""
    distance: float | None
    """Euclidean embedding distance to that identity."""

    def reward(self, true_index: int, cutoff_distance: float) -> float:
        """Eq. 3: the confidence when the nearest identity is the true one and d < a, else 0."""
        if self.nearest != true_index or self.distance is None:
            return 0.0
        return confidence(self.distance, cutoff_distance)


class SimulatedRecognizer:
    """Runs the pipeline on frames and matches the largest face against a fixed gallery."""

    def __init__(self, recognizer: Recognizer, gallery: NDArray[np.float32]) -> None:
        if gallery.ndim != 2 or gallery.shape[1] != 128:
            raise ValueError(f"gallery must be (n, 128), got {gallery.shape}")
        self.pipeline = recognizer
        self.gallery = gallery

    def recognize(self, image: NDArray[np.uint8], min_face_px: int = 0) -> Recognition:
        """The largest face of ``image`` matched against the gallery (``min_face_px``: the
        pipeline's speed hint, see :meth:`Recognizer.run`)."""
        faces = self.pipeline.run(image, min_face_px=min_face_px).faces
        if not faces or faces[0].embedding is None:
            return Recognition(len(faces), None, None)
        distances = np.linalg.norm(self.gallery - faces[0].embedding, axis=1)
        nearest = int(np.argmin(distances))
        return Recognition(len(faces), nearest, float(distances[nearest]))


def recognize_at(
    world: World, recognizer: SimulatedRecognizer, grid: GridPose, mode: RecognitionMode
) -> Recognition:
    """The recognizer on what it sees at ``grid``: the full recognition frame, or the face
    window (with the detectors' levels below :data:`WINDOW_MIN_FACE_FRACTION` skipped)."""
    image = world.render_recognition(grid, mode)
    if mode == "full":
        return recognizer.recognize(image)
    floor_px = WINDOW_MIN_FACE_FRACTION * face_height_px(world.config, grid.distance_m)
    return recognizer.recognize(image, min_face_px=int(floor_px))


def faces_at(
    world: World, recognizer: Recognizer, grid: GridPose
) -> list[tuple[float, float, float, float]]:
    """The faces the recognizer's detector finds at ``grid`` in the recognition camera, as a
    stay's recognition would see them (no embedding): boxes (x1, y1, x2, y2) as fractions of the
    full recognition frame, largest first.

    It looks through the face window, with the levels below its floor skipped, as
    :func:`recognize_at` does: the camera aims at the person's eyes, so the face is in the
    window, whose pixels are that crop of the full frame; the rest of the frame holds no face."""
    window = world.render_hires_window(grid)
    floor_px = WINDOW_MIN_FACE_FRACTION * face_height_px(world.config, grid.distance_m)
    faces = recognizer.run(window, embed=False, min_face_px=int(floor_px)).faces
    full_w, full_h = world.config.hires_width_px, world.config.hires_height_px
    left, top = (full_w - window.shape[1]) / 2, (full_h - window.shape[0]) / 2
    return [
        ((f.detection.x1 + left) / full_w, (f.detection.y1 + top) / full_h,
         (f.detection.x2 + left) / full_w, (f.detection.y2 + top) / full_h)
        for f in faces
    ]  # fmt: skip


def simulated_recognizer(
    detector: DetectorName = SIMULATED_DETECTOR, threads: int = 0
) -> Recognizer:
    """The service's pipeline with the simulated-people detector settings, in-process;
    ``threads``: ONNX Runtime threads per network (0: its default, every core; worker pools
    give each process its share instead).

    Every setting is its own, not the server's defaults: ``min_face_px=0`` keeps each
    detector's own range at every level, as the committed recognition tables were computed
    (the server's ``--min-face-px`` default does not reach them); the face window's smaller
    floor comes per call (:data:`WINDOW_MIN_FACE_FRACTION`)."""
    return Recognizer(
        OnnxBackend(
            ensure_models(default_cache_dir()),
            detector=detector,
            upsample=SIMULATED_UPSAMPLE,
            threads=threads,
            min_face_px=0,
        )
    )


@lru_cache(maxsize=1)
def recognizer_identity() -> dict[str, Any]:
    """What decides :func:`simulated_recognizer`'s answers on a frame: its detector settings,
    the face-window pruning, dlib's version (HOG and the landmarks run in dlib), the ONNX
    converter's version and the sha256 of the model files it is made from. It names a
    recognition table's recognizer, so tables are not reused across recognizers."""
    import dlib

    return {
        "detector": SIMULATED_DETECTOR,
        "upsample": SIMULATED_UPSAMPLE,
        "window_min_face_fraction": WINDOW_MIN_FACE_FRACTION,
        "dlib": str(dlib.__version__),
        "onnx_converter": CONVERTER_VERSION,
        "models": {
            "resnet": sha256_file(model_files.resnet_dat()),
            "mmod": sha256_file(model_files.mmod_dat()),
            "five_point": sha256_file(model_files.five_point_dat()),
        },
    }


def threads_per_worker(workers: int) -> int:
    """ONNX Runtime threads for each of ``workers`` processes sharing this machine's cores."""
    return max(1, (os.cpu_count() or 1) // workers)


def gallery_view(world: World, person_dir: Path) -> NDArray[np.uint8]:
    """The gallery image of a person: the recognition camera's frontal 1 m frame, default light
    (H, W, 3) at the world's hires size."""
    world.set_scene(Scene(person_dir, 0.0, Light()))
    return world.render_hires(GridPose(GALLERY_RADIUS_STEPS, 0))


def write_gallery_images(people: list[Path], config: WorldConfig) -> list[Path]:
    """Write each person's gallery image as ``<person>/gallery.png`` (what a service enrolls)."""
    from PIL import Image

    world = World(config)
    try:
        written = []
        for person_dir in people:
            path = person_dir / "gallery.png"
            Image.fromarray(gallery_view(world, person_dir)).save(path, compress_level=1)
            written.append(path)
        return written
    finally:
        world.close()


def gallery_embeddings(
    world: World, people: list[Path], recognizer: Recognizer
) -> NDArray[np.float32]:
    """Embeddings (len(people), 128) of each person's frontal 1 m recognition-camera frame."""
    rows = []
    for person_dir in people:
        faces = recognizer.run(gallery_view(world, person_dir)).faces
        if not faces or faces[0].embedding is None:
            raise ValueError(f"no face in the frontal 1 m view of {person_dir}: cannot enroll")
        rows.append(faces[0].embedding)
    return np.stack(rows).astype(np.float32)
