"""The images' health checks: their commands parse, and each one run against a real HTTP
server, edge metrics or Zenoh peer and router."""

from __future__ import annotations

import importlib.util
import json
import re
import subprocess
import sys
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, HTTPServer
from pathlib import Path
from types import ModuleType
from typing import Any, ClassVar

import numpy as np
import pytest
import zenoh
from deploy_files import (
    DEPLOY,
    DOCKERFILES,
    HEALTHCHECK,
    clean_env,
    compose_services,
    healthcheck_argv,
    os_env,
    parse_dockerfile,
    run_tool,
)

from activeface import protocol
from activeface.process import free_port

pytestmark = pytest.mark.integration


def _healthcheck_module() -> ModuleType:
    spec = importlib.util.spec_from_file_location("activeface_deploy_healthcheck", HEALTHCHECK)
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _healthcheck_commands() -> list[tuple[str, list[str], str]]:
    """(origin, argv, the process the image runs) of each check of our images."""
    commands = [
        (p.name, healthcheck_argv(parse_dockerfile(p)), p.name.removesuffix(".Dockerfile"))
        for p in DOCKERFILES
    ]
    for name, service in compose_services().items():
        if "build" in service:
            process = Path(service["build"]["dockerfile"]).name.removesuffix(".Dockerfile")
            commands.append((f"compose {name}", service["healthcheck"]["test"][1:], process))
    return commands


HEALTHCHECK_COMMANDS = _healthcheck_commands()


@pytest.mark.parametrize(
    ("origin", "argv", "process"), HEALTHCHECK_COMMANDS, ids=[c[0] for c in HEALTHCHECK_COMMANDS]
)
def test_healthcheck_commands_parse(origin: str, argv: list[str], process: str) -> None:
    """Our images' checks run healthcheck.py where the Dockerfiles copy it, with valid args."""
    assert argv[0] == "python", origin
    copies = [
        rest.split()[-1]
        for p in DOCKERFILES
        for rest in parse_dockerfile(p).final.all("COPY")
        if "healthcheck.py" in rest
    ]
    assert argv[1] in copies, origin
    args = _healthcheck_module().build_parser().parse_args(argv[2:])
    assert args.check == process


class _Handler(BaseHTTPRequestHandler):
    routes: ClassVar[dict[str, tuple[int, bytes]]] = {}

    def do_GET(self) -> None:
        status, body = self.routes.get(self.path, (404, b""))
        self.send_response(status)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, format: str, *args: Any) -> None:
        pass


@pytest.fixture()
def http_server() -> Iterator[tuple[int, dict[str, tuple[int, bytes]]]]:
    """A loopback HTTP server answering what the test puts in its routes."""
    routes: dict[str, tuple[int, bytes]] = {}
    handler = type("Handler", (_Handler,), {"routes": routes})
    server = HTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield server.server_address[1], routes
    finally:
        server.shutdown()
        server.server_close()


def test_server_healthcheck_script_follows_readyz(
    http_server: tuple[int, dict[str, tuple[int, bytes]]], monkeypatch: pytest.MonkeyPatch
) -> None:
    port, routes = http_server
    clean_env(monkeypatch)
    env = {"ACTIVEFACE_HOST": "0.0.0.0", "ACTIVEFACE_PORT": str(port)}

    def check() -> subprocess.CompletedProcess[str]:
        # As Docker runs it: the script by path, exit status decides.
        return run_tool([sys.executable, str(HEALTHCHECK), "server"], env={**os_env(), **env})

    routes["/readyz"] = (503, b'{"error": {"code": "not_ready"}}')
    assert check().returncode == 1
    routes["/readyz"] = (200, b'{"status": "ready"}')
    result = check()
    assert result.returncode == 0, result.stdout
    env["ACTIVEFACE_PORT"] = str(free_port())
    assert check().returncode == 1


def test_edge_healthcheck_reads_the_edge_metrics(
    http_server: tuple[int, dict[str, tuple[int, bytes]]], monkeypatch: pytest.MonkeyPatch
) -> None:
    from prometheus_client import start_http_server

    from activeface.client.edge import _Metrics

    healthcheck = _healthcheck_module()
    clean_env(monkeypatch)
    port = free_port()
    server, thread = start_http_server(port, addr="127.0.0.1", registry=_Metrics().registry)
    try:
        monkeypatch.setenv("ACTIVEFACE_METRICS_PORT", str(port))
        assert healthcheck.main(["edge"]) == 0
    finally:
        server.shutdown()
        server.server_close()
        thread.join(5)
    # Something else answering on that port is not the edge.
    other_port, routes = http_server
    routes["/metrics"] = (200, b"process_cpu_seconds_total 1.0\n")
    monkeypatch.setenv("ACTIVEFACE_METRICS_PORT", str(other_port))
    assert healthcheck.main(["edge"]) == 1
    monkeypatch.setenv("ACTIVEFACE_METRICS_PORT", "0")
    assert healthcheck.main(["edge"]) == 1


def _fake_drone(session: zenoh.Session, drone: str, valid: bool) -> Any:
    """A queryable answering camera/hires like the simulator does (or with a broken frame)."""
    image = np.zeros((6, 8, 3), dtype=np.uint8)

    def reply(query: zenoh.Query) -> None:
        payload, attachment = protocol.encode_frame(image, 3, 1)
        query.reply(query.key_expr, payload if valid else payload[:-1], attachment=attachment)

    return session.declare_queryable(protocol.key(drone, protocol.CAMERA_HIRES), reply)


def _zenoh_session(mode: str, listen: list[str], connect: list[str]) -> zenoh.Session:
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("listen/endpoints", json.dumps(listen))
    config.insert_json5("connect/endpoints", json.dumps(connect))
    return zenoh.open(config)


def test_sim_healthcheck_queries_a_peer_drone(monkeypatch: pytest.MonkeyPatch) -> None:
    """A standalone sim in peer mode: the check dials the drone's own listen endpoint."""
    healthcheck = _healthcheck_module()
    clean_env(monkeypatch)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    monkeypatch.setenv("ACTIVEFACE_DRONE", "hc1")
    monkeypatch.setenv("ACTIVEFACE_ZENOH_LISTEN", json.dumps([endpoint]))
    with _zenoh_session("peer", [endpoint], []) as drone:
        with _fake_drone(drone, "hc1", valid=True):
            assert healthcheck.main(["--timeout-s", "2", "sim"]) == 0
        with _fake_drone(drone, "hc1", valid=False):
            assert healthcheck.main(["--timeout-s", "2", "sim"]) == 1
        monkeypatch.setenv("ACTIVEFACE_DRONE", "nobody")
        assert healthcheck.main(["--timeout-s", "0.5", "sim"]) == 1


def test_sim_healthcheck_through_a_router_with_the_client_config(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """The compose set-up: drone and check are clients of a router (client.json5, with the
    router's address swapped for a loopback one)."""
    healthcheck = _healthcheck_module()
    clean_env(monkeypatch)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client_config = tmp_path / "zenoh.json5"
    text = (DEPLOY / "zenoh" / "client.json5").read_text()
    client_config.write_text(re.sub(r"tcp/zenohd:\d+", endpoint, text))
    monkeypatch.setenv("ACTIVEFACE_DRONE", "hc2")
    monkeypatch.setenv("ACTIVEFACE_ZENOH_CONFIG", str(client_config))
    with (
        _zenoh_session("router", [endpoint], []),
        _zenoh_session("client", [], [endpoint]) as drone,
        _fake_drone(drone, "hc2", valid=True),
    ):
        assert healthcheck.main(["--timeout-s", "2", "sim"]) == 0
    # Router gone: the client cannot open its session at all.
    assert healthcheck.main(["--timeout-s", "0.5", "sim"]) == 1
