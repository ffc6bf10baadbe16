"""The Zenoh configs through eclipse-zenoh's own parser, their endpoints and TLS files against
compose, and the access control of router-tls.json5 read with zenoh's key expressions (the
live check of the same config is test_zenoh_tls.py)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import zenoh
from deploy_files import DEPLOY, ZENOH_CONFIGS, compose_services

EXPECTED_MODES = {
    "router.json5": "router",
    "client.json5": "client",
    "peer-loopback.json5": "peer",
    "router-tls.json5": "router",
    "client-tls.json5": "client",
}


def _zenoh_get(config: zenoh.Config, key: str) -> Any:
    return json.loads(config.get_json(key))


@pytest.mark.parametrize("path", ZENOH_CONFIGS, ids=lambda p: p.name)
def test_zenoh_config_is_accepted_by_zenoh(path: Path) -> None:
    from activeface.zenoh_session import ZenohSettings, zenoh_config

    config = zenoh.Config.from_file(str(path))
    assert _zenoh_get(config, "mode") == EXPECTED_MODES[path.name]
    assert _zenoh_get(config, "scouting/multicast/enabled") is False
    # What `--zenoh-config FILE` gives the processes: the file's mode is kept.
    loaded = zenoh_config(ZenohSettings(zenoh_config=path))
    assert _zenoh_get(loaded, "mode") == EXPECTED_MODES[path.name]


def test_zenoh_rejects_a_misspelt_config(tmp_path: Path) -> None:
    """The check above can fail: zenoh refuses keys it does not know."""
    broken = tmp_path / "client.json5"
    broken.write_text(
        (DEPLOY / "zenoh" / "client.json5").read_text().replace("connect:", "conect:")
    )
    with pytest.raises(zenoh.ZError):
        zenoh.Config.from_file(str(broken))


def test_zenoh_configs_are_the_expected_ones() -> None:
    assert {p.name for p in ZENOH_CONFIGS} == set(EXPECTED_MODES)


def _config(name: str) -> zenoh.Config:
    return zenoh.Config.from_file(str(DEPLOY / "zenoh" / name))


def _mounts(service: dict[str, Any]) -> dict[str, str]:
    """Mount target -> source of a compose service's bind mounts."""
    return {v.split(":")[1]: v.split(":")[0] for v in service.get("volumes", [])}


def test_zenoh_endpoints_agree_with_compose() -> None:
    services = compose_services()
    # Compose runs the TLS pair; the plain pair agrees with itself for a trusted network.
    for router_file, client_file, scheme in (
        ("router-tls.json5", "client-tls.json5", "tls"),
        ("router.json5", "client.json5", "tcp"),
    ):
        (listen,) = _zenoh_get(_config(router_file), "listen/endpoints")
        assert listen.startswith(f"{scheme}/0.0.0.0:")
        router_port = listen.rsplit(":", 1)[1]
        connect = _zenoh_get(_config(client_file), "connect/endpoints")
        assert connect == [f"{scheme}/zenohd:{router_port}"]
    zenohd = services["zenohd"]
    config_target = zenohd["command"][zenohd["command"].index("--config") + 1]
    assert _mounts(zenohd)[config_target] == "./zenoh/router-tls.json5"
    assert any(p.endswith(f":{router_port}") for p in zenohd["ports"])
    for name in ("sim", "edge"):
        env = services[name]["environment"]
        assert _mounts(services[name])[env["ACTIVEFACE_ZENOH_CONFIG"]] == "./zenoh/client-tls.json5"
    peer = _config("peer-loopback.json5")
    assert all("127.0.0.1" in e for e in _zenoh_get(peer, "listen/endpoints"))


TLS_FILES = {
    "root_ca_certificate": "ca.crt",
    "listen_certificate": "{name}.crt",
    "listen_private_key": "{name}.key",
    "connect_certificate": "{name}.crt",
    "connect_private_key": "{name}.key",
}


@pytest.mark.parametrize(
    ("config_file", "services", "names"),
    [
        ("router-tls.json5", ["zenohd"], ["zenohd"]),
        ("client-tls.json5", ["sim", "edge"], ["drone-d1", "edge-d1"]),
    ],
)
def test_tls_configs_use_mutual_tls_and_the_files_compose_mounts(
    config_file: str, services: list[str], names: list[str]
) -> None:
    config = _config(config_file)
    assert _zenoh_get(config, "transport/link/protocols") == ["tls"]
    tls = _zenoh_get(config, "transport/link/tls")
    assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
    compose = compose_services()
    for service, name in zip(services, names, strict=True):
        mounts = _mounts(compose[service])
        for field, file_name in TLS_FILES.items():
            if tls.get(field) is not None:
                assert mounts[tls[field]] == f"./tls/dev/{file_name.format(name=name)}", field


def _allowed(acl: dict[str, Any]) -> dict[str, list[tuple[str, str, str]]]:
    """Certificate common name -> its allowed (flow, message, key expression) triples."""
    rules = {r["id"]: r for r in acl["rules"]}
    names = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    allowed: dict[str, list[tuple[str, str, str]]] = {}
    for policy in acl["policies"]:
        for subject in policy["subjects"]:
            for common_name in names[subject]:
                for rule in (rules[r] for r in policy["rules"]):
                    assert rule["permission"] == "allow"
                    allowed.setdefault(common_name, []).extend(
                        (flow, message, key)
                        for flow in rule["flows"]
                        for message in rule["messages"]
                        for key in rule["key_exprs"]
                    )
    return allowed


def _who_may(
    allowed: dict[str, list[tuple[str, str, str]]], flow: str, message: str, key: str
) -> set[str]:
    target = zenoh.KeyExpr(key)
    return {
        name
        for name, triples in allowed.items()
        for f, m, k in triples
        if (f, m) == (flow, message) and zenoh.KeyExpr(k).includes(target)
    }


def test_router_access_control_lets_each_drone_own_its_keys() -> None:
    """Read with zenoh's key expressions: for every drone the config names, only its edge may
    publish its cmd, only its drone side its camera, and only those two receive its keys."""
    acl = _zenoh_get(_config("router-tls.json5"), "access_control")
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    allowed = _allowed(acl)
    drones = {name.split("-", 1)[1] for name in allowed}
    assert drones == {"d1", "d2"} and set(allowed) == {
        f"{r}-{d}" for d in drones for r in ("edge", "drone")
    }
    for d in drones:
        edge, drone = f"edge-{d}", f"drone-{d}"
        key = f"activeface/{d}/"
        assert _who_may(allowed, "ingress", "put", key + "cmd") == {edge}
        assert _who_may(allowed, "ingress", "put", key + "recognition") == {edge}
        for topic in ("camera/rgb", "state", "vehicle"):
            assert _who_may(allowed, "ingress", "put", key + topic) == {drone}
        for topic in ("camera/hires", "sim/reset"):
            assert _who_may(allowed, "ingress", "declare_queryable", key + topic) == {drone}
            assert _who_may(allowed, "ingress", "reply", key + topic) == {drone}
        # The edge's hires query, and the sim image's health check (drone side).
        assert _who_may(allowed, "ingress", "query", key + "camera/hires") == {edge, drone}
        for message in ("put", "query", "reply", "declare_subscriber", "declare_queryable"):
            assert _who_may(allowed, "egress", message, key + "cmd") == {edge, drone}
        # Nobody may subscribe to, or publish on, every drone's keys at once.
        assert _who_may(allowed, "ingress", "declare_subscriber", "activeface/**") == set()
        assert _who_may(allowed, "ingress", "put", "activeface/**") == set()
