"""Opening Zenoh sessions the same way in every process (the flags of docs/protocol.md).

Default: peer mode, multicast scouting off, explicit endpoints, and the reconnection settings
below. ``--zenoh-config FILE`` loads a zenoh JSON5 config instead (it then decides reconnection
too); ``--zenoh-mode`` / ``--zenoh-listen`` / ``--zenoh-connect`` given on top of it still apply.

Reconnection (docs/protocol.md, "Faults and reconnection"): zenoh re-opens a lost link by itself,
a peer to its ``connect`` endpoints and a client to its router, retrying with exponential backoff.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from pydantic import BaseModel, Field

from activeface.config import cli

if TYPE_CHECKING:
    import zenoh

#: The drone id (``<drone>`` of every key, docs/protocol.md) of every process that speaks the
#: contract when none is given: the edge, the simulated drone, the camera, MAVLink and ROS 2
#: drivers, so that processes started with their defaults meet. "sim0" is the simulator's,
#: which was first; give each real drone an id of its own.
DEFAULT_DRONE = "sim0"

ZenohMode = Literal["peer", "client", "router"]

# zenoh retries a lost link after 1 s, doubling up to 4 s; a shorter backoff resumes the loop
# within ~2 s of a restarted router or peer coming back, at the cost of one TCP connect attempt
# every 2 s while it is away.
CONNECT_RETRY = {"period_init_ms": 250, "period_max_ms": 2000, "period_increase_factor": 2}
# zenoh's client gives up at once when its router is not up at start-up; waiting a little lets
# processes and their router start (or restart) in any order. Peers already retry forever.
CLIENT_CONNECT_TIMEOUT_MS = 10_000


class ZenohSettings(BaseModel):
    """Zenoh part of a process's settings (``ACTIVEFACE_ZENOH_*`` through the owner)."""

    zenoh_mode: ZenohMode | None = Field(
        default=None, description="peer (default without a config file), client or router."
    )
    zenoh_listen: list[str] = Field(
        default_factory=list,
        description="Endpoints to listen on (repeat the flag), e.g. tcp/127.0.0.1:7447.",
        json_schema_extra=cli(repeat=True, metavar="ENDPOINT"),
    )
    zenoh_connect: list[str] = Field(
        default_factory=list,
        description="Endpoints to connect to (repeat the flag), e.g. tcp/127.0.0.1:7447.",
        json_schema_extra=cli(repeat=True, metavar="ENDPOINT"),
    )
    zenoh_config: Path | None = Field(
        default=None,
        description="A zenoh JSON5 config file.",
        json_schema_extra=cli(metavar="FILE"),
    )


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """The zenoh Config that :func:`open_session` uses."""
    import zenoh  # here, not at the top: the CLI adds these flags on installs without zenoh

    mode = settings.zenoh_mode
    if settings.zenoh_config is not None:
        # Typed here: zenoh's stubs return typing.Self, which Python 3.10's typing lacks (Any).
        config: zenoh.Config = zenoh.Config.from_file(str(settings.zenoh_config))
    else:
        config = zenoh.Config()
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
        config.insert_json5("connect/timeout_ms", json.dumps({"client": CLIENT_CONNECT_TIMEOUT_MS}))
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
