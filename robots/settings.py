"""Settings of the robot drivers (``activeface camera``, ``mavlink``, ``ros2``; light: pydantic
only). Every field is also ``ACTIVEFACE_<FIELD>``; a flag given wins over it."""

from __future__ import annotations

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from activeface.zenoh_session import ZenohSettings


class CameraSettings(BaseSettings, ZenohSettings):
    """``activeface camera``: an OpenCV source published as ``camera/rgb`` and ``camera/hires``."""

    model_config = SettingsConfigDict(env_prefix="ACTIVEFACE_", extra="ignore")

    drone: str = Field(default="drone0", description="Drone id: the <drone> of every key.")


class MavlinkSettings(BaseSettings, ZenohSettings):
    """``activeface mavlink``: ``cmd`` to MAVLink setpoints, the vehicle's telemetry back."""

    model_config = SettingsConfigDict(env_prefix="ACTIVEFACE_", extra="ignore")

    drone: str = Field(default="drone0", description="Drone id: the <drone> of every key.")


class Ros2Settings(BaseSettings, ZenohSettings):
    """``activeface ros2``: ROS 2 topics (CDR over Zenoh) to and from the activeface keys."""

    model_config = SettingsConfigDict(env_prefix="ACTIVEFACE_", extra="ignore")

    drone: str = Field(default="drone0", description="Drone id: the <drone> of every key.")
