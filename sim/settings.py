"""Options of the simulator's commands: :class:`DroneSettings` (``activeface sim --drone``,
also ``ACTIVEFACE_*``) and the one-shot commands' (flags only). Nothing heavy is imported here:
the command line is built from these models without loading PyBullet."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from activeface.actions import ARC_STEP_DEG, STEP_BUDGET, STEP_M
from activeface.config import JsonOutput, cli, parse_size
from activeface.frames import RESIZE_METHODS, ResizeMethod
from activeface.zenoh_session import DEFAULT_DRONE, ZenohSettings

#: The paper's start grids: Table I (setup 1) distances; Table II (setup 2) distances x angles.
PAPER_GRID: dict[int, tuple[tuple[float, ...], tuple[float, ...]]] = {
    1: ((1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 10.0, 15.0, 20.0), (0.0,)),
    2: ((3.0, 5.0, 7.0), (0.0, 60.0, 120.0, 180.0, 240.0, 300.0)),
}

RADIUS_STEP_M = STEP_M
"""The pose grid's radius step: one forward or backward move."""
FOV_DEG = 60.0
"""The cameras' vertical field of view."""

RecognitionMode = Literal["window", "full"]
"""What the recognizer sees: the recognition camera's centred face window, or its full frame
(the deployed truth: the drone sends full frames to the service)."""


@dataclass(frozen=True)
class WorldConfig:
    """Everything about the world that changes pixels or the action geometry (stored in render
    caches' manifests; each field's ``metadata["description"]`` is its help)."""

    room_side_m: float = field(
        default=50.0, metadata={"description": "Side of the square room around the person."}
    )
    policy_width_px: int = field(
        default=400, metadata={"description": "Policy camera (camera/rgb) width."}
    )
    policy_height_px: int = field(default=300, metadata={"description": "Policy camera height."})
    hires_width_px: int = field(
        default=1024, metadata={"description": "Recognition camera (camera/hires) width."}
    )
    hires_height_px: int = field(
        default=768, metadata={"description": "Recognition camera height."}
    )
    observation_width_px: int = field(
        default=0,
        metadata={
            "description": "The env's observations: the policy frame resized to this width (0: "
            "the policy camera's), as the edge resizes frames for a policy."
        },
    )
    observation_height_px: int = field(
        default=0, metadata={"description": "The observations' height (0: the policy camera's)."}
    )
    observation_resize: ResizeMethod = field(
        default="area",
        metadata={
            "description": "The resize that makes observations (the policy's card names it)."
        },
    )
    fov_deg: float = field(
        default=FOV_DEG, metadata={"description": "Vertical field of view of both cameras."}
    )
    arc_step_deg: float = field(
        default=ARC_STEP_DEG, metadata={"description": "Arc step of the pose grid (divides 360)."}
    )
    min_distance_m: float = field(default=0.5, metadata={"description": "Nearest pose."})
    max_distance_m: float = field(default=20.0, metadata={"description": "Farthest pose."})
    props_seed: int = field(default=0, metadata={"description": "Seed of the room props."})
    renderer: Literal["tiny", "egl"] = field(
        default="tiny",
        metadata={
            "description": "tiny: TinyRenderer (CPU, deterministic; caches are built with it); "
            "egl: PyBullet's EGL plugin (GPU OpenGL) where it loads, else tiny with a warning."
        },
    )

    def __post_init__(self) -> None:
        if not 0 < self.min_distance_m < self.max_distance_m < self.room_side_m / 2:
            raise ValueError("need 0 < min_distance_m < max_distance_m < room_side_m / 2")
        if not 0 < self.arc_step_deg <= 90 or (360 / self.arc_step_deg) % 1:
            raise ValueError("arc_step_deg must divide 360 and be in (0, 90]")
        if self.observation_resize not in RESIZE_METHODS:
            raise ValueError(f"observation_resize must be one of {', '.join(RESIZE_METHODS)}")

    @property
    def observation_size(self) -> tuple[int, int]:
        """(width, height) of the env's observations."""
        return (
            self.observation_width_px or self.policy_width_px,
            self.observation_height_px or self.policy_height_px,
        )

    @property
    def min_radius_steps(self) -> int:
        return round(self.min_distance_m / RADIUS_STEP_M)

    @property
    def max_radius_steps(self) -> int:
        return round(self.max_distance_m / RADIUS_STEP_M)

    @property
    def arc_positions(self) -> int:
        """Distinct arc poses around the person (360 / arc_step_deg)."""
        return round(360 / self.arc_step_deg)


def world_field(name: str, **bounds: Any) -> Any:
    """A settings field for :class:`WorldConfig`'s field ``name``, with its default and help."""
    (world,) = [f for f in fields(WorldConfig) if f.name == name]
    return Field(default=world.default, description=world.metadata["description"], **bounds)


_WORLD = WorldConfig()


class DroneSettings(BaseSettings, ZenohSettings):
    """Settings of ``activeface sim --drone``; fields are also ``ACTIVEFACE_<FIELD>``."""

    model_config = SettingsConfigDict(env_prefix="ACTIVEFACE_", extra="ignore")

    drone: str = Field(default=DEFAULT_DRONE, description="Drone id: the <drone> of every key.")
    mode: Literal["lockstep", "realtime"] = Field(
        default="lockstep",
        description="lockstep: the next frame once the last one's command is in; realtime: "
        "frames at --fps, whatever the edge does.",
    )
    fps: float = Field(default=10.0, gt=0, le=240, description="realtime frame rate.")
    human: Path | None = Field(
        default=None, description="A person folder (identity.json) or a people root."
    )
    person: int = Field(default=0, ge=0, description="Index of the person under a people root.")
    setup: Literal[1, 2] = Field(default=2, description="1: distance only; 2: around the person.")
    seed: int = Field(default=0, description="Heading, light and start angle.")
    distance_m: float = Field(default=5.0, gt=0, description="Start distance.")
    arc_deg: float | None = Field(default=None, description="Start angle; random when unset.")
    # The world's fields the drone takes: defaults and help are WorldConfig's (see world()).
    policy_width_px: int = world_field("policy_width_px", gt=0)
    policy_height_px: int = world_field("policy_height_px", gt=0)
    hires_width_px: int = world_field("hires_width_px", gt=0)
    hires_height_px: int = world_field("hires_height_px", gt=0)
    renderer: Literal["tiny", "egl"] = world_field("renderer")
    recognition: RecognitionMode = Field(
        default="full",
        description="camera/hires answers: the full recognition frame (the deployed truth) or "
        "only the centred face window (cheap, for training-like runs).",
    )
    resend_s: float = Field(
        default=1.0,
        gt=0,
        description="lockstep: a frame without a command is sent again after this.",
    )

    def world(self) -> WorldConfig:
        """The drone's world: :class:`WorldConfig` with the fields set here."""
        names = {f.name for f in fields(WorldConfig)} & set(type(self).model_fields)
        return WorldConfig(**{name: getattr(self, name) for name in names})


# -- the one-shot commands' options (flags only) ------------------------------------------------

_SIZE = cli(parse=parse_size, metavar="WxH")


class HumansBuildOptions(BaseModel):
    """``activeface humans build``."""

    count: int = Field(default=12, ge=1, description="People to build.")
    seed: int = Field(ge=0, description="The people's seed.")
    out: Path = Field(description="Root folder: people go to OUT/seed_<seed>/person_XX.")


class _HumansQueryOptions(BaseModel):
    dir: Path = Field(description="A `humans build` root.", json_schema_extra=cli(positional=True))
    queries: int = Field(default=12, ge=1, description="Query renders per person.")
    seed: int = Field(default=0, description="Seed of the query poses and lights.")
    cutoff_distance: float | None = Field(
        default=None, gt=0, description="Cut-off a (default: the simulator's, activeface.decision)."
    )


class HumansCheckOptions(_HumansQueryOptions, JsonOutput):
    """``activeface humans check``."""


class HumansPreviewOptions(_HumansQueryOptions):
    """``activeface humans preview``."""

    out: Path = Field(description="The contact sheet PNG to write.")


class HumansGalleryOptions(BaseModel):
    """``activeface humans gallery``."""

    dir: Path = Field(description="A `humans build` root.", json_schema_extra=cli(positional=True))
    size: tuple[int, int] = Field(
        default=(_WORLD.hires_width_px, _WORLD.hires_height_px),
        description="Gallery image size (the recognition camera's).",
        json_schema_extra=_SIZE,
    )


class CacheBuildOptions(BaseModel):
    """``activeface sim cache build``."""

    humans: Path = Field(description="People root.")
    out: Path = Field(description="Cache directory.")
    setup: Literal[1, 2] = Field(default=2, description="1 caches arc 0 only.")
    people: int | None = Field(default=None, ge=1, description="Use only the first N people.")
    scenes_per_person: int = Field(default=1, ge=1, description="Headings and lights per person.")
    seed: int = Field(default=0, description="Scene headings and lights.")
    workers: int = Field(default=1, ge=1, description="Processes.")
    policy_size: tuple[int, int] = Field(
        default=(_WORLD.policy_width_px, _WORLD.policy_height_px),
        description="Policy camera size.",
        json_schema_extra=_SIZE,
    )
    hires_size: tuple[int, int] = Field(
        default=(_WORLD.hires_width_px, _WORLD.hires_height_px),
        description="Recognition camera size.",
        json_schema_extra=_SIZE,
    )
    obs_size: tuple[int, int] = Field(
        default=(0, 0),
        description="Store observations resized to this (0x0: the policy camera's size).",
        json_schema_extra=_SIZE,
    )
    min_distance_m: float = Field(
        default=_WORLD.min_distance_m, gt=0, description="Nearest cached pose."
    )
    max_distance_m: float | None = Field(
        default=None,
        gt=0,
        description="Farthest cached pose (default: 20 for setup 1, 8 for setup 2: its starts "
        "reach 8 m).",
    )
    arc_step_deg: float = Field(
        default=_WORLD.arc_step_deg, gt=0, description="Arc step between poses."
    )
    recognition: RecognitionMode = Field(
        default="window", description="What the recognizer sees: the face window or the full frame."
    )
    reach: bool = Field(
        default=True,
        description="Skip the recognizer where it could not find a face (the reach rule of "
        "activeface.sim.reach: far off the face's front, or the face too small); --no-reach "
        "recognises every pose.",
    )
    recognitions: Path | None = Field(
        default=None,
        description="Recognition table to take recognitions from and add new ones to (default: "
        "OUT/recognitions.npz); a table of other inputs is refused.",
    )
    ray: str | None = Field(
        default=None,
        description="Build the rows on the Ray cluster at ADDRESS (its head's host:port, or auto) "
        "with --workers actors (default: a local process pool).",
        json_schema_extra=cli(metavar="ADDRESS"),
    )


class CacheInfoOptions(BaseModel):
    """``activeface sim cache info``."""

    dir: Path = Field(description="A render cache.", json_schema_extra=cli(positional=True))


class CacheOracleOptions(BaseModel):
    """``activeface sim cache oracle``."""

    dir: Path = Field(
        description="A built render cache.", json_schema_extra=cli(positional=True, metavar="CACHE")
    )
    budget: int = Field(default=STEP_BUDGET, ge=1, description="Steps, the final stay included.")
    cutoff_distance: float | None = Field(
        default=None, gt=0, description="Cut-off a (default: the simulator's, activeface.decision)."
    )
    json_path: str | None = Field(
        default=None,
        description="Every start pose and the cells as JSON (to PATH, or stdout without one).",
        json_schema_extra=cli(aliases=["--json"], metavar="PATH", bare="-"),
    )
    md_path: str | None = Field(
        default=None,
        description="The cells as a markdown table (to PATH, or stdout without one; the default "
        "output).",
        json_schema_extra=cli(aliases=["--md"], metavar="PATH", bare="-"),
    )
    plot_path: Path | None = Field(
        default=None, description="PNG plot.", json_schema_extra=cli(aliases=["--plot"])
    )


class SimBenchOptions(JsonOutput):
    """``activeface bench sim``."""

    humans: Path | None = Field(default=None, description="People root (default: one built).")
    steps: int = Field(default=200, ge=1, description="Live env steps to time.")


class CacheBenchOptions(JsonOutput):
    """``activeface bench cache``."""

    humans_seed: int = Field(
        description="People seed (built once into the cache dir; use one you did not develop on)."
    )
    humans: int = Field(default=4, ge=4, description="People.")
    poses: int = Field(default=400, ge=1, description="Random parity poses.")
    seed: int = Field(default=0, description="Seed of the parity poses.")
    workers: int = Field(default=2, ge=1, description="Processes.")
    obs_size: tuple[int, int] = Field(
        default=(160, 120),
        description="Observation size of the timed scenes (the training one).",
        json_schema_extra=_SIZE,
    )
    max_arc_deg: float = Field(
        default=180.0, ge=0, le=180, description="Parity poses within this angle of the face."
    )
    skip_sample: int = Field(
        default=400,
        ge=1,
        description="Poses the reach rule skips, recognised all the same to check it misses none.",
    )
