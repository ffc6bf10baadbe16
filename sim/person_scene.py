"""PyBullet (DIRECT, TinyRenderer) views of one exported person, for checks and previews.

The person stands at the origin facing +x. The camera sits at eye height, ``distance_m``
(horizontal) from the midpoint of the eyes, and looks at it; ``yaw_deg`` moves it around the
vertical axis: 0 in front of the face, +90 on the person's left (+y), 180 behind.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import pybullet
import pybullet_data
from numpy.typing import NDArray

from activeface.sim.settings import FOV_DEG

#: The check's camera: 640x480, 60 degrees vertical field of view.
WIDTH_PX = 640
HEIGHT_PX = 480


@dataclass(frozen=True)
class Light:
    """TinyRenderer lighting.

    ``azimuth_deg`` is the light's direction around z relative to the camera's (0: from the
    camera), ``elevation_deg`` its height above the horizon, ``colour`` RGB multipliers in [0, 1].
    """

    azimuth_deg: float = 0.0
    elevation_deg: float = 35.0
    colour: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.6
    diffuse: float = 0.45
    specular: float = 0.05


def random_light(rng: np.random.Generator) -> Light:
    """A lighting change: direction within +-60 degrees of the camera's, tint and contrast."""
    tint = 1.0 + rng.normal(0.0, 1.0, 3) * np.array([0.06, 0.04, 0.08])
    red, green, blue = (float(c) for c in np.clip(tint, 0.75, 1.0))
    return Light(
        azimuth_deg=float(rng.uniform(-60, 60)),
        elevation_deg=float(rng.uniform(10, 60)),
        colour=(red, green, blue),
        ambient=float(rng.uniform(0.5, 0.8)),
        diffuse=float(rng.uniform(0.3, 0.6)),
        specular=float(rng.uniform(0.0, 0.15)),
    )


def load_person_body(
    client: int, person_dir: Path, yaw_deg: float = 0.0
) -> tuple[int, dict[str, Any]]:
    """Load the person exported in ``person_dir``, turned ``yaw_deg`` about z (0: facing +x).

    Returns the body id and the identity card. PyBullet caches meshes and textures by file
    name, so every person (and every build attempt) must live at its own path.
    """
    shape = pybullet.createVisualShape(
        pybullet.GEOM_MESH, fileName=str(person_dir / "person.obj"), physicsClientId=client
    )
    orientation = pybullet.getQuaternionFromEuler([0.0, 0.0, math.radians(yaw_deg)])
    body = pybullet.createMultiBody(
        baseMass=0, baseVisualShapeIndex=shape, baseOrientation=orientation,
        physicsClientId=client,
    )  # fmt: skip
    texture = pybullet.loadTexture(str(person_dir / "texture.png"), physicsClientId=client)
    pybullet.changeVisualShape(
        body, -1, textureUniqueId=texture, rgbaColor=[1, 1, 1, 1], physicsClientId=client
    )
    card: dict[str, Any] = json.loads((person_dir / "identity.json").read_text())
    return body, card


def render_camera(
    client: int,
    camera_m: tuple[float, float, float],
    target_m: tuple[float, float, float],
    light: Light,
    light_azimuth_deg: float,
    width_px: int,
    height_px: int,
    fov_deg: float = FOV_DEG,
    far_m: float = 30.0,
    renderer: int = pybullet.ER_TINY_RENDERER,
) -> NDArray[np.uint8]:
    """TinyRenderer RGB image, shape (height_px, width_px, 3), of a camera at ``camera_m``
    looking at ``target_m`` (z up); the light comes from world azimuth ``light_azimuth_deg``
    (degrees from +x) at ``light.elevation_deg`` (the light arguments are TinyRenderer's).
    Nothing beyond ``far_m`` is drawn."""
    view = pybullet.computeViewMatrix(list(camera_m), list(target_m), [0, 0, 1])
    projection = pybullet.computeProjectionMatrixFOV(fov_deg, width_px / height_px, 0.05, far_m)
    azimuth = math.radians(light_azimuth_deg)
    elevation = math.radians(light.elevation_deg)
    direction = [
        math.cos(elevation) * math.cos(azimuth),
        math.cos(elevation) * math.sin(azimuth),
        math.sin(elevation),
    ]
    _, _, rgba, _, _ = pybullet.getCameraImage(
        width_px, height_px, view, projection,
        lightDirection=direction, lightColor=list(light.colour), lightDistance=10.0,
        lightAmbientCoeff=light.ambient, lightDiffuseCoeff=light.diffuse,
        lightSpecularCoeff=light.specular, shadow=0,
        renderer=renderer, physicsClientId=client,
    )  # fmt: skip
    pixels = np.asarray(rgba, dtype=np.uint8).reshape(height_px, width_px, 4)
    return np.ascontiguousarray(pixels[:, :, :3])


class PersonScene:
    """A PyBullet DIRECT client with a floor and at most one person; a context manager."""

    def __init__(self) -> None:
        self._client = pybullet.connect(pybullet.DIRECT)
        pybullet.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=self._client)
        pybullet.loadURDF("plane.urdf", physicsClientId=self._client)
        self._body: int | None = None
        self._eye_center_m: tuple[float, float, float] = (0.0, 0.0, 1.6)

    def load_person(self, person_dir: Path) -> dict[str, Any]:
        """Show the person exported in ``person_dir`` (replacing any other); returns its card."""
        if self._body is not None:
            pybullet.removeBody(self._body, physicsClientId=self._client)
        self._body, card = load_person_body(self._client, person_dir)
        x, y, z = (float(value) for value in card["eye_center_m"])
        self._eye_center_m = (x, y, z)
        return card

    def render(
        self,
        distance_m: float,
        yaw_deg: float,
        light: Light | None = None,
        width_px: int = WIDTH_PX,
        height_px: int = HEIGHT_PX,
        crop: float = 1.0,
    ) -> NDArray[np.uint8]:
        """RGB uint8 image of shape (height_px / crop, width_px / crop, 3).

        ``crop`` > 1 renders only the central 1/crop of the view at the same pixel scale: a
        cheap stand-in for cropping the full image (the build's screening uses it).
        """
        light = light or Light()
        fov_deg = math.degrees(2 * math.atan(math.tan(math.radians(FOV_DEG / 2)) / crop))
        ex, ey, ez = self._eye_center_m
        yaw = math.radians(yaw_deg)
        camera = (ex + distance_m * math.cos(yaw), ey + distance_m * math.sin(yaw), ez)
        return render_camera(
            self._client,
            camera,
            self._eye_center_m,
            light,
            yaw_deg + light.azimuth_deg,
            round(width_px / crop),
            round(height_px / crop),
            fov_deg,
        )

    def close(self) -> None:
        pybullet.disconnect(self._client)

    def __enter__(self) -> PersonScene:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
