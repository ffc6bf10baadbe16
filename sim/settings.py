"""Options of the simulator's commands: :class:`DroneSettings` (``activeface sim --drone``,
also ``ACTIVEFACE_*``) and the one-shot commands' (flags only). Nothing heavy is imported here:
the command line is built from these models without loading PyBullet."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from activeface.config import cli, parse_size
from activeface.zenoh_session import ZenohSettings

#: The paper's start grids: Table I (setup 1) distances; Table II (setup 2) distances x angles.
PAPER_GRID: dict[int, tuple[tuple[float, ...], tuple[float, ...]]] = {
    1: ((1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 10.0, 15.0, 20.0), (0.0,)),
    2: ((3.0, 5.0, 7.0), (0.0, 60.0, 120.0, 180.0, 240.0, 300.0)),
}

RecognitionMode = Literal["window", "full"]
"""What the recognizer sees: the recognition camera's centred face window, or its full frame
(the deployed truth: the drone sends full frames to the service)."""


class DroneSettings(BaseSettings, ZenohSettings):
    """Settings of ``activeface sim --drone``; fields are also ``ACTIVEFACE_<FIELD>``."""

    model_config = SettingsConfigDict(env_prefix="ACTIVEFACE_", extra="ignore")

    drone: str = Field(default="sim0", description="Drone id: the <drone> of every key.")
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
    policy_width_px: int = Field(default=400, gt=0, description="camera/rgb width.")
    policy_height_px: int = Field(default=300, gt=0, description="camera/rgb height.")
    hires_width_px: int = Field(default=1024, gt=0, description="camera/hires width.")
    hires_height_px: int = Field(default=768, gt=0, description="camera/hires height.")
    renderer: Literal["tiny", "egl"] = Field(
        default="tiny", description="TinyRenderer (CPU, deterministic) or PyBullet's EGL."
    )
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


# -- the one-shot commands' options (flags only) ------------------------------------------------

_SIZE = cli(parse=parse_size, metavar="WxH")
_JSON = cli(aliases=["--json"])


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


class HumansCheckOptions(_HumansQueryOptions):
    """``activeface humans check``."""

    json_output: bool = Field(
        default=False, description="Print one JSON object.", json_schema_extra=_JSON
    )


class HumansPreviewOptions(_HumansQueryOptions):
    """``activeface humans preview``."""

    out: Path = Field(description="The contact sheet PNG to write.")


class HumansGalleryOptions(BaseModel):
    """``activeface humans gallery``."""

    dir: Path = Field(description="A `humans build` root.", json_schema_extra=cli(positional=True))
    size: tuple[int, int] = Field(
        default=(1024, 768), description="Gallery image size.", json_schema_extra=_SIZE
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
        default=(400, 300), description="Policy camera size.", json_schema_extra=_SIZE
    )
    hires_size: tuple[int, int] = Field(
        default=(1024, 768), description="Recognition camera size.", json_schema_extra=_SIZE
    )
    obs_size: tuple[int, int] = Field(
        default=(0, 0),
        description="Store observations resized to this (0x0: the policy camera's size).",
        json_schema_extra=_SIZE,
    )
    min_distance_m: float = Field(default=0.5, gt=0, description="Nearest cached pose.")
    max_distance_m: float | None = Field(
        default=None,
        gt=0,
        description="Farthest cached pose (default: 20 for setup 1, 8 for setup 2: its starts "
        "reach 8 m).",
    )
    arc_step_deg: float = Field(default=5.0, gt=0, description="Arc step between poses.")
    recognition: RecognitionMode = Field(
        default="window", description="What the recognizer sees: the face window or the full frame."
    )


class CacheInfoOptions(BaseModel):
    """``activeface sim cache info``."""

    dir: Path = Field(description="A render cache.", json_schema_extra=cli(positional=True))


class CacheOracleOptions(BaseModel):
    """``activeface sim cache oracle``."""

    dir: Path = Field(
        description="A built render cache.", json_schema_extra=cli(positional=True, metavar="CACHE")
    )
    budget: int = Field(default=400, ge=1, description="Steps, the final stay included.")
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


class SimBenchOptions(BaseModel):
    """``activeface bench sim``."""

    humans: Path | None = Field(default=None, description="People root (default: one built).")
    steps: int = Field(default=200, ge=1, description="Live env steps to time.")
    json_output: bool = Field(
        default=False, description="Print one JSON object.", json_schema_extra=_JSON
    )


class CacheBenchOptions(BaseModel):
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
    json_output: bool = Field(
        default=False, description="Print one JSON object.", json_schema_extra=_JSON
    )
