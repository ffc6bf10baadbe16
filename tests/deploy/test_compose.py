"""compose.yaml: validated by docker-compose where installed, services, mounts, drone ids."""

from __future__ import annotations

import re

import pytest
from deploy_files import (
    COMPOSE,
    DEPLOY,
    PROMETHEUS,
    compose_file,
    compose_services,
    dockerfile_of,
    find_tool,
    load_yaml,
    run_tool,
)

pytestmark = pytest.mark.integration


def _compose_validator() -> list[str] | None:
    docker = find_tool("docker")
    if docker and run_tool([docker, "compose", "version"]).returncode == 0:
        return [docker, "compose"]
    legacy = find_tool("docker-compose")
    return [legacy] if legacy else None


def test_compose_file_is_valid() -> None:
    validator = _compose_validator()
    if validator is None:
        pytest.skip("no compose validator: apt-get install -y docker-compose")
    result = run_tool([*validator, "-f", str(COMPOSE), "config", "-q"])
    assert result.returncode == 0, result.stderr
    # The same validator refuses a broken copy: it really checks the file.
    broken = COMPOSE.read_text().replace('    command: ["edge"]', '    commandd: ["edge"]')
    assert broken != COMPOSE.read_text()
    result = run_tool([*validator, "-f", "-", "config", "-q"], input=broken, cwd=DEPLOY)
    assert result.returncode != 0 and "commandd" in result.stderr


def test_compose_services_and_dependencies() -> None:
    services = compose_services()
    assert set(services) == {"zenohd", "server", "sim", "edge", "prometheus", "grafana"}
    for name, service in services.items():
        assert service.get("healthcheck", {}).get("test"), f"{name} has no healthcheck"
        image = service["image"]
        assert re.search(r":[\w.${}:\-]+$", image) and not image.endswith(":latest"), image
        for dependency, spec in service.get("depends_on", {}).items():
            assert dependency in services, dependency
            assert spec["condition"] in ("service_healthy", "service_completed_successfully")
    edge_deps = services["edge"]["depends_on"]
    assert {"zenohd", "server", "sim"} <= set(edge_deps)
    assert services["zenohd"]["image"].startswith("eclipse/zenoh:")


def test_compose_mounts_exist_and_volumes_are_declared() -> None:
    compose = compose_file()
    declared = set(compose.get("volumes") or {})
    used: set[str] = set()
    for name, service in compose["services"].items():
        for volume in service.get("volumes", []):
            source, target = volume.split(":")[:2]
            if source.startswith("."):
                assert (COMPOSE.parent / source).exists(), f"{name}: {source}"
            else:
                used.add(source)
            assert target.startswith("/"), target
    assert used == declared


def test_server_data_dir_is_a_volume() -> None:
    server = compose_services()["server"]
    dockerfile = dockerfile_of(server)
    data_dir = {**dockerfile.env(), **server.get("environment", {})}["ACTIVEFACE_DATA_DIR"]
    targets = {v.split(":")[1] for v in server["volumes"] if not v.startswith(".")}
    assert data_dir in targets
    assert any(data_dir in v for v in dockerfile.final.all("VOLUME"))


def test_compose_drone_ids_agree() -> None:
    """The sim's --drone, its env (read by its health check) and the edge's drone are one id."""
    from activeface.cli import build_parser

    services = compose_services()
    sim = services["sim"]
    args = build_parser().parse_args(sim["command"])
    assert args.drone == sim["environment"]["ACTIVEFACE_DRONE"]
    assert services["edge"]["environment"]["ACTIVEFACE_DRONE"] == args.drone
    labels = [
        c.get("labels", {}).get("drone")
        for job in load_yaml(PROMETHEUS)["scrape_configs"]
        if job["job_name"] == "activeface-edge"
        for c in job["static_configs"]
    ]
    assert labels == [args.drone]
