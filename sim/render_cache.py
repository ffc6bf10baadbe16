"""Render cache: every grid pose's policy frame and recognition, computed once, served fast.

For a fixed world config, people and a list of scenes (person, heading, light), the real renderer
and the real recognizer are run at every pose on the action grid (radius steps between the
config's limits x the arc positions: all of them, or arc 0 only for setup 1). The recognizer
sees the recognition camera's face window (``recognition="window"``, the default) or its full
frame (``"full"``), see :mod:`activeface.sim.world`. Layout of ``DIR``::

    manifest.json            config, recognition mode, reach rule, people (+ sha256), scenes,
                             arcs
    gallery.npy              (n_people, 128) float32 gallery embeddings
    recognitions.npz         the recognition table (unless the build names another file)
    scene_SSS/rRRRR.npz      one radius row: obs uint8 (n_arcs, H, W, 3), faces uint8,
                             nearest int16 (-1: no face), distance float32 (n_arcs,), and with
                             a reach rule skipped bool (n_arcs,)
    scene_SSS/rRRRR.sha256   written after the row; rows without a matching one are rebuilt

With a reach rule (``CacheSpec.reach``, :mod:`activeface.sim.reach`), poses where the recognizer
could not find a face are recorded as "no face" (``skipped``) without rendering the recognition
window; the policy frames are rendered at every pose.

The recognitions also go into a :class:`~activeface.sim.recognition_table.RecognitionTable`, a
small file that outlives the frames: a build given a table that already holds a row renders only
that row's frames (the recognizer is not even loaded when every row is in the table), so a
committed table rebuilds its cache on a fresh machine in the time the frames take.

Rows are written atomically, so an interrupted build resumes where it stopped. A build into a
directory holding another cache, or a load whose people files no longer match the manifest's
sha256, fails with a :class:`CacheMismatch` naming what differs; a table of other inputs with a
:class:`~activeface.sim.recognition_table.TableMismatch`.
"""

from __future__ import annotations

import hashlib
import io
import json
import multiprocessing
import os
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from activeface.decision import confidences
from activeface.digests import sha256_file
from activeface.errors import ActivefaceError
from activeface.protocol import Pose
from activeface.sim.frame_store import CompressedFrames
from activeface.sim.person_scene import Light, random_light
from activeface.sim.reach import ReachRule, off_axis_deg
from activeface.sim.recognition_table import RecognitionTable
from activeface.sim.reward import Recognition
from activeface.sim.settings import RecognitionMode, WorldConfig
from activeface.sim.world import GridPose, Scene, eye_position_m, face_height_px, world_pose

MANIFEST = "manifest.json"
TABLE = "recognitions.npz"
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
    reach: ReachRule | None = None
    """Poses outside this rule's reach are recorded as "no face" without rendering the
    recognition window (:mod:`activeface.sim.reach`); None: the recognizer runs at every pose."""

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
                **({} if self.reach is None else {"reach": asdict(self.reach)}),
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
            reach=ReachRule(**data["reach"]) if data.get("reach") else None,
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
            "observations", "reach",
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
    reach: ReachRule | None = None,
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
        reach=reach,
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


# -- building (one World, and a recognizer once needed, per worker process) ------------------

#: World fields that change only the policy frames, not what the recognizer sees: a recognition
#: table serves caches that differ in them.
_FRAME_ONLY_FIELDS = (
    "policy_width_px", "policy_height_px", "observation_width_px", "observation_height_px",
    "observation_resize",
)  # fmt: skip
#: Seconds between saves of the recognition table while a build runs (and once at its end).
TABLE_SAVE_EVERY_S = 30.0

RowRecognitions = dict[str, NDArray[Any]]
"""One radius row's recognitions: ``faces``, ``nearest``, ``distance``, ``skipped`` (n_arcs,)."""


def table_identity(spec: CacheSpec) -> dict[str, Any]:
    """What the recognitions of ``spec`` are computed from (a recognition table's identity):
    the manifest less the people's paths and the frame-only fields, plus the recognizer."""
    from activeface.sim.reward import recognizer_identity

    manifest = json.loads(spec.portable_json())
    return {
        "world": {k: v for k, v in manifest["config"].items() if k not in _FRAME_ONLY_FIELDS},
        "people_sha256": manifest["people_sha256"],
        "scenes": manifest["scenes"],
        "arcs": manifest["arcs"],
        "recognition": manifest["recognition"],
        "reach": manifest.get("reach"),
        "recognizer": recognizer_identity(),
    }


def within_reach(
    reach: ReachRule | None,
    config: WorldConfig,
    scene: Scene,
    eye_m: tuple[float, float, float],
    grid: GridPose,
) -> bool:
    """Whether the recognizer could find a face at ``grid`` in ``scene`` (whose person's eyes
    are at ``eye_m``), by ``reach``; always without a rule."""
    if reach is None:
        return True
    pose = world_pose(config, scene, eye_m, grid)
    off_axis = off_axis_deg((pose.x_m, pose.y_m, pose.z_m), eye_m, scene.person_yaw_deg)
    return reach.reaches(off_axis, face_height_px(config, grid.distance_m))


@dataclass(frozen=True)
class RowResult:
    """A built radius row: its recognitions, whether the recognizer ran for them (not taken from
    a table), and the bytes of its row file."""

    scene: int
    radius_steps: int
    recognitions: RowRecognitions
    recognised: bool
    data: bytes
    frames_s: float
    """Worker seconds spent rendering the row's policy frames (the scene's setup included)."""
    recognition_s: float
    """Worker seconds spent recognising (windows and recognizer; 0 for rows from a table)."""


class RowBuilder:
    """One worker's world, and its recognizer once needed: a worker given only rows whose
    recognitions come from a table never loads the models. Used by the local process pool and,
    as an actor, on a Ray cluster (:mod:`activeface.sim.cache_ray`)."""

    def __init__(self, spec_json: str, gallery: NDArray[np.float32], threads: int) -> None:
        from activeface.sim.world import World

        self.spec = CacheSpec.from_json(spec_json)
        check_people(self.spec)  # on a cluster: this node's people are the manifest's
        self.world = World(self.spec.config)
        self._gallery = gallery
        self._threads = threads
        self._recognizer: Any = None

    def _recognize(self, grid: GridPose) -> Recognition:
        from activeface.sim.reward import SimulatedRecognizer, recognize_at, simulated_recognizer

        if self._recognizer is None:
            self._recognizer = SimulatedRecognizer(
                simulated_recognizer(threads=self._threads), self._gallery
            )
        return recognize_at(self.world, self._recognizer, grid, self.spec.recognition)

    def _recognize_row(self, radius_steps: int) -> RowRecognitions:
        spec, world = self.spec, self.world
        count = len(spec.arcs)
        row: RowRecognitions = {
            "faces": np.zeros(count, np.uint8),
            "nearest": np.full(count, -1, np.int16),
            "distance": np.full(count, np.nan, np.float32),
            "skipped": np.zeros(count, np.bool_),
        }
        for k, arc in enumerate(spec.arcs):
            grid = GridPose(radius_steps, arc)
            if not within_reach(spec.reach, spec.config, world.scene, world.eye_m, grid):
                row["skipped"][k] = True
                continue
            result = self._recognize(grid)
            row["faces"][k] = min(result.faces, 255)
            if result.nearest is not None and result.distance is not None:
                row["nearest"][k] = result.nearest
                row["distance"][k] = result.distance
        return row

    def build_row(
        self, scene_index: int, radius_steps: int, known: RowRecognitions | None
    ) -> RowResult:
        """Render (and unless ``known``, recognise) one radius row."""
        spec, world = self.spec, self.world
        started = time.perf_counter()
        world.set_scene(spec.scenes[scene_index])
        width_px, height_px = spec.config.observation_size if spec.observations else (0, 0)
        obs = np.empty((len(spec.arcs), height_px, width_px, 3), np.uint8)
        if spec.observations:
            for k, arc in enumerate(spec.arcs):
                obs[k] = world.render_observation(GridPose(radius_steps, arc))
        rendered = time.perf_counter()
        row = known if known is not None else self._recognize_row(radius_steps)
        recognised = time.perf_counter()
        # The skipped masks only with a reach rule: rows of caches without one stay as they were.
        kept = row if spec.reach is not None else {k: v for k, v in row.items() if k != "skipped"}
        buffer = io.BytesIO()
        np.savez_compressed(buffer, allow_pickle=False, obs=obs, **kept)
        return RowResult(
            scene_index,
            radius_steps,
            row,
            known is None,
            buffer.getvalue(),
            frames_s=rendered - started,
            recognition_s=recognised - rendered,
        )


def write_row(root: Path, result: RowResult) -> None:
    """Write a row file atomically, then its sha256 sidecar (what marks it built)."""
    path = _row_path(root, result.scene, result.radius_steps)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(".partial")
    partial.write_bytes(result.data)
    partial.replace(path)
    path.with_suffix(".sha256").write_text(hashlib.sha256(result.data).hexdigest() + "\n")


RowJob = tuple[int, int, RowRecognitions | None]
"""(scene, radius steps, the row's recognitions when a table holds them)."""

_worker: dict[str, RowBuilder] = {}


def _init_worker(spec_json: str, gallery: NDArray[np.float32], workers: int) -> None:
    from activeface.sim.reward import threads_per_worker

    _worker["builder"] = RowBuilder(spec_json, gallery, threads_per_worker(workers))


def _pool_build_row(job: RowJob) -> RowResult:
    return _worker["builder"].build_row(*job)


def pool_rows(
    spec: CacheSpec, gallery: NDArray[np.float32], workers: int, jobs: list[RowJob]
) -> Iterator[RowResult]:
    """Build ``jobs`` on a local pool of ``workers`` processes, as each lands."""
    context = multiprocessing.get_context("spawn")
    with context.Pool(workers, _init_worker, (spec.to_json(), gallery, workers)) as pool:
        yield from pool.imap_unordered(_pool_build_row, jobs)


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


def open_table(path: Path, spec: CacheSpec) -> RecognitionTable | None:
    """The recognition table at ``path`` if there is one, checked against ``spec``
    (:class:`~activeface.sim.recognition_table.TableMismatch` if it is of other inputs)."""
    if not path.exists():
        return None
    table = RecognitionTable.load(path)
    table.check(table_identity(spec), path)
    return table


def prepare(
    root: Path, spec: CacheSpec, gallery: NDArray[np.float32] | None = None
) -> NDArray[np.float32]:
    """Write (or check) the manifest and the gallery; returns the gallery embeddings (those
    given, e.g. a recognition table's, else computed by the recognizer once)."""
    check_manifest(root, spec)
    root.mkdir(parents=True, exist_ok=True)
    manifest = root / MANIFEST
    if not manifest.exists():
        manifest.write_text(spec.to_json())
    gallery_path = root / "gallery.npy"
    if gallery is not None:
        if not gallery_path.exists() or not np.array_equal(np.load(gallery_path), gallery):
            np.save(gallery_path, gallery)
        return gallery
    if gallery_path.exists():
        return np.asarray(np.load(gallery_path), dtype=np.float32)
    from activeface.sim.reward import gallery_embeddings, simulated_recognizer
    from activeface.sim.world import World

    with World(spec.config) as world:
        gallery = gallery_embeddings(world, spec.people, simulated_recognizer())
    np.save(gallery_path, gallery)
    return gallery


def _adopt_built_rows(root: Path, spec: CacheSpec, table: RecognitionTable) -> bool:
    """Copy into ``table`` the recognitions of rows built on disk that it lacks (a cache built
    before its table); returns whether any were."""
    adopted = False
    for scene in range(len(spec.scenes)):
        for index, radius in enumerate(spec.radius_steps):
            path = _row_path(root, scene, radius)
            if table.done[scene, index] or not _row_valid(path):
                continue
            with np.load(path) as data:
                row = {name: data[name] for name in ("faces", "nearest", "distance")}
                skipped = data["skipped"] if "skipped" in data else np.zeros(len(spec.arcs), bool)
            table.set_row(scene, index, {**row, "skipped": skipped})
            adopted = True
    return adopted


@dataclass
class BuildStats:
    """What a build did: poses rendered, radius rows recognised (not taken from a table), and
    where the workers' time went."""

    poses: int = 0
    rows_recognised: int = 0
    rows_from_table: int = 0
    frames_s: float = 0.0
    """Worker seconds rendering policy frames, summed over the workers."""
    recognition_s: float = 0.0
    """Worker seconds recognising, summed over the workers."""


def build(
    root: Path,
    spec: CacheSpec,
    workers: int = 1,
    table_path: Path | None = None,
    stats: BuildStats | None = None,
    ray_address: str | None = None,
) -> Iterator[int]:
    """Build the missing rows; yields the number of poses done as each row lands.

    Rows are built on a local pool of ``workers`` processes, or with ``ray_address`` by
    ``workers`` actors on that Ray cluster (:mod:`activeface.sim.cache_ray`); either way this
    process writes the row files. Recognitions come from the table at ``table_path`` (default
    ``root/recognitions.npz``) where it holds them, and the rows computed are added to it
    (saved every :data:`TABLE_SAVE_EVERY_S` and at the end, also when interrupted). ``stats``
    is filled in as the build goes."""
    table_path = table_path or root / TABLE
    stats = stats if stats is not None else BuildStats()
    check_manifest(root, spec)  # another cache in the directory first, then another table
    table = open_table(table_path, spec)
    gallery = prepare(root, spec, None if table is None else table.gallery)
    if table is None:
        shape = (len(spec.scenes), len(spec.radius_steps), len(spec.arcs))
        table = RecognitionTable.empty(table_identity(spec), gallery, shape)
    changed = _adopt_built_rows(root, spec, table)
    radius0 = spec.config.min_radius_steps

    def known(scene: int, radius: int) -> RowRecognitions | None:
        return table.row(scene, radius - radius0) if table.done[scene, radius - radius0] else None

    jobs: list[RowJob] = [
        (scene, radius, known(scene, radius)) for scene, radius in missing_rows(root, spec)
    ]
    saved_at = time.monotonic()
    try:
        if not jobs:
            return
        if ray_address is None:
            results = pool_rows(spec, gallery, workers, jobs)
        else:
            from activeface.sim.cache_ray import ray_rows

            results = ray_rows(ray_address, spec, gallery, workers, jobs)
        for result in results:
            write_row(root, result)
            if result.recognised:
                table.set_row(result.scene, result.radius_steps - radius0, result.recognitions)
                stats.rows_recognised += 1
                changed = True
            else:
                stats.rows_from_table += 1
            stats.poses += len(spec.arcs)
            stats.frames_s += result.frames_s
            stats.recognition_s += result.recognition_s
            if changed and time.monotonic() - saved_at > TABLE_SAVE_EVERY_S:
                table.save(table_path)
                saved_at, changed = time.monotonic(), False
            yield len(spec.arcs)
    finally:
        if changed:
            table.save(table_path)


def build_with_progress(
    root: Path,
    spec: CacheSpec,
    workers: int,
    description: str,
    table_path: Path | None = None,
    ray_address: str | None = None,
) -> BuildStats:
    """:func:`build` with a progress bar (on stderr) counting poses, the rows already built
    included; returns the build's :class:`BuildStats`."""
    from activeface.reporting import Progress, progress_console

    stats = BuildStats()
    poses = len(spec.scenes) * spec.poses_per_scene
    with Progress(console=progress_console()) as progress:
        task = progress.add_task(description, total=poses)
        progress.update(task, completed=poses - len(missing_rows(root, spec)) * len(spec.arcs))
        for count in build(root, spec, workers, table_path, stats, ray_address):
            progress.advance(task, count)
    return stats


# -- serving ---------------------------------------------------------------------------------


def _load_scene(
    root: Path, spec: CacheSpec, scene: int
) -> tuple[
    CompressedFrames, NDArray[np.int16], NDArray[np.float32], NDArray[np.uint8], NDArray[np.bool_]
]:
    """One scene's rows: its frames compressed, its recognitions stacked (n_radius_steps,
    n_arcs)."""
    frames, nearest, distance, faces, skipped = [], [], [], [], []
    no_skips = np.zeros(len(spec.arcs), np.bool_)
    for radius in spec.radius_steps:
        with np.load(_row_path(root, scene, radius)) as row:
            frames.append(row["obs"])
            nearest.append(row["nearest"])
            distance.append(row["distance"])
            faces.append(row["faces"])
            skipped.append(row.get("skipped", no_skips))
    return (
        CompressedFrames(np.stack(frames)),
        np.stack(nearest),
        np.stack(distance),
        np.stack(faces),
        np.stack(skipped),
    )


class RenderCache:
    """A built cache in memory: frames (each zlib-compressed, :mod:`activeface.sim.frame_store`)
    and recognitions indexed by scene and grid pose."""

    def __init__(
        self,
        spec: CacheSpec,
        observations: list[CompressedFrames],
        nearest: list[NDArray[np.int16]],
        distance: list[NDArray[np.float32]],
        faces: list[NDArray[np.uint8]],
        skipped: list[NDArray[np.bool_]],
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
        self._skipped = skipped
        self._radius0 = spec.config.min_radius_steps
        positions = spec.config.arc_positions
        self._arc_slot = np.full(positions, -1, np.int64)
        for slot, arc in enumerate(spec.arcs):
            self._arc_slot[arc] = slot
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
        with ThreadPoolExecutor(os.cpu_count()) as pool:  # zlib works outside the GIL
            scenes = list(
                pool.map(lambda scene: _load_scene(root, spec, scene), range(len(spec.scenes)))
            )
        observations, nearest, distance, faces, skipped = (
            list(column) for column in zip(*scenes, strict=True)
        )
        return cls(spec, observations, nearest, distance, faces, skipped)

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
        return self._observations[scene].frame(row, slot)

    def skipped(self, scene: int) -> NDArray[np.bool_]:
        """Poses of ``scene`` outside the reach rule (recorded as no face without running the
        recognizer), shape (n_radius_steps, n_arcs) as :meth:`rewards`."""
        return self._skipped[scene]

    def distances(self, scene: int) -> NDArray[np.float32]:
        """Embedding distance from the largest face to the nearest identity at each pose of
        ``scene`` (NaN: no face, or skipped), shape (n_radius_steps, n_arcs) as :meth:`rewards`."""
        return self._distance[scene]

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
        recognised = confidences(self._distance[scene].astype(np.float64), cutoff_distance)
        return np.where(self._nearest[scene] == self.scene_person[scene], recognised, 0.0)

    def pose(self, scene: int, grid: GridPose) -> Pose:
        """The world pose, as :meth:`World.pose` gives it, without a PyBullet client."""
        return world_pose(self.config, self.scenes[scene], self._eyes_m[scene], grid)

    def content_digest(self) -> str:
        """sha256 naming the cache's content wherever it and its people live: the manifest
        without the people's paths (their digests stay) and every frame and recognition. (Row
        files embed zip timestamps, so their own sha256 differ between two equal builds.)"""
        digest = hashlib.sha256(self.spec.portable_json().encode())
        for scene, arrays in enumerate(
            zip(self._observations, self._nearest, self._distance, self._faces, strict=True)
        ):
            # The skipped masks only with a reach rule: caches without one keep their digests.
            extra = [] if self.spec.reach is None else [self._skipped[scene]]
            frames, *recognitions = arrays
            for chunk in frames.raw_bytes():
                digest.update(chunk)
            for array in [*recognitions, *extra]:
                digest.update(np.ascontiguousarray(array).tobytes())
        return digest.hexdigest()

    @property
    def nbytes(self) -> int:
        """Bytes the frames take in memory (compressed)."""
        return sum(o.nbytes for o in self._observations)
