"""The simulated world: a square room, one person at its centre, a drone with two cameras.

Geometry (metres, degrees, z up): the person stands at the origin facing world heading
``person_yaw_deg`` (degrees from +x). The drone flies at the person's eye height on a circle
around the eyes' vertical axis; its pose is two integers on the action grid,
``radius_steps`` (radius = ``radius_steps * RADIUS_STEP_M``) and ``arc_steps`` (angle around the
person = ``arc_steps * arc_step_deg``, 0 in front of the face, positive towards the person's
left), and its cameras always look at the midpoint of the eyes. Integer poses keep every pose
exactly on the grid, so a render cache can serve them.

Cameras: the *policy* camera (default 400 x 300, the paper's input) renders every frame; the
*recognition* camera (default 1024 x 768) renders only on demand. Both share the vertical field
of view and the pose. The recognition camera can also render just a centred *window* of its
frame (:func:`recognition_window_px`): the same focal length and pixel pitch with a narrower
frustum, so the window equals the matching crop of the full frame at a fraction of the cost of
rendering and searching the whole frame. The face is always at the centre, because the camera
looks at the eyes.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import pybullet
import pybullet_data
from numpy.typing import NDArray
from PIL import Image

from activeface.actions import Action
from activeface.frames import resize_frame
from activeface.paths import default_cache_dir
from activeface.protocol import Pose
from activeface.sim.person_scene import Light, load_person_body, render_camera
from activeface.sim.settings import RADIUS_STEP_M, RecognitionMode, WorldConfig

log = logging.getLogger(__name__)

#: The face window: ``WINDOW_MARGIN`` x the height a face of ``WINDOW_FACE_HEIGHT_M`` (brows to
#: chin, with room for the forehead) has in the recognition camera's pixels at the pose's
#: distance, and never below ``WINDOW_MIN_PX`` (HOG upsampled once needs an 80 px window). Face
#: boxes measured 0.49-0.97 of that height, so a box fills at most half the window (a 2.5 margin
#: recognised no closer to the full frame and cost 1.6x the pixels, see docs/simulator.md).
WINDOW_FACE_HEIGHT_M = 0.25
WINDOW_MARGIN = 2.0
WINDOW_MIN_PX = 96


def focal_length_px(config: WorldConfig) -> float:
    """The recognition camera's focal length in pixels (from its height and vertical fov)."""
    return (config.hires_height_px / 2) / math.tan(math.radians(config.fov_deg / 2))


def face_height_px(config: WorldConfig, distance_m: float) -> float:
    """The height in recognition-camera pixels of :data:`WINDOW_FACE_HEIGHT_M` at
    ``distance_m`` (measured dlib face boxes of the simulated people: 0.49-0.97 of it)."""
    return WINDOW_FACE_HEIGHT_M * focal_length_px(config) / distance_m


def recognition_window_px(config: WorldConfig, distance_m: float) -> tuple[int, int]:
    """(width, height) in pixels of the face window at ``distance_m`` from the eyes.

    A square of :data:`WINDOW_MARGIN` x the face's height in pixels, at least
    :data:`WINDOW_MIN_PX`, clipped to the full frame. Each side has the parity of the frame's,
    so the window is exactly the centred crop ``[(H - h) / 2, (H + h) / 2)`` of the frame.
    """
    side_px = max(WINDOW_MIN_PX, math.ceil(WINDOW_MARGIN * face_height_px(config, distance_m)))

    def fit(full_px: int) -> int:
        if side_px >= full_px:
            return full_px
        return side_px + (full_px - side_px) % 2

    return fit(config.hires_width_px), fit(config.hires_height_px)


def centered_crop(frame: NDArray[np.uint8], width_px: int, height_px: int) -> NDArray[np.uint8]:
    """The centred ``width_px`` x ``height_px`` crop of ``frame`` (H, W, 3): what the recognition
    window shows of the full frame."""
    top = (frame.shape[0] - height_px) // 2
    left = (frame.shape[1] - width_px) // 2
    return frame[top : top + height_px, left : left + width_px]


@dataclass(frozen=True)
class GridPose:
    """A drone pose on the action grid (see the module docstring)."""

    radius_steps: int
    arc_steps: int

    @property
    def distance_m(self) -> float:
        return self.radius_steps * RADIUS_STEP_M


def apply_action(pose: GridPose, action: Action, config: WorldConfig) -> GridPose:
    """The pose after ``action``; a move past the distance limits leaves the pose unchanged.

    FORWARD/BACKWARD change the radius by one 0.1 m step. LEFT/RIGHT move one arc step along
    the circle: the drone faces the person, so its own left is clockwise seen from above,
    towards the person's right (decreasing arc angle).
    """
    if action is Action.FORWARD:
        radius = pose.radius_steps - 1
        return GridPose(radius, pose.arc_steps) if radius >= config.min_radius_steps else pose
    if action is Action.BACKWARD:
        radius = pose.radius_steps + 1
        return GridPose(radius, pose.arc_steps) if radius <= config.max_radius_steps else pose
    if action is Action.LEFT:
        return GridPose(pose.radius_steps, (pose.arc_steps - 1) % config.arc_positions)
    if action is Action.RIGHT:
        return GridPose(pose.radius_steps, (pose.arc_steps + 1) % config.arc_positions)
    return pose


@dataclass(frozen=True)
class Scene:
    """What one episode looks like apart from the drone: who, which way they face, the light.

    ``light.azimuth_deg`` is relative to the person's facing direction (0: light from in front).
    """

    person_dir: Path
    person_yaw_deg: float
    light: Light


def eye_position_m(card: dict[str, Any], scene: Scene) -> tuple[float, float, float]:
    """World position of the midpoint of the eyes of the person of ``card`` in ``scene``."""
    x, y, z = (float(value) for value in card["eye_center_m"])
    yaw = math.radians(scene.person_yaw_deg)
    return (x * math.cos(yaw) - y * math.sin(yaw), x * math.sin(yaw) + y * math.cos(yaw), z)


def world_pose(
    config: WorldConfig, scene: Scene, eye_m: tuple[float, float, float], grid: GridPose
) -> Pose:
    """The camera's world pose at ``grid``, the person's eyes being at ``eye_m``."""
    arc_deg = grid.arc_steps * config.arc_step_deg
    heading = math.radians(scene.person_yaw_deg + arc_deg)
    ex, ey, ez = eye_m
    return Pose(
        radius_m=round(grid.distance_m, 6),
        arc_deg=(arc_deg + 180.0) % 360.0 - 180.0,
        x_m=ex + grid.distance_m * math.cos(heading),
        y_m=ey + grid.distance_m * math.sin(heading),
        z_m=ez,
        heading_deg=(scene.person_yaw_deg + arc_deg + 180.0) % 360.0,
    )


class World:
    """A PyBullet DIRECT client with the room, its props and the current scene's person."""

    def __init__(self, config: WorldConfig | None = None) -> None:
        self.config = config or WorldConfig()
        self._client = pybullet.connect(pybullet.DIRECT)
        pybullet.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=self._client)
        self._renderer = self._load_renderer()
        self._build_room()
        self._person_body: int | None = None
        self._scene: Scene | None = None
        self._eye_m: tuple[float, float, float] = (0.0, 0.0, 1.6)
        self.card: dict[str, Any] = {}

    # -- scene -------------------------------------------------------------------------------

    def set_scene(self, scene: Scene) -> None:
        """Show ``scene``'s person (reloaded only when the person or their heading changes)."""
        previous = self._scene
        self._scene = scene
        if (
            previous is not None
            and previous.person_dir == scene.person_dir
            and previous.person_yaw_deg == scene.person_yaw_deg
        ):
            return
        if self._person_body is not None:
            pybullet.removeBody(self._person_body, physicsClientId=self._client)
        self._person_body, self.card = load_person_body(
            self._client, scene.person_dir, scene.person_yaw_deg
        )
        self._eye_m = eye_position_m(self.card, scene)

    @property
    def eye_m(self) -> tuple[float, float, float]:
        """World position of the midpoint of the current person's eyes."""
        return self._eye_m

    @property
    def scene(self) -> Scene:
        if self._scene is None:
            raise RuntimeError("no scene set: call set_scene first")
        return self._scene

    # -- cameras -----------------------------------------------------------------------------

    def pose(self, grid: GridPose) -> Pose:
        """World pose of the drone's camera at ``grid`` (for ``info`` and the state topic)."""
        return world_pose(self.config, self.scene, self._eye_m, grid)

    def render_policy(self, grid: GridPose) -> NDArray[np.uint8]:
        """Policy camera frame, uint8 (policy_height_px, policy_width_px, 3)."""
        return self._render(grid, self.config.policy_width_px, self.config.policy_height_px)

    def render_observation(self, grid: GridPose) -> NDArray[np.uint8]:
        """The env's observation: the policy frame at ``config.observation_size``."""
        width_px, height_px = self.config.observation_size
        return resize_frame(
            self.render_policy(grid), width_px, height_px, self.config.observation_resize
        )

    def render_hires(self, grid: GridPose) -> NDArray[np.uint8]:
        """Recognition camera frame, uint8 (hires_height_px, hires_width_px, 3)."""
        return self._render(grid, self.config.hires_width_px, self.config.hires_height_px)

    def render_hires_window(self, grid: GridPose) -> NDArray[np.uint8]:
        """The recognition camera's centred face window at ``grid``, uint8 (h, w, 3) with
        (w, h) = :func:`recognition_window_px` (same pixels as that crop of the full frame)."""
        width_px, height_px = recognition_window_px(self.config, grid.distance_m)
        # The same focal length over fewer rows: tan(fov_window / 2) = h / H * tan(fov / 2).
        half_tan = (
            height_px
            / self.config.hires_height_px
            * math.tan(math.radians(self.config.fov_deg / 2))
        )
        return self._render(grid, width_px, height_px, math.degrees(2 * math.atan(half_tan)))

    def render_recognition(self, grid: GridPose, mode: RecognitionMode) -> NDArray[np.uint8]:
        """What the recognizer sees at ``grid``: the face window or the full hires frame."""
        if mode == "window":
            return self.render_hires_window(grid)
        if mode == "full":
            return self.render_hires(grid)
        raise ValueError(f"recognition mode must be 'window' or 'full', got {mode!r}")

    def _render(
        self, grid: GridPose, width_px: int, height_px: int, fov_deg: float | None = None
    ) -> NDArray[np.uint8]:
        scene = self.scene
        pose = self.pose(grid)
        return render_camera(
            self._client,
            (pose.x_m, pose.y_m, pose.z_m),
            self._eye_m,
            scene.light,
            scene.person_yaw_deg + scene.light.azimuth_deg,
            width_px,
            height_px,
            fov_deg or self.config.fov_deg,
            far_m=self.config.room_side_m * 1.5,
            renderer=self._renderer,
        )

    def _load_renderer(self) -> int:
        if self.config.renderer == "tiny":
            return int(pybullet.ER_TINY_RENDERER)
        import pkgutil

        loader = pkgutil.get_loader("eglRenderer")
        plugin = -1
        if loader is not None:
            filename = loader.get_filename()  # type: ignore[attr-defined]
            plugin = pybullet.loadPlugin(
                filename, "_eglRendererPlugin", physicsClientId=self._client
            )
        if plugin < 0:
            log.warning("PyBullet's EGL renderer did not load; using TinyRenderer")
            return int(pybullet.ER_TINY_RENDERER)
        return int(pybullet.ER_BULLET_HARDWARE_OPENGL)

    # -- room --------------------------------------------------------------------------------

    def _build_room(self) -> None:
        """Floor, four textured walls and a few props along them (from ``props_seed``)."""
        client = self._client
        half = self.config.room_side_m / 2
        rng = np.random.default_rng(np.random.SeedSequence([self.config.props_seed, 0x200]))
        pybullet.loadURDF("plane.urdf", physicsClientId=client)
        wall_texture = pybullet.loadTexture(
            str(_wall_texture(self.config.props_seed)), physicsClientId=client
        )
        height_m = 6.0
        for angle in (0.0, 90.0, 180.0, 270.0):
            rad = math.radians(angle)
            body = _box(
                client,
                (0.2, half, height_m / 2),
                (half * math.cos(rad), half * math.sin(rad), height_m / 2),
                angle,
                (1.0, 1.0, 1.0),
            )
            pybullet.changeVisualShape(
                body, -1, textureUniqueId=wall_texture, physicsClientId=client
            )
        for _ in range(10):
            angle = float(rng.uniform(0, 360))
            distance = float(rng.uniform(half * 0.85, half * 0.95))
            size = rng.uniform((0.3, 0.3, 0.4), (1.5, 1.5, 2.5))
            colour = rng.uniform(0.15, 0.95, 3)
            rad = math.radians(angle)
            _box(
                client,
                (float(size[0]), float(size[1]), float(size[2])),
                (distance * math.cos(rad), distance * math.sin(rad), float(size[2])),
                float(rng.uniform(0, 90)),
                (float(colour[0]), float(colour[1]), float(colour[2])),
            )

    def close(self) -> None:
        pybullet.disconnect(self._client)

    def __enter__(self) -> World:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _box(
    client: int,
    half_extents_m: tuple[float, float, float],
    position_m: tuple[float, float, float],
    yaw_deg: float,
    rgb: tuple[float, float, float],
) -> int:
    shape = pybullet.createVisualShape(
        pybullet.GEOM_BOX, halfExtents=list(half_extents_m), rgbaColor=[*rgb, 1.0],
        physicsClientId=client,
    )  # fmt: skip
    return int(
        pybullet.createMultiBody(
            baseMass=0,
            baseVisualShapeIndex=shape,
            basePosition=list(position_m),
            baseOrientation=pybullet.getQuaternionFromEuler([0, 0, math.radians(yaw_deg)]),
            physicsClientId=client,
        )
    )


def _wall_texture(seed: int) -> Path:
    """A painted-panel wall texture for ``seed``, written once into the cache directory."""
    path = default_cache_dir() / "world" / f"wall_{seed}.png"
    if path.exists():
        return path
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x3A11]))
    panels = rng.uniform(0.35, 0.85, (4, 16, 3))
    image = np.kron(panels, np.ones((64, 32, 1)))
    image *= 1.0 - 0.08 * rng.random(image.shape[:2])[:, :, None]
    image[:, ::32] *= 0.6  # panel seams
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(f".{os.getpid()}.tmp.png")  # processes may race to build it
    Image.fromarray((image * 255).astype(np.uint8)).save(partial)
    partial.replace(path)
    return path
