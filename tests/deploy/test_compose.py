"""compose.yaml: validated by docker-compose where installed; services, mounts, secrets, the
PostgreSQL gallery of the replicas, drone ids and certificates."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import pytest
from deploy_files import (
    COMPOSE,
    COMPOSE_ENV,
    DEPLOY,
    PROMETHEUS,
    compose_file,
    compose_services,
    dockerfile_of,
    find_tool,
    interpolate,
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


def _validate(text: str, tmp_path: Path, env: dict[str, str]) -> tuple[int, str]:
    """``compose config -q`` of ``text`` as if it were deploy/compose.yaml, with ``env`` and an
    empty env file (a developer's deploy/.env does not count)."""
    validator = _compose_validator()
    if validator is None:
        pytest.skip("no compose validator: apt-get install -y docker-compose")
    env_file = tmp_path / "empty.env"
    env_file.write_text("")
    argv = [*validator, "--env-file", str(env_file), "-f", "-", "config", "-q"]
    result = run_tool(argv, input=text, cwd=DEPLOY, env=env)
    return result.returncode, result.stderr


def _env(**names: str) -> dict[str, str]:
    import os

    keep = {k: v for k, v in os.environ.items() if k in ("PATH", "HOME", "LANG", "DOCKER_HOST")}
    return {**keep, **names}


def test_compose_file_is_valid(tmp_path: Path) -> None:
    text = COMPOSE.read_text()
    code, stderr = _validate(text, tmp_path, _env(**COMPOSE_ENV))
    assert code == 0, stderr
    # The same validator refuses a broken copy: it really checks the file.
    broken = text.replace('    command: ["edge"]', '    commandd: ["edge"]')
    assert broken != text
    code, stderr = _validate(broken, tmp_path, _env(**COMPOSE_ENV))
    assert code != 0 and "commandd" in stderr


@pytest.mark.parametrize("missing", ["POSTGRES_PASSWORD", "GRAFANA_ADMIN_PASSWORD"])
def test_compose_refuses_to_run_without_the_passwords(tmp_path: Path, missing: str) -> None:
    """No default password: without deploy/.env compose stops and says what to set."""
    env = {k: v for k, v in COMPOSE_ENV.items() if k != missing}
    code, stderr = _validate(COMPOSE.read_text(), tmp_path, _env(**env))
    assert code != 0 and f"set {missing} in deploy/.env" in stderr


def _replicas(services: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """The services that run the server image."""
    return {
        name: s
        for name, s in services.items()
        if s.get("build", {}).get("dockerfile", "").endswith("server.Dockerfile")
    }


def test_compose_services_and_dependencies() -> None:
    services = compose_services()
    assert set(services) == {
        "postgres", "server-1", "server-2", "nginx",
        "zenohd", "sim", "edge", "prometheus", "grafana",
    }  # fmt: skip
    for name, service in services.items():
        assert service.get("healthcheck", {}).get("test"), f"{name} has no healthcheck"
        image = service["image"]
        assert re.search(r":[\w.${}:\-]+$", image) and not image.endswith(":latest"), image
        for dependency, spec in service.get("depends_on", {}).items():
            assert dependency in services, dependency
            assert spec["condition"] in ("service_healthy", "service_completed_successfully")
    assert {"zenohd", "nginx", "sim"} <= set(services["edge"]["depends_on"])
    assert set(services["nginx"]["depends_on"]) == set(_replicas(services))
    assert services["zenohd"]["image"].startswith("eclipse/zenoh:")
    assert services["nginx"]["image"].startswith("nginx:")  # the official images
    assert services["postgres"]["image"].startswith("postgres:")


def test_postgres_has_a_volume_and_a_pg_isready_healthcheck() -> None:
    postgres = compose_services()["postgres"]
    test = postgres["healthcheck"]["test"]
    assert test[:2] == ["CMD", "pg_isready"]
    env = postgres["environment"]
    assert test[test.index("--username") + 1] == env["POSTGRES_USER"]
    assert test[test.index("--dbname") + 1] == env["POSTGRES_DB"]
    (volume,) = postgres["volumes"]
    source, target = volume.split(":")
    assert source in compose_file()["volumes"] and target == "/var/lib/postgresql/data"
    assert "ports" not in postgres, "the database is reached inside the compose network only"


def test_two_replicas_share_the_postgresql_gallery_and_the_keys_file() -> None:
    services = compose_services()
    replicas = _replicas(services)
    assert len(replicas) == 2
    postgres = services["postgres"]["environment"]
    keys_volumes, data_volumes = set(), set()
    for name, replica in replicas.items():
        env = replica["environment"]
        url = urlsplit(interpolate(env["ACTIVEFACE_GALLERY"]))
        assert url.scheme == "postgresql", name
        assert (url.hostname, url.port) == ("postgres", 5432)
        assert url.username == postgres["POSTGRES_USER"]
        assert url.path == f"/{postgres['POSTGRES_DB']}"
        # The one password of deploy/.env, in the server's URL and the database's set-up.
        assert url.password == COMPOSE_ENV["POSTGRES_PASSWORD"]
        assert interpolate(postgres["POSTGRES_PASSWORD"]) == url.password
        assert replica["depends_on"]["postgres"]["condition"] == "service_healthy"
        mounts = dict(reversed(v.split(":")[:2]) for v in replica["volumes"])
        keys_dir = str(Path(env["ACTIVEFACE_KEYS_FILE"]).parent)
        keys_volumes.add(mounts[keys_dir])
        data_volumes.add(mounts[env["ACTIVEFACE_DATA_DIR"]])
        assert "ports" not in replica, "clients reach the replicas through nginx"
    assert len(keys_volumes) == 1, "one keys file for both replicas"
    assert len(data_volumes) == 2, "server.lock: one process per data dir"
    # The shared volume's mount point is made in the image, so a fresh volume is the service's.
    replica = next(iter(replicas.values()))
    runs = " ".join(dockerfile_of(replica).final.all("RUN"))
    assert str(Path(replica["environment"]["ACTIVEFACE_KEYS_FILE"]).parent) in runs


_SECRET_NAME = re.compile(r"PASSWORD|SECRET|TOKEN|(^|_)KEY$")


def test_no_secret_is_written_in_the_compose_file() -> None:
    """Passwords come from deploy/.env (required, no default), keys from files in
    deploy/secrets/ (compose secrets), certificates' keys from deploy/tls/dev/."""
    compose = compose_file()
    for name, service in compose["services"].items():
        for variable, value in service.get("environment", {}).items():
            if _SECRET_NAME.search(variable):
                assert re.fullmatch(r"\$\{\w+:\?[^}]*\}", str(value)), f"{name}: {variable}"
    assert "PRIVATE KEY" not in COMPOSE.read_text()
    for secret in compose["secrets"].values():
        assert secret["file"].startswith("./secrets/"), secret


def _dev_cert_names(dev_certs: Path) -> set[str]:
    return {p.name for p in dev_certs.iterdir()}


def test_compose_mounts_exist_and_volumes_are_declared(dev_certs: Path) -> None:
    compose = compose_file()
    declared = set(compose.get("volumes") or {})
    used: set[str] = set()
    for name, service in compose["services"].items():
        for volume in service.get("volumes", []):
            source, target = volume.split(":")[:2]
            if source.startswith("./tls/dev/"):
                # Made by deploy/tls/make-dev-certs.sh, never committed.
                assert source.removeprefix("./tls/dev/") in _dev_cert_names(dev_certs), source
                assert source != "./tls/dev/ca.key", f"{name}: the CA's key is mounted nowhere"
            elif source.startswith("."):
                assert (COMPOSE.parent / source).exists(), f"{name}: {source}"
            else:
                used.add(source)
            assert target.startswith("/"), target
        for secret in service.get("secrets", []):
            assert secret in compose["secrets"], f"{name}: {secret}"
    assert used == declared


def test_each_zenoh_client_has_its_own_drones_certificate() -> None:
    """The router's access control names links by certificate (router-tls.json5): the sim
    mounts drone-<id>, the edge edge-<id>, both as client-tls.json5's client.crt/.key."""
    services = compose_services()
    for name, role in (("sim", "drone"), ("edge", "edge")):
        service = services[name]
        drone = service["environment"]["ACTIVEFACE_DRONE"]
        mounts = {v.split(":")[1]: v.split(":")[0] for v in service["volumes"]}
        assert mounts["/etc/activeface/tls/client.crt"] == f"./tls/dev/{role}-{drone}.crt"
        assert mounts["/etc/activeface/tls/client.key"] == f"./tls/dev/{role}-{drone}.key"
        assert mounts["/etc/activeface/tls/ca.crt"] == "./tls/dev/ca.crt"


def test_the_edge_reaches_the_replicas_through_nginx() -> None:
    services = compose_services()
    edge = services["edge"]["environment"]
    url = urlsplit(edge["ACTIVEFACE_SERVER_URL"])
    assert url.scheme == "https" and url.hostname == "nginx"
    assert any(p.endswith(f":{url.port}") for p in services["nginx"]["ports"])
    # It trusts the development CA, and its key is a compose secret (deploy/secrets/).
    mounts = {v.split(":")[1]: v.split(":")[0] for v in services["edge"]["volumes"]}
    assert mounts[edge["SSL_CERT_FILE"]] == "./tls/dev/ca.crt"
    key_file = Path(edge["ACTIVEFACE_API_KEY_FILE"])
    assert key_file.parent == Path("/run/secrets") and key_file.name in services["edge"]["secrets"]


def test_server_data_dir_is_a_volume() -> None:
    for name, server in _replicas(compose_services()).items():
        dockerfile = dockerfile_of(server)
        data_dir = {**dockerfile.env(), **server.get("environment", {})}["ACTIVEFACE_DATA_DIR"]
        targets = {v.split(":")[1] for v in server["volumes"] if not v.startswith(".")}
        assert data_dir in targets, name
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
