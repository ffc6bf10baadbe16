"""Screening of candidates and :func:`build_people`: each person must be far from those kept
before and show a face to HOG in every screening view."""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from activeface.sim.humans.export import build_person, export_person
from activeface.sim.humans.mesh import TargetLibrary
from activeface.sim.humans.parameters import sample_params
from activeface.sim.person_scene import Light, PersonScene

#: Harsh side lights at the edge of :func:`render.random_light`'s range (azimuth +-60 deg).
_SIDE_L = Light(azimuth_deg=60.0, elevation_deg=60.0, ambient=0.5, diffuse=0.6)
_SIDE_R = Light(azimuth_deg=-60.0, elevation_deg=60.0, ambient=0.5, diffuse=0.6)
#: Screening: views every person must show a face in (distance m, yaw deg, light), the first
#: being the gallery view that gives the embedding; they cover the query range's corners
#: (2 m, +-30 deg, side light). A new person's embedding must be at least SCREEN_MIN_DIST from
#: those of people already accepted.
SCREEN_VIEWS: tuple[tuple[float, float, Light], ...] = (
    (1.0, 0.0, Light()),
    (2.0, 0.0, Light()),
    (2.0, 0.0, _SIDE_L),
    (2.0, 0.0, _SIDE_R),
    (1.0, 30.0, _SIDE_R),
    (1.0, -30.0, _SIDE_L),
    (1.0, 30.0, _SIDE_L),
    (1.0, -30.0, _SIDE_R),
    (2.0, 25.0, Light()),
    (2.0, -25.0, Light()),
)
SCREEN_MIN_DIST = 0.5
SCREEN_ATTEMPTS = 16
#: Screening renders only the central 1/SCREEN_CROP of the 640x480 view (same pixel scale).
SCREEN_CROP = 2.0


@dataclass(frozen=True)
class ScreenResult:
    """How a candidate did in screening; candidates compare by :attr:`score`."""

    embedding: NDArray[np.float64] | None
    """Frontal 1 m embedding, shape (128,); None when no face was found there."""
    nearest_distance: float
    """Embedding distance to the nearest person accepted before (inf for the first)."""
    views_found: int
    """SCREEN_VIEWS with a face before the first miss (0 when the distance test failed)."""

    @property
    def passed(self) -> bool:
        return self.views_found == len(SCREEN_VIEWS)

    @property
    def score(self) -> tuple[float, int]:
        return (min(self.nearest_distance, SCREEN_MIN_DIST), self.views_found)


def build_people(seed: int, count: int, out_root: Path, screen: bool = True) -> list[Path]:
    """Build and export ``count`` people for ``seed`` under ``out_root/seed_<seed>/person_XX``.

    With ``screen``, each candidate goes through :meth:`_Screen.evaluate`: its frontal 1 m
    embedding must be at least :data:`SCREEN_MIN_DIST` from every person accepted before it, and
    dlib's HOG detector (upsampled once) must find its face in every one of :data:`SCREEN_VIEWS`.
    Otherwise the next attempt (a new deterministic parameter draw) is tried, up to
    :data:`SCREEN_ATTEMPTS`, keeping the best candidate if none passes. Candidates are written
    under ``person_XX_tryK`` (PyBullet caches meshes and textures by file name, so every
    candidate needs its own path); the kept one is renamed ``person_XX``.
    """
    lib = TargetLibrary()
    dirs = []
    checker = _Screen() if screen else None
    accepted: list[NDArray[np.float64]] = []
    try:
        for i in range(count):
            d = out_root / f"seed_{seed}" / f"person_{i:02d}"
            if checker is None:
                export_person(build_person(sample_params(seed, i, lib, 0), lib), d)
                dirs.append(d)
                continue
            best: tuple[ScreenResult, Path] | None = None
            tries: list[Path] = []
            for attempt in range(SCREEN_ATTEMPTS):
                t = d.with_name(f"{d.name}_try{attempt}")
                if t.exists():
                    shutil.rmtree(t)
                export_person(build_person(sample_params(seed, i, lib, attempt), lib), t)
                tries.append(t)
                result = checker.evaluate(t, accepted)
                if best is None or result.score > best[0].score:
                    best = (result, t)
                if result.passed:
                    break
            assert best is not None
            if d.exists():
                shutil.rmtree(d)
            best[1].rename(d)
            for t in tries:
                if t.exists():
                    shutil.rmtree(t)
            if best[0].embedding is not None:
                accepted.append(best[0].embedding)
            dirs.append(d)
    finally:
        if checker is not None:
            checker.close()
    return dirs


class _Screen:
    """The recognizer and one PyBullet client used by :func:`build_people` to screen candidates."""

    def __init__(self) -> None:
        from activeface.sim.reward import simulated_recognizer

        self.scene = PersonScene()
        # HOG alone must find the face: a margin under the simulated detector, whose MMOD
        # fallback then covers harsher light than the screening views have.
        self.recognizer = simulated_recognizer(detector="hog")

    def evaluate(self, person_dir: Path, accepted: list[NDArray[np.float64]]) -> ScreenResult:
        """Screen the candidate in ``person_dir`` against the ``accepted`` embeddings.

        The cheap, most selective test comes first: the gallery view's embedding against
        ``accepted``; then the other views in order, the first miss ending the screening.
        """
        self.scene.load_person(person_dir)
        (distance_m, yaw_deg, light), *others = SCREEN_VIEWS
        faces = self.recognizer.run(
            self.scene.render(distance_m, yaw_deg, light, crop=SCREEN_CROP)
        ).faces
        if not faces or faces[0].embedding is None:
            return ScreenResult(None, 0.0, 0)
        embedding = faces[0].embedding.astype(np.float64)
        nearest = min((float(np.linalg.norm(embedding - a)) for a in accepted), default=np.inf)
        if nearest < SCREEN_MIN_DIST:
            return ScreenResult(embedding, nearest, 0)
        for k, (distance_m, yaw_deg, light) in enumerate(others, start=1):
            image = self.scene.render(distance_m, yaw_deg, light, crop=SCREEN_CROP)
            if not self.recognizer.run(image, embed=False).faces:
                return ScreenResult(embedding, nearest, k)
        return ScreenResult(embedding, nearest, len(SCREEN_VIEWS))

    def close(self) -> None:
        """Disconnect the PyBullet client."""
        self.scene.close()
