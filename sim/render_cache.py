"""Render cache: every grid pose's policy frame and recognition, computed once, served fast.

For a fixed world config, people and a list of scenes (person, heading, light), the real renderer
and the real recognizer are run at every pose on the action grid (radius steps between the
config's limits x the arc positions: all of them, or arc 0 only for setup 1). The recognizer
sees the recognition camera's face window (``recognition="window"``, the default) or its full
frame (``"full"``), see :mod:`activeface.sim.world`. Layout of ``DIR``::

    manifest.json            config, recognition mode, people (+ sha256), scenes, arcs
    gallery.npy              (n_people, 128) float32 gallery embeddings
    scene_SSS/rRRRR.npz      one radius row: obs uint8 (n_arcs, H, W, 3), faces uint8,
                             nearest int16 (-1: no face), distance float32 (n_arcs,)
    scene_SSS/rRRRR.sha256   written after the row; rows without a matching one are rebuilt

Rows are written atomically, so an interrupted build resumes where it stopped. A build into a
directory holding another cache, or a load whose people files no longer match the manifest's
sha256, fails with a :class:`CacheMismatch` naming what differs.
"""

from __future__ import annotations

import hashlib
import io
import json
import multiprocessing
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from activeface.digests import sha256_file
from activeface.errors import ActivefaceError
from activeface.protocol import Pose
from activeface.sim.person_scene import Light, random_light
from activeface.sim.reward import Recognition
from activeface.sim.settings import RecognitionMode, WorldConfig
from activeface.sim.world import GridPose, Scene, eye_position_m, world_pose

MANIFEST = "manifest.json"
VERSION = 3
"""2: the recognition mode is part of the manifest (version 1 caches were all full-frame).
3: observations resized by area averaging (``config.observation_resize``; version 2 used
Pillow's bilinear filter)."""


class CacheMissing(ActivefaceError, FileNotFoundError):
    """No render cache (or no complete one) where one was expected."""


class CacheIncomplete(ActivefaceError, ValueError):
    """A render cache with rows missing or corrupt (an interrupted build, a damaged file)."""


class CacheMismatch(ActivefaceError, ValueError):
    """A cache directory that is not the cache asked for, or whose inputs changed."""


def person_digest(person_dir: Path) -> str:
    """sha256 over a person's exported files (mesh, texture, identity card)."""
    digest = hashlib.sha256()
    for name in ("person.obj", "texture.png", "identity.json"):
        digest.update(sha256_file(person_dir / name).encode())
    return digest.hexdigest()


@dataclass(frozen=True)
class CacheSpec:
    """What a cache holds; stored as manifest.json."""

    config: WorldConfig
    people: list[Path]
    people_sha256: list[str]
    scenes: list[Scene]
    scene_person: list[int]
    arcs: list[int]
    """Arc steps cached: every position, or [0] (setup 1)."""
    recognition: RecognitionMode = "window"
    observations: bool = True
    """False: no policy frames are rendered or kept (an oracle's cache reads only the
    recognitions; it saves the 400x300 render, about a third of a pose's time)."""

    @property
    def radius_steps(self) -> range:
        return range(self.config.min_radius_steps, self.config.max_radius_steps + 1)

    def portable_json(self) -> str:
        """The manifest without the people's paths (their sha256 stay), keys sorted: the same
        text for the same cache on any machine."""
        manifest = json.loads(self.to_json())
        del manifest["people"]
        return json.dumps(manifest, sort_keys=True)

    def to_json(self) -> str:
        return json.dumps(
            {
                "version": VERSION,
                "config": asdict(self.config),
                "people": [str(p) for p in self.people],
                "people_sha256": self.people_sha256,
                "scenes": [
                    {
                        "person": person,
                        "person_yaw_deg": scene.person_yaw_deg,
                        "light": asdict(scene.light),
                    }
                    for person, scene in zip(self.scene_person, self.scenes, strict=True)
                ],
                "arcs": self.arcs,
                "recognition": self.recognition,
                # Only when False, so that the manifests and content digests of caches with
                # frames stay what they were before the field existed.
                **({} if self.observations else {"observations": False}),
            },
            indent=1,
        )

    @classmethod
    def from_json(cls, text: str) -> CacheSpec:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as error:
            raise CacheMismatch(f"the cache manifest is not JSON ({error})") from None
        if not isinstance(data, dict) or data.get("version") != VERSION:
            version = data.get("version") if isinstance(data, dict) else None
            raise CacheMismatch(
                f"render cache version {version}, expected {VERSION}: rebuild it "
                "with `activeface sim cache build` into a new directory"
            )
        people = [Path(p) for p in data["people"]]
        scenes, scene_person = [], []
        for item in data["scenes"]:
            light = item["light"]
            light["colour"] = tuple(light["colour"])
            scenes.append(Scene(people[item["person"]], item["person_yaw_deg"], Light(**light)))
            scene_person.append(int(item["person"]))
        return cls(
            config=WorldConfig(**data["config"]),
            people=people,
            people_sha256=list(data["people_sha256"]),
            scenes=scenes,
            scene_person=scene_person,
            arcs=[int(a) for a in data["arcs"]],
            recognition=_recognition_mode(data["recognition"]),
            observations=data.get("observations", True) is not False,
        )

    def differences(self, other: CacheSpec) -> list[str]:
        """Names of the fields (and world-config fields) in which ``other`` differs."""
        fields = [
            f"config.{name}"
            for name, value in asdict(self.config).items()
            if asdict(other.config)[name] != value
        ]
        for name in (
            "recognition", "people", "people_sha256", "scenes", "scene_person", "arcs",
            "observations",
        ):  # fmt: skip
            if getattr(self, name) != getattr(other, name):
                fields.append(name)
        return fields

    @property
    def poses_per_scene(self) -> int:
        return len(self.radius_steps) * len(self.arcs)

    @property
    def scene_bytes_in_memory(self) -> int:
        """Bytes one scene's observations take in memory (the rest of a row is ~7 B a pose)."""
        if not self.observations:
            return 0
        width_px, height_px = self.config.observation_size
        return self.poses_per_scene * width_px * height_px * 3


def _recognition_mode(value: object) -> RecognitionMode:
    if value == "window" or value == "full":
        return value
    raise CacheMismatch(f"unknown recognition mode {value!r} in the cache manifest")


def plan_scenes(
    people: list[Path], scenes_per_person: int, seed: int
) -> tuple[list[Scene], list[int]]:
    """``scenes_per_person`` scenes per person: a heading on the arc grid and a random light."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5CE7E]))
    scenes, owners = [], []
    for index, person_dir in enumerate(people):
        for _ in range(scenes_per_person):
            yaw_deg = float(rng.uniform(0.0, 360.0))
            scenes.append(Scene(person_dir, round(yaw_deg, 3), random_light(rng)))
            owners.append(index)
    return scenes, owners


def plan_cache(
    config: WorldConfig,
    people: list[Path],
    *,
    setup: int,
    scenes_per_person: int = 1,
    seed: int = 0,
    recognition: RecognitionMode = "window",
) -> CacheSpec:
    """The spec of a cache of ``people`` (:func:`plan_scenes`' scenes; every arc position, or
    arc 0 only for setup 1)."""
    scenes, owners = plan_scenes(people, scenes_per_person, seed)
    return CacheSpec(
        config=config,
        people=people,
        people_sha256=[person_digest(p) for p in people],
        scenes=scenes,
        scene_person=owners,
        arcs=[0] if setup == 1 else list(range(config.arc_positions)),
        recognition=recognition,
    )


def cache_size_bytes(root: Path) -> int:
    """Bytes of every file under ``root``."""
    return sum(path.stat().st_size for path in root.rglob("*") if path.is_file())


def check_people(spec: CacheSpec) -> None:
    """Raise :class:`CacheMismatch` unless every person's files match the manifest's sha256."""
    for person_dir, expected in zip(spec.people, spec.people_sha256, strict=True):
        try:
            actual = person_digest(person_dir)
        except FileNotFoundError:
            raise CacheMismatch(
                f"the cache's person {person_dir} is gone: rebuild the people "
                "(`activeface humans build` with the same seed) or the cache"
            ) from None
        if actual != expected:
            raise CacheMismatch(
                f"the files of {person_dir} changed since the cache was built "
                "(sha256 differs): rebuild the cache"
            )


def _row_path(root: Path, scene: int, radius_steps: int) -> Path:
    return root / f"scene_{scene:03d}" / f"r{radius_steps:04d}.npz"


def _row_valid(path: Path) -> bool:
    sidecar = path.with_suffix(".sha256")
    return path.exists() and sidecar.exists() and sidecar.read_text().strip() == sha256_file(path)


def missing_rows(root: Path, spec: CacheSpec) -> list[tuple[int, int]]:
    """(scene, radius_steps) rows not yet built (or failing their sha256)."""
    return [
        (scene, radius)
        for scene in range(len(spec.scenes))
        for radius in spec.radius_steps
        if not _row_valid(_row_path(root, scene, radius))
    ]


# -- building (one World and recognizer per worker process) ---------------------------------

_worker: dict[str, Any] = {}


def _init_worker(spec_json: str, gallery: NDArray[np.float32], workers: int) -> None:
    from activeface.sim.reward import (
        SimulatedRecognizer,
        simulated_recognizer,
        threads_per_worker,
    )
    from activeface.sim.world import World

    spec = CacheSpec.from_json(spec_json)
    _worker["spec"] = spec
    _worker["world"] = World(spec.config)
    _worker["recognizer"] = SimulatedRecognizer(
        simulated_recognizer(threads=threads_per_worker(workers)), gallery
    )


def _build_row(root: Path, scene_index: int, radius_steps: int) -> int:
    from activeface.sim.reward import recognize_at

    spec: CacheSpec = _worker["spec"]
    world = _worker["world"]
    recognizer = _worker["recognizer"]
    world.set_scene(spec.scenes[scene_index])
    config = spec.config
    count = len(spec.arcs)
    width_px, height_px = config.observation_size if spec.observations else (0, 0)
    obs = np.empty((count, height_px, width_px, 3), np.uint8)
    faces = np.zeros(count, np.uint8)
    nearest = np.full(count, -1, np.int16)
    distance = np.full(count, np.nan, np.float32)
    for k, arc in enumerate(spec.arcs):
        grid = GridPose(radius_steps, arc)
        if spec.observations:
            obs[k] = world.render_observation(grid)
        result = recognize_at(world, recognizer, grid, spec.recognition)
        faces[k] = min(result.faces, 255)
        if result.nearest is not None and result.distance is not None:
            nearest[k] = result.nearest
            distance[k] = result.distance
    path = _row_path(root, scene_index, radius_steps)
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, obs=obs, faces=faces, nearest=nearest, distance=distance)
    partial = path.with_suffix(".partial")
    partial.write_bytes(buffer.getvalue())
    partial.replace(path)
    path.with_suffix(".sha256").write_text(hashlib.sha256(buffer.getvalue()).hexdigest() + "\n")
    return count


def check_manifest(root: Path, spec: CacheSpec) -> None:
    """Raise :class:`CacheMismatch` if ``root`` holds a cache of another spec."""
    manifest = root / MANIFEST
    if manifest.exists():
        differences = CacheSpec.from_json(manifest.read_text()).differences(spec)
        if differences:
            raise CacheMismatch(
                f"{root} holds a cache with other settings ({', '.join(differences)}); "
                "use another directory"
            )


def prepare(root: Path, spec: CacheSpec) -> NDArray[np.float32]:
    """Write (or check) the manifest and the gallery; returns the gallery embeddings."""
    check_manifest(root, spec)
    root.mkdir(parents=True, exist_ok=True)
    manifest = root / MANIFEST
    if not manifest.exists():
        manifest.write_text(spec.to_json())
    gallery_path = root / "gallery.npy"
    if gallery_path.exists():
        return np.asarray(np.load(gallery_path), dtype=np.float32)
    from activeface.sim.reward import gallery_embeddings, simulated_recognizer
    from activeface.sim.world import World

    with World(spec.config) as world:
        gallery = gallery_embeddings(world, spec.people, simulated_recognizer())
    np.save(gallery_path, gallery)
    return gallery


def build(root: Path, spec: CacheSpec, workers: int = 1) -> Iterator[int]:
    """Build the missing rows; yields the number of poses done as each row lands."""
    gallery = prepare(root, spec)
    todo = missing_rows(root, spec)
    if not todo:
        return
    context = multiprocessing.get_context("spawn")
    with context.Pool(workers, _init_worker, (spec.to_json(), gallery, workers)) as pool:
        jobs = [(root, scene, radius) for scene, radius in todo]
        for count in pool.imap_unordered(_star_build_row, jobs):
            yield int(count)


def build_with_progress(root: Path, spec: CacheSpec, workers: int, description: str) -> None:
    """:func:`build` with a progress bar (on stderr) counting poses, the rows already built
    included."""
    from rich.progress import Progress

    from activeface.reporting import progress_console

    poses = len(spec.scenes) * spec.poses_per_scene
    with Progress(console=progress_console()) as progress:
        task = progress.add_task(description, total=poses)
        progress.update(task, completed=poses - len(missing_rows(root, spec)) * len(spec.arcs))
        for count in build(root, spec, workers=workers):
            progress.advance(task, count)


def _star_build_row(job: tuple[Path, int, int]) -> int:
    return _build_row(*job)


# -- serving ---------------------------------------------------------------------------------


class RenderCache:
    """A built cache in memory: frames and recognitions indexed by scene and grid pose."""

    def __init__(
        self,
        spec: CacheSpec,
        observations: list[NDArray[np.uint8]],
        nearest: list[NDArray[np.int16]],
        distance: list[NDArray[np.float32]],
        faces: list[NDArray[np.uint8]],
    ) -> None:
        self.spec = spec
        self.config = spec.config
        self.people = spec.people
        self.scenes = spec.scenes
        self.scene_person = spec.scene_person
        self._observations = observations
        self._nearest = nearest
        self._distance = distance
        self._faces = faces
        self._radius0 = spec.config.min_radius_steps
        positions = spec.config.arc_positions
        self._arc_slot = np.full(positions, -1, np.int64)
        for slot, arc in enumerate(spec.arcs):
            self._arc_slot[arc] = slot
        for observation in observations:
            observation.setflags(write=False)
        self._eyes_m = [
            eye_position_m(json.loads((scene.person_dir / "identity.json").read_text()), scene)
            for scene in spec.scenes
        ]

    @classmethod
    def load(cls, root: Path) -> RenderCache:
        """Load every row, checking sha256 sidecars; a missing or bad row is an error."""
        manifest = root / MANIFEST
        if not manifest.exists():
            raise CacheMissing(f"no render cache at {root} (run `activeface sim cache build`)")
        spec = CacheSpec.from_json(manifest.read_text())
        check_people(spec)
        missing = missing_rows(root, spec)
        if missing:
            raise CacheIncomplete(
                f"render cache {root} is incomplete ({len(missing)} rows missing or corrupt): "
                "rerun `activeface sim cache build` with the same arguments to finish it"
            )
        observations, nearest, distance, faces = [], [], [], []
        for scene in range(len(spec.scenes)):
            rows = [np.load(_row_path(root, scene, r)) for r in spec.radius_steps]
            observations.append(np.stack([row["obs"] for row in rows]))
            nearest.append(np.stack([row["nearest"] for row in rows]))
            distance.append(np.stack([row["distance"] for row in rows]))
            faces.append(np.stack([row["faces"] for row in rows]))
        return cls(spec, observations, nearest, distance, faces)

    def _index(self, grid: GridPose) -> tuple[int, int]:
        slot = int(self._arc_slot[grid.arc_steps])
        if slot < 0:
            raise KeyError(f"arc step {grid.arc_steps} is not cached (arcs {self.spec.arcs})")
        return grid.radius_steps - self._radius0, slot

    def observation(self, scene: int, grid: GridPose) -> NDArray[np.uint8]:
        """The policy frame (read-only view), uint8 (H, W, 3)."""
        if not self.spec.observations:
            raise ValueError("this render cache holds no observations (built without frames)")
        row, slot = self._index(grid)
        frame: NDArray[np.uint8] = self._observations[scene][row, slot]
        return frame

    def recognition(self, scene: int, grid: GridPose) -> Recognition:
        row, slot = self._index(grid)
        nearest = int(self._nearest[scene][row, slot])
        if nearest < 0:
            return Recognition(int(self._faces[scene][row, slot]), None, None)
        distance = float(self._distance[scene][row, slot])
        return Recognition(int(self._faces[scene][row, slot]), nearest, distance)

    def rewards(self, scene: int, cutoff_distance: float) -> NDArray[np.float64]:
        """Eq. 3's reward for staying at each cached pose of ``scene``, shape (n_radius_steps,
        n_arcs) (rows from ``config.min_radius_steps`` up, columns in ``spec.arcs`` order): the
        confidence when the nearest identity is the scene's person and d < a, else 0."""
        distance = self._distance[scene].astype(np.float64)
        correct = (self._nearest[scene] == self.scene_person[scene]) & (distance < cutoff_distance)
        return np.where(correct, 1.0 - distance / cutoff_distance, 0.0)

    def pose(self, scene: int, grid: GridPose) -> Pose:
        """The world pose, as :meth:`World.pose` gives it, without a PyBullet client."""
        return world_pose(self.config, self.scenes[scene], self._eyes_m[scene], grid)

    def content_digest(self) -> str:
        """sha256 naming the cache's content wherever it and its people live: the manifest
        without the people's paths (their digests stay) and every frame and recognition. (Row
        files embed zip timestamps, so their own sha256 differ between two equal builds.)"""
        digest = hashlib.sha256(self.spec.portable_json().encode())
        for arrays in zip(
            self._observations, self._nearest, self._distance, self._faces, strict=True
        ):
            for array in arrays:
                digest.update(np.ascontiguousarray(array).tobytes())
        return digest.hexdigest()

    @property
    def nbytes(self) -> int:
        return sum(o.nbytes for o in self._observations)
