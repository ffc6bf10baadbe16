"""Grafana provisioning against compose and the dashboards; every YAML and JSON file parses."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from deploy_files import DASHBOARDS, DEPLOY, compose_services, load_yaml


def test_grafana_provisioning_matches_compose_and_dashboard() -> None:
    provisioning = DEPLOY / "grafana" / "provisioning"
    (datasource,) = load_yaml(provisioning / "datasources" / "prometheus.yaml")["datasources"]
    assert datasource["type"] == "prometheus"
    assert datasource["url"] == "http://prometheus:9090"
    assert any(p.endswith(":9090") for p in compose_services()["prometheus"]["ports"])
    (provider,) = load_yaml(provisioning / "dashboards" / "activeface.yaml")["providers"]
    grafana = compose_services()["grafana"]
    mounts = {v.split(":")[0]: v.split(":")[1] for v in grafana["volumes"]}
    assert mounts["./grafana/dashboards"] == provider["options"]["path"]
    assert mounts["./grafana/provisioning"] == "/etc/grafana/provisioning"
    for path in DASHBOARDS:
        dashboard = json.loads(path.read_text())
        uids = {
            source["uid"]
            for panel in dashboard["panels"]
            if panel.get("type") != "row"
            for source in [panel["datasource"], *(t["datasource"] for t in panel["targets"])]
        }
        assert uids == {datasource["uid"]}, path.name
        ids = [p["id"] for p in dashboard["panels"]]
        assert len(ids) == len(set(ids)), "panel ids must be unique"


@pytest.mark.parametrize(
    "path",
    sorted([*DEPLOY.rglob("*.yml"), *DEPLOY.rglob("*.yaml"), *DEPLOY.rglob("*.json")]),
    ids=lambda p: str(p.relative_to(DEPLOY)),
)
def test_every_yaml_and_json_file_parses(path: Path) -> None:
    data = json.loads(path.read_text()) if path.suffix == ".json" else load_yaml(path)
    assert isinstance(data, dict) and data
