"""Container health checks for the activeface images (Docker HEALTHCHECK, compose healthcheck).

    python healthcheck.py server   # GET /readyz on the port ServerSettings reads
    python healthcheck.py edge     # GET /metrics on the edge's ACTIVEFACE_METRICS_PORT
    python healthcheck.py sim      # a real camera/hires query to the drone, over Zenoh

Each check reads the same ``ACTIVEFACE_*`` variables as the process it checks, through that
process's own settings class, so a container configured by environment is checked where it
really listens. Exit 0: healthy; 1: unhealthy (the reason goes to stdout, which Docker keeps).
"""

from __future__ import annotations

import argparse
import json
import sys
import urllib.error
import urllib.request
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import zenoh

    from activeface.zenoh_session import ZenohSettings

# Addresses a server binds to that a client on the same host reaches through loopback.
_WILDCARDS = {"", "0.0.0.0", "::", "[::]"}


def _get(url: str, timeout_s: float) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as response:
            return int(response.status), bytes(response.read())
    except urllib.error.HTTPError as error:
        return int(error.code), b""


def check_server(path: str, timeout_s: float) -> str | None:
    """None when ``path`` (default /readyz: models loaded, gallery open) answers 200."""
    from activeface.server.settings import ServerSettings

    settings = ServerSettings()
    host = "127.0.0.1" if settings.host in _WILDCARDS else settings.host
    url = f"http://{host}:{settings.port}{path}"
    try:
        status, _ = _get(url, timeout_s)
    except OSError as error:
        return f"{url}: {error}"
    return None if status == 200 else f"{url}: HTTP {status}"


def check_edge(timeout_s: float) -> str | None:
    """None when the edge's Prometheus endpoint serves the edge's own series."""
    from activeface.client.settings import EdgeSettings

    port = EdgeSettings().metrics_port
    if port == 0:
        return "ACTIVEFACE_METRICS_PORT is 0 (metrics off): nothing to check"
    url = f"http://127.0.0.1:{port}/metrics"
    try:
        status, body = _get(url, timeout_s)
    except OSError as error:
        return f"{url}: {error}"
    if status != 200:
        return f"{url}: HTTP {status}"
    # Another exporter on that port would also answer 200: ask for the edge's series.
    if b"activeface_edge_" not in body:
        return f"{url}: no activeface_edge_* series"
    return None


def _mode_endpoints(value: object, mode: str) -> list[str]:
    """Endpoints of a zenoh ``listen``/``connect`` value: a list, or a dict per mode."""
    if isinstance(value, dict):
        value = value.get(mode, [])
    return [str(e) for e in value] if isinstance(value, list) else []


def _loopback(endpoint: str) -> str | None:
    """``endpoint`` as a local client dials it; None for a random port (port 0)."""
    protocol_part, _, address = endpoint.partition("/")
    host, _, port = address.split("#")[0].rpartition(":")
    if port in ("", "0"):
        return None
    if host.strip("[]") in ("0.0.0.0", "::", ""):
        host = "127.0.0.1"
    return f"{protocol_part}/{host}:{port}"


def probe_config(settings: ZenohSettings, connect_timeout_s: float) -> zenoh.Config:
    """The process's own zenoh config, turned into a prober's: it listens nowhere (the drone
    holds those ports), dials what the drone dials plus, in peer mode, what it listens on, and
    waits at most ``connect_timeout_s`` for those links (a config's own start-up wait, meant
    for a process racing its router, would outlast the health check's timeout)."""
    from activeface.zenoh_session import zenoh_config

    config = zenoh_config(settings)
    mode = json.loads(config.get_json("mode"))
    connect = _mode_endpoints(json.loads(config.get_json("connect/endpoints")), mode)
    if mode != "client":
        listen = _mode_endpoints(json.loads(config.get_json("listen/endpoints")), mode)
        connect += [e for e in map(_loopback, listen) if e is not None and e not in connect]
    config.insert_json5("listen/endpoints", "[]")
    config.insert_json5("connect/endpoints", json.dumps(connect))
    config.insert_json5("connect/timeout_ms", json.dumps(max(1, round(connect_timeout_s * 1000))))
    return config


def check_sim(timeout_s: float) -> str | None:
    """None when the drone answers a camera/hires query with a frame that follows the contract."""
    import zenoh

    from activeface import protocol
    from activeface.sim.settings import DroneSettings

    settings = DroneSettings()
    key = protocol.key(settings.drone, protocol.CAMERA_HIRES)
    try:
        # Half the budget to reach the drone (or its router), half for its answer.
        with zenoh.open(probe_config(settings, timeout_s / 2)) as session:
            for reply in session.get(key, timeout=timeout_s / 2):
                sample = reply.ok
                if sample is None:
                    continue
                attachment = sample.attachment.to_bytes() if sample.attachment else None
                protocol.decode_frame(sample.payload.to_bytes(), attachment)
                return None
    except protocol.MessageError as error:
        return f"{key}: bad frame: {error}"
    except Exception as error:  # zenoh raises its own ZError: any failure to ask is unhealthy
        return f"{key}: {type(error).__name__}: {error}"
    return f"{key}: no reply within {timeout_s} s"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--timeout-s", dest="timeout_s", type=float, default=3.0, help="budget of the whole check"
    )
    checks = parser.add_subparsers(dest="check", required=True)
    server = checks.add_parser("server", help="GET PATH on the recognition service")
    server.add_argument("--path", default="/readyz", help="/readyz (default) or /healthz")
    checks.add_parser("edge", help="GET /metrics on the edge's metrics port")
    checks.add_parser("sim", help="query the drone's camera/hires over Zenoh")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.check == "server":
        problem = check_server(args.path, args.timeout_s)
    elif args.check == "edge":
        problem = check_edge(args.timeout_s)
    else:
        problem = check_sim(args.timeout_s)
    if problem is not None:
        print(f"unhealthy: {problem}")
        return 1
    print("healthy")
    return 0


if __name__ == "__main__":
    sys.exit(main())
