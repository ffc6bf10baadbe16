"""The real recognizer on simulated frames: the gallery of simulated people and eq. 3's reward.

The pipeline is the service's (``hog+mmod`` detector upsampled once, dlib's ResNet by ONNX
Runtime; see :mod:`activeface.recognition` for the simulated-people settings). The gallery is one
frontal recognition-camera frame per person at 1 m in the default light, as in ``humans check``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from activeface.paths import default_cache_dir
from activeface.recognition import SIMULATED_DETECTOR, SIMULATED_UPSAMPLE, confidence
from activeface.server.model_cache import ensure_models
from activeface.server.recognizer import OnnxBackend, Recognizer
from activeface.server.settings import DetectorName
from activeface.sim.person_scene import Light
from activeface.sim.world import GridPose, Scene, World, WorldConfig

GALLERY_RADIUS_STEPS = 10  # 1 m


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
        self._recognizer = recognizer
        self.gallery = gallery

    def recognize(self, image: NDArray[np.uint8]) -> Recognition:
        faces = self._recognizer.run(image).faces
        if not faces or faces[0].embedding is None:
            return Recognition(len(faces), None, None)
        distances = np.linalg.norm(self.gallery - faces[0].embedding, axis=1)
        nearest = int(np.argmin(distances))
        return Recognition(len(faces), nearest, float(distances[nearest]))


def simulated_recognizer(detector: DetectorName = SIMULATED_DETECTOR) -> Recognizer:
    """The service's pipeline with the simulated-people detector settings, in-process."""
    return Recognizer(
        OnnxBackend(
            ensure_models(default_cache_dir()),
            detector=detector,
            upsample=SIMULATED_UPSAMPLE,
            threads=0,
        )
    )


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
