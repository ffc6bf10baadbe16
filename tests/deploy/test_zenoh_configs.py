"""The Zenoh configs through eclipse-zenoh's own parser, and their endpoints against compose."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import zenoh
from deploy_files import DEPLOY, ZENOH_CONFIGS, compose_services

EXPECTED_MODES = {"router.json5": "router", "client.json5": "client", "peer-loopback.json5": "peer"}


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


def test_zenoh_configs_are_the_expected_three() -> None:
    assert {p.name for p in ZENOH_CONFIGS} == set(EXPECTED_MODES)


def test_zenoh_endpoints_agree_with_compose() -> None:
    services = compose_services()
    router = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "router.json5"))
    (listen,) = _zenoh_get(router, "listen/endpoints")
    router_port = listen.rsplit(":", 1)[1]
    client = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "client.json5"))
    assert _zenoh_get(client, "connect/endpoints") == [f"tcp/zenohd:{router_port}"]
    zenohd = services["zenohd"]
    (mount,) = zenohd["volumes"]
    assert mount.split(":")[0] == "./zenoh/router.json5"
    assert zenohd["command"] == ["--config", mount.split(":")[1]]
    assert any(p.endswith(f":{router_port}") for p in zenohd["ports"])
    for name in ("sim", "edge"):
        env = services[name]["environment"]
        mounts = {v.split(":")[1]: v.split(":")[0] for v in services[name]["volumes"]}
        assert mounts[env["ACTIVEFACE_ZENOH_CONFIG"]] == "./zenoh/client.json5"
    peer = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "peer-loopback.json5"))
    assert all("127.0.0.1" in e for e in _zenoh_get(peer, "listen/endpoints"))
