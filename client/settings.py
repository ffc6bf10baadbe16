"""Settings of the command-line clients of the recognition service (``ACTIVEFACE_*`` env)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from activeface.actions import STEP_BUDGET
from activeface.config import SERVER_URL_PATTERN, cli
from activeface.paths import default_data_dir
from activeface.policies import resolve_optional_policy
from activeface.private import read_key_file
from activeface.zenoh_session import DEFAULT_DRONE, ZenohSettings

UploadEncoding = Literal["jpeg", "png"]
"""How the edge sends recognition images (:func:`activeface.client.http.fitted_upload`)."""
RuleCamera = Literal["recognition", "policy"]
"""The camera the rule-based controllers detect faces in (docs/edge.md)."""


class ApiKeySettings(BaseSettings):
    """Where a client finds its API key: the edge needs one of scope ``recognize``, the gallery
    commands an ``admin`` one (``activeface keys add``; docs/api.md, Keys)."""

    model_config = SettingsConfigDict(env_prefix="ACTIVEFACE_", extra="ignore")

    api_key: SecretStr | None = None
    api_key_file: Path | None = Field(
        default=None,
        description="File holding the API key (missing or unreadable: exit 2; named, it wins "
        "over ACTIVEFACE_API_KEY); default: the local server's admin key, data_dir/api_key, if "
        "there is one.",
    )

    @property
    def api_key_path(self) -> Path | None:
        """The file the key is read from (and watched): the one named, else none when
        ``ACTIVEFACE_API_KEY`` gives the key, else the local server's."""
        if self.api_key_file is not None:
            return self.api_key_file
        if self.api_key:
            return None
        return default_data_dir() / "api_key"

    def resolve_api_key(self) -> str | None:
        """The key from the file named (``--api-key-file``: it wins over ACTIVEFACE_API_KEY, as
        a flag wins over the environment; missing or unreadable it is an UnsafeFileError, one
        line and exit 2, never "no key"), else ACTIVEFACE_API_KEY, else the local server's
        default file when there is one."""
        if self.api_key_file is not None:
            return read_key_file(self.api_key_file)
        if self.api_key:
            return self.api_key.get_secret_value()
        default = default_data_dir() / "api_key"
        return read_key_file(default, "the local server's key file") if default.exists() else None


class ServiceSettings(ApiKeySettings):
    """Where a client finds the recognition service, and its key."""

    model_config = SettingsConfigDict(env_prefix="ACTIVEFACE_", extra="ignore")

    server_url: str = Field(
        default="http://127.0.0.1:8000",
        pattern=SERVER_URL_PATTERN,
        description="The recognition service.",
        json_schema_extra=cli(aliases=["--server"]),
    )


class ClientSettings(ServiceSettings):
    timeout_s: float = Field(default=30.0, gt=0, description="Per request.")


class EdgeSettings(ServiceSettings, ZenohSettings):
    """Settings of ``activeface edge``; every field is also ``ACTIVEFACE_<FIELD>``."""

    model_config = SettingsConfigDict(env_prefix="ACTIVEFACE_", extra="ignore")

    drone: str = Field(default=DEFAULT_DRONE, description="Drone id: the <drone> of every key.")
    controller: Literal["policy", "rule", "rule-paper", "static"] = Field(
        default="policy",
        description="rule: searches when it sees no face; rule-paper: hovers (the paper's).",
    )
    rule_camera: RuleCamera = Field(
        default="recognition",
        description="Where rule/rule-paper look for faces: the recognition camera (camera/hires "
        "at every pose, as far as the recognizer sees) or the policy frame (camera/rgb).",
    )
    policy: Path | None = Field(
        default=None,
        description="Exported policy (.onnx + .json), or a shipped one by name: setup1, setup2, "
        "setup2.int8, ... (activeface models list); default: the shipped policy-setup<N> of "
        "--setup.",
    )
    setup: Literal[1, 2] = Field(
        default=2,
        description="rule/static: the moves they make; policy: the shipped policy flown "
        "without --policy (a --policy's setup is its model card's).",
    )
    onnx_threads: int = Field(default=1, ge=0, description="ONNX Runtime threads of the policy.")
    onnx_providers: list[str] = Field(
        default_factory=list,
        description="ONNX Runtime execution providers of the policy, in order (repeat the flag).",
        json_schema_extra=cli(aliases=["--onnx-provider"], repeat=True, metavar="PROVIDER"),
    )
    target: str | None = Field(default=None, description="Identity the mission looks for.")
    target_confidence: float = Field(
        default=0.5, ge=0, le=1, description="A recognition of the target this confident ends."
    )
    max_steps: int = Field(default=STEP_BUDGET, gt=0, description="Commands per mission.")
    missions: int = Field(default=1, ge=0, description="0: one mission after another, forever.")
    frame_timeout_s: float = Field(
        default=10.0,
        gt=0,
        description="A mission waiting this long for a frame gives up (end_reason "
        "frame_timeout; with --missions N the process then exits 3).",
    )
    hires_timeout_s: float = Field(
        default=1.0, gt=0, description="How long a camera/hires query may take."
    )
    max_frame_pixels: int = Field(
        default=3840 * 2160,
        gt=0,
        description="Frames (policy and hires) declaring more pixels, or with a larger payload "
        "than such an RGB8 frame, are dropped as malformed before decoding (3840x2160: 4K UHD).",
    )
    upload_encoding: UploadEncoding = Field(
        default="jpeg",
        description="How recognition images are sent: jpeg (--upload-jpeg-quality; at 90 ~1/6 "
        "of png's bytes) or png (lossless: the service sees the camera's pixels).",
    )
    # At 90 a 1024x768 photo is ~120 KB (~750 KB as PNG) and its distances to the enrolled face
    # moved by at most 0.04 (docs/edge.md); lower trades recognition margin for a slow link.
    upload_jpeg_quality: int = Field(
        default=90,
        ge=1,
        le=100,
        description="JPEG quality (1-100) of the recognition images with --upload-encoding jpeg.",
    )
    http_timeout_s: float = Field(default=5.0, gt=0, description="Per recognition request.")
    http_retries: int = Field(default=1, ge=0, description="Retries of a failed request.")
    breaker_failures: int = Field(default=2, gt=0, description="Failures that open the breaker.")
    breaker_reset_s: float = Field(default=2.0, gt=0, description="Open time before a retry.")
    # A refused key is no outage: it stays refused until someone changes it (client/refusals.py).
    refusal_backoff_s: float = Field(
        default=5.0,
        gt=0,
        description="After the service refuses the key (401/403): no recognition for this "
        "long, then one trial, the wait doubling after each refused one; a change of the key "
        "file ends the wait at once.",
    )
    refusal_backoff_max_s: float = Field(
        default=60.0,
        gt=0,
        description="The longest wait between trials of a refused key (60: at most one "
        "upload a minute).",
    )
    metrics_port: int = Field(default=0, ge=0, le=65535, description="Prometheus; 0: off.")
    summary_path: Path | None = Field(
        default=None,
        description="JSON lines, one per mission.",
        json_schema_extra=cli(aliases=["--summary"]),
    )
    dashboard: bool = Field(
        default=False, description="Feed the server's /dashboard (needs a recognize key)."
    )

    shipped_policy_name = field_validator("policy")(resolve_optional_policy)

    @model_validator(mode="after")
    def _backoff_in_order(self) -> EdgeSettings:
        if self.refusal_backoff_max_s < self.refusal_backoff_s:
            raise ValueError("refusal_backoff_max_s must be at least refusal_backoff_s")
        return self


class EnrollOptions(ClientSettings):
    """``activeface gallery enroll NAME IMAGE...``."""

    name: str = Field(description="The identity's name.", json_schema_extra=cli(positional=True))
    images: list[Path] = Field(
        description="Images of that person (JPEG, PNG, WebP).",
        json_schema_extra=cli(positional=True, metavar="IMAGE"),
    )


class DeleteOptions(ClientSettings):
    """``activeface gallery delete ID``."""

    identity_id: str = Field(
        description="The identity's id (from enroll or list).",
        json_schema_extra=cli(positional=True),
    )


class IdentifyOptions(ClientSettings):
    """``activeface identify IMAGE``."""

    image: Path = Field(
        description="The image to identify.", json_schema_extra=cli(positional=True)
    )


class DemoSettings(BaseSettings):
    """Settings of ``activeface demo``; fields are also ``ACTIVEFACE_DEMO_<FIELD>``."""

    model_config = SettingsConfigDict(env_prefix="ACTIVEFACE_DEMO_", extra="ignore")

    episodes: int = Field(default=3, gt=0, description="Missions to fly.")
    humans: int = Field(default=4, ge=1, le=50, description="People generated and enrolled.")
    humans_seed: int = Field(default=21, ge=0, description="Not a seed the policies trained on.")
    people_dir: Path | None = Field(default=None, description="An existing `humans build` root.")
    setup: Literal[1, 2] = Field(default=1, description="1: distance only; 2: around the person.")
    controller: Literal["policy", "rule", "rule-paper", "static"] = Field(
        default="policy", description="Who flies (rule-paper: the paper's rule-based agent)."
    )
    policy: Path | None = Field(
        default=None,
        description="A policy file or a shipped name (as the edge's); default: the shipped "
        "policy-setup<N>.",
    )
    min_distance_m: float = Field(default=1.5, gt=0, description="Nearest start.")
    max_distance_m: float = Field(
        default=5.0, gt=0, description="Farthest start, within the shipped policy's range."
    )
    max_steps: int = Field(default=STEP_BUDGET, gt=0, description="Commands per mission.")
    target_confidence: float = Field(
        default=0.2, ge=0, le=1, description="A correct recognition this confident ends a mission."
    )
    fps: float = Field(default=10.0, gt=0, description="The sim's realtime frame rate.")
    seed: int = Field(default=0, description="Who, from where, heading and light per mission.")
    port: int = Field(default=0, ge=0, le=65535, description="Server port; 0: a free one.")
    json_path: Path | None = Field(
        default=None,
        description="Write the results here.",
        json_schema_extra=cli(aliases=["--json"]),
    )
    log_dir: Path | None = Field(default=None, description="Child logs; default: a temp dir.")

    shipped_policy_name = field_validator("policy")(resolve_optional_policy)
