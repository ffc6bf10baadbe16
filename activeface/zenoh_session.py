"""Opening Zenoh sessions the same way in every process (DESIGN.md: shared Zenoh flags).

Default: peer mode, multicast scouting off, explicit endpoints. ``--zenoh-config FILE`` loads a
zenoh JSON5 config instead; ``--zenoh-mode`` / ``--zenoh-listen`` / ``--zenoh-connect`` given on
top of it still apply.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from pydantic import BaseModel, Field

if TYPE_CHECKING:
    import zenoh

ZenohMode = Literal["peer", "client", "router"]


class ZenohSettings(BaseModel):
    """Zenoh part of a process's settings (``ACTIVEFACE_ZENOH_*`` through the owner)."""

    zenoh_mode: ZenohMode | None = Field(
        default=None, description="peer (default without a config file), client or router."
    )
    zenoh_listen: list[str] = Field(
        default_factory=list, description="Endpoints to listen on, e.g. tcp/127.0.0.1:7447."
    )
    zenoh_connect: list[str] = Field(
        default_factory=list, description="Endpoints to connect to, e.g. tcp/127.0.0.1:7447."
    )
    zenoh_config: Path | None = Field(default=None, description="A zenoh JSON5 config file.")


def add_zenoh_flags(parser: argparse.ArgumentParser) -> None:
    """The shared flags; dests match :class:`ZenohSettings` fields (defaults None)."""
    group = parser.add_argument_group("zenoh")
    group.add_argument("--zenoh-mode", dest="zenoh_mode", choices=["peer", "client", "router"])
    group.add_argument(
        "--zenoh-listen", dest="zenoh_listen", action="append", metavar="ENDPOINT",
        help="listen endpoint (repeatable), e.g. tcp/127.0.0.1:7447",
    )  # fmt: skip
    group.add_argument(
        "--zenoh-connect", dest="zenoh_connect", action="append", metavar="ENDPOINT",
        help="connect endpoint (repeatable), e.g. tcp/127.0.0.1:7447",
    )  # fmt: skip
    group.add_argument("--zenoh-config", dest="zenoh_config", type=Path, metavar="FILE")


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """The zenoh Config that :func:`open_session` uses."""
    import zenoh  # here, not at the top: the CLI adds these flags on installs without zenoh

    mode = settings.zenoh_mode
    if settings.zenoh_config is not None:
        config = zenoh.Config.from_file(str(settings.zenoh_config))
    else:
        config = zenoh.Config()
        config.insert_json5("scouting/multicast/enabled", "false")
        mode = mode or "peer"
    if mode is not None:
        config.insert_json5("mode", json.dumps(mode))
    if settings.zenoh_listen:
        config.insert_json5("listen/endpoints", json.dumps(settings.zenoh_listen))
    if settings.zenoh_connect:
        config.insert_json5("connect/endpoints", json.dumps(settings.zenoh_connect))
    return config


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """A new session; the caller closes it (``with open_session(...) as session``)."""
    import zenoh

    return zenoh.open(zenoh_config(settings))
