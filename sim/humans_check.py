"""``activeface humans check`` and ``preview``: the real recognizer on PyBullet renders of people.

Protocol (640x480, 60 degrees vertical field of view, camera at eye height):
- gallery: one frontal render per person at 1.0 m, default light;
- queries: ``queries_per_person`` renders at U[0.7, 2.0] m and yaw U[-30, 30] degrees with a
  random light;
- backs: yaw 180 +- 20 degrees at 1.0 and 1.5 m, which must show no face.
Recognizer: the service's pipeline in-process with the simulated-people detector (dlib's HOG
upsampled once, MMOD where HOG finds nothing), 5-point landmarks, dlib's alignment, dlib's
ResNet run by ONNX Runtime). Top-1: the nearest gallery identity is the right one (a query with
no face is a miss). Impostor pairs: each detected query against every other person's gallery
embedding. False rejects: queries not accepted as the right person at the cut-off (undetected
ones included).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from activeface.decision import SIMULATED_DETECTOR, SIMULATED_UPSAMPLE
from activeface.reporting import progress_console, track
from activeface.server.recognizer import Recognizer
from activeface.sim.person_scene import Light, PersonScene, random_light
from activeface.sim.reward import simulated_recognizer

GALLERY_DISTANCE_M = 1.0
QUERY_DISTANCE_M = (0.7, 2.0)
QUERY_YAW_DEG = 30.0
BACK_DISTANCES_M = (1.0, 1.5)


@dataclass
class CheckReport:
    count: int
    cutoff_distance: float
    detector: str
    queries: int
    detect_rate_frontal: float
    detect_rate_query: float
    detect_rate_back: float
    top1: float
    false_accept_rate: float
    false_reject_rate: float
    genuine_distance_p50: float
    impostor_distance_p50: float
    impostor_distance_min: float
    impostor_pairs: int
    seconds: float
    genuine_distances: list[float] = field(repr=False)
    impostor_distances: list[float] = field(repr=False)

    def summary(self) -> dict[str, object]:
        """Everything but the raw distances (for ``--json``)."""
        data = asdict(self)
        del data["genuine_distances"], data["impostor_distances"]
        return data


def _largest_embedding(
    recognizer: Recognizer, image: NDArray[np.uint8]
) -> NDArray[np.float32] | None:
    faces = recognizer.run(image).faces
    return faces[0].embedding if faces else None


def check_people(
    dirs: list[Path], cutoff_distance: float, *, queries_per_person: int = 12, seed: int = 0
) -> CheckReport:
    """Render, recognise and score ``dirs`` (see the module docstring for the protocol)."""
    start = time.perf_counter()
    recognizer = simulated_recognizer()
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xC4EC]))
    gallery: list[NDArray[np.float32] | None] = []
    queries: list[tuple[int, NDArray[np.float32] | None]] = []
    backs_with_face = 0
    with PersonScene() as scene:
        for person, directory in enumerate(
            track(dirs, description="rendering and recognising", console=progress_console())
        ):
            scene.load_person(directory)
            gallery.append(_largest_embedding(recognizer, scene.render(GALLERY_DISTANCE_M, 0.0)))
            for _ in range(queries_per_person):
                distance_m = float(rng.uniform(*QUERY_DISTANCE_M))
                yaw_deg = float(rng.uniform(-QUERY_YAW_DEG, QUERY_YAW_DEG))
                image = scene.render(distance_m, yaw_deg, random_light(rng))
                queries.append((person, _largest_embedding(recognizer, image)))
            for distance_m in BACK_DISTANCES_M:
                back = scene.render(distance_m, 180.0 + float(rng.uniform(-20, 20)), Light())
                backs_with_face += int(bool(recognizer.run(back, embed=False).faces))
    enrolled = np.array([g is not None for g in gallery])
    gallery_matrix = np.stack([g if g is not None else np.full(128, np.inf) for g in gallery])
    genuine: list[float] = []
    impostor: list[float] = []
    correct = accepted = detected = 0
    for person, embedding in queries:
        if embedding is None:
            continue
        detected += 1
        distances = np.linalg.norm(gallery_matrix - embedding, axis=1)
        genuine.append(float(distances[person]))
        impostor += [float(d) for j, d in enumerate(distances) if j != person and enrolled[j]]
        nearest = int(np.argmin(distances))
        correct += int(nearest == person)
        accepted += int(nearest == person and distances[person] < cutoff_distance)
    impostors = np.array(impostor) if impostor else np.array([np.inf])
    total = len(queries)
    return CheckReport(
        count=len(dirs),
        cutoff_distance=cutoff_distance,
        detector=f"{SIMULATED_DETECTOR} (upsample {SIMULATED_UPSAMPLE})",
        queries=total,
        detect_rate_frontal=float(enrolled.mean()),
        detect_rate_query=detected / total,
        detect_rate_back=backs_with_face / (len(dirs) * len(BACK_DISTANCES_M)),
        top1=correct / total,
        false_accept_rate=float(np.mean(impostors < cutoff_distance)),
        false_reject_rate=1.0 - accepted / total,
        genuine_distance_p50=float(np.median(genuine)) if genuine else float("nan"),
        impostor_distance_p50=float(np.median(impostors)),
        impostor_distance_min=float(impostors.min()),
        impostor_pairs=len(impostor),
        seconds=round(time.perf_counter() - start, 1),
        genuine_distances=genuine,
        impostor_distances=impostor,
    )


def write_preview(dirs: list[Path], report: CheckReport, out: Path) -> None:
    """Contact sheet (frontal, 45 degrees, back; a row per person) and the distance histogram."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    views = ((0.7, 0.0, "frontal"), (0.7, 45.0, "45°"), (0.9, 180.0, "back"))
    rows = len(dirs) + 1
    figure, axes = plt.subplots(rows, 3, figsize=(7.5, 2.1 * rows), squeeze=False)
    with PersonScene() as scene:
        for row, directory in enumerate(dirs):
            scene.load_person(directory)
            for column, (distance_m, yaw_deg, title) in enumerate(views):
                image = scene.render(distance_m, yaw_deg, width_px=320, height_px=240)
                axis = axes[row][column]
                axis.imshow(image[30:210, 70:250])
                axis.set_axis_off()
                axis.set_title(f"{directory.name}: {title}" if column == 0 else title, fontsize=7)
    for axis in axes[-1]:
        axis.remove()
    histogram = figure.add_subplot(rows, 1, rows)
    bins = [i / 50 for i in range(51)]
    histogram.hist(report.genuine_distances, bins=bins, alpha=0.6, label="genuine", density=True)
    histogram.hist(report.impostor_distances, bins=bins, alpha=0.6, label="impostor", density=True)
    histogram.axvline(report.cutoff_distance, color="black", linestyle="--", label="cut-off")
    histogram.set_xlabel("embedding distance")
    histogram.set_title(
        f"top-1 {report.top1:.3f}, FAR {report.false_accept_rate:.4f}, "
        f"FRR {report.false_reject_rate:.3f} at {report.cutoff_distance}",
        fontsize=8,
    )
    histogram.legend(fontsize=7)
    figure.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=90)
    plt.close(figure)
