"""Settings of the command-line clients of the recognition service (``ACTIVEFACE_*`` env)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict

from activeface.paths import default_data_dir


class ApiKeySettings(BaseSettings):
    """Where a client finds the service's gallery key (also needed to post telemetry)."""

    model_config = SettingsConfigDict(env_prefix="ACTIVEFACE_", extra="ignore")

    api_key: SecretStr | None = None
    api_key_file: Path | None = Field(
        default=None,
        description="File holding the gallery key; default: the local server's data_dir/api_key.",
    )

    def resolve_api_key(self) -> str | None:
        """The key from ACTIVEFACE_API_KEY, else from the key file (a local server's by default)."""
        if self.api_key:
            return self.api_key.get_secret_value()
        path = self.api_key_file or default_data_dir() / "api_key"
        if path.is_file():
            return path.read_text().strip() or None
        return None


class ClientSettings(ApiKeySettings):
    model_config = SettingsConfigDict(env_prefix="ACTIVEFACE_", extra="ignore")

    server_url: str = Field(default="http://127.0.0.1:8000", pattern=r"^https?://[^\s/]+")
    timeout_s: float = Field(default=30.0, gt=0)
