"""The Prometheus registry every activeface process starts from.

Each process keeps its own registry (tests run several in one interpreter), so the default
process, platform and garbage-collector collectors are added to it here, with one
``activeface_build_info`` series naming the component and version. Durations are in seconds
(``*_seconds``), as Prometheus asks.
"""

from __future__ import annotations

import platform
from typing import TYPE_CHECKING

from activeface import __version__

if TYPE_CHECKING:
    from prometheus_client import CollectorRegistry

#: Latency buckets in seconds, from 0.1 ms (a policy step) to 10 s (a recognition on a slow link).
LATENCY_BUCKETS_S = (
    0.0001, 0.00025, 0.0005, 0.001, 0.002, 0.003, 0.005, 0.01, 0.025, 0.05,
    0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
)  # fmt: skip


def process_registry(component: str) -> CollectorRegistry:
    """A registry with the process collectors and ``activeface_build_info{component, version,
    python}`` set to 1 (``component``: "server", "edge", "camera", ...)."""
    from prometheus_client import (
        CollectorRegistry,
        Gauge,
        GCCollector,
        PlatformCollector,
        ProcessCollector,
    )

    registry = CollectorRegistry()
    ProcessCollector(registry=registry)
    PlatformCollector(registry=registry)
    GCCollector(registry=registry)
    build = Gauge(
        "activeface_build_info",
        "Always 1: the running component, its version and Python's.",
        ["component", "version", "python"],
        registry=registry,
    )
    build.labels(component, __version__, platform.python_version()).set(1)
    return registry


def serve_metrics(port: int, registry: CollectorRegistry) -> None:
    """``registry`` served on ``port`` (all interfaces, ``/metrics``) from a daemon thread; a
    port that cannot be bound is a :class:`~activeface.errors.CommandError` naming
    ``--metrics-port``."""
    from prometheus_client import start_http_server

    from activeface.errors import CommandError

    try:
        start_http_server(port, registry=registry)
    except OSError as error:
        raise CommandError(f"--metrics-port {port}: {error.strerror or error}") from None
