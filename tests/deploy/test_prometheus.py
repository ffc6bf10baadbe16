"""Prometheus: promtool on the config and the alert rules, targets against compose, and every
query of the dashboards and alerts against the series the real metric registries export."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path
from typing import Any

import pytest
import yaml
from deploy_files import (
    ALERT_TESTS,
    ALERTS,
    DASHBOARDS,
    PROMETHEUS,
    PROMETHEUS_TARGET_LABELS,
    compose_file,
    compose_services,
    find_tool,
    load_yaml,
    run_tool,
)

pytestmark = pytest.mark.integration

# Where compose mounts the scrape key of the replicas (its secret prometheus_metrics_key).
SERVER_KEY_FILE = "/run/secrets/prometheus_metrics_key"


def _promtool() -> str:
    promtool = find_tool("promtool")
    if promtool is None:
        pytest.skip("promtool missing: apt-get install -y --no-install-recommends prometheus")
    return promtool


def test_prometheus_config_passes_promtool(tmp_path: Path) -> None:
    """On a copy beside its rule file whose key file is a temporary one: promtool checks that
    the files it names exist, and the key is compose's secret, made when deploying."""
    text = PROMETHEUS.read_text()
    key = tmp_path / "metrics.key"
    key.write_text("a-metrics-key\n")
    assert SERVER_KEY_FILE in text
    config = tmp_path / PROMETHEUS.name
    config.write_text(text.replace(SERVER_KEY_FILE, str(key)))
    shutil.copy(ALERTS, tmp_path / ALERTS.name)
    result = run_tool([_promtool(), "check", "config", str(config)])
    assert result.returncode == 0, result.stdout + result.stderr
    # It really checks: a missing key file is an error.
    key.unlink()
    result = run_tool([_promtool(), "check", "config", str(config)])
    assert result.returncode != 0 and "metrics.key" in result.stdout + result.stderr


def test_alert_rules_pass_their_unit_tests() -> None:
    result = run_tool([_promtool(), "test", "rules", str(ALERT_TESTS)])
    assert result.returncode == 0, result.stdout + result.stderr


def test_prometheus_targets_are_the_compose_services() -> None:
    """Both replicas (every service of the server image) and the edge."""
    services = compose_services()
    jobs = {j["job_name"]: j for j in load_yaml(PROMETHEUS)["scrape_configs"]}
    replicas = [
        f"{name}:{s['environment']['ACTIVEFACE_PORT']}"
        for name, s in services.items()
        if s.get("build", {}).get("dockerfile", "").endswith("server.Dockerfile")
    ]
    assert len(replicas) == 2
    expected = {
        "activeface-server": replicas,
        "activeface-edge": [f"edge:{services['edge']['environment']['ACTIVEFACE_METRICS_PORT']}"],
    }
    assert set(jobs) == set(expected)
    for job_name, targets in expected.items():
        assert [t for c in jobs[job_name]["static_configs"] for t in c["targets"]] == targets
        assert jobs[job_name].get("metrics_path", "/metrics") == "/metrics"
    # The replicas' /metrics needs a metrics-scope key: compose's secret, as a Bearer token.
    authorization = jobs["activeface-server"]["authorization"]
    assert authorization == {"type": "Bearer", "credentials_file": SERVER_KEY_FILE}
    secret = Path(SERVER_KEY_FILE).name
    assert secret in services["prometheus"]["secrets"]
    assert secret in compose_file()["secrets"]
    prometheus = services["prometheus"]
    mounted = {v.split(":")[0]: v.split(":")[1] for v in prometheus["volumes"]}
    assert mounted["./prometheus/prometheus.yml"] in " ".join(prometheus["command"])
    rule_dir = Path(mounted["./prometheus/prometheus.yml"]).parent
    for rule_file in load_yaml(PROMETHEUS)["rule_files"]:
        assert mounted[f"./prometheus/{rule_file}"] == str(rule_dir / rule_file)


def _exported_series() -> dict[str, set[str]]:
    """Sample name -> label names, from the real registries once every labelled metric has a
    child (an unlabelled /metrics scrape shows labelled series only after first use)."""
    from prometheus_client import generate_latest
    from prometheus_client.metrics import MetricWrapperBase
    from prometheus_client.parser import text_string_to_metric_families

    from activeface.client.edge import _Metrics
    from activeface.server.metrics import ServerMetrics

    series: dict[str, set[str]] = {}
    for owner in (ServerMetrics(), _Metrics()):
        for metric in vars(owner).values():
            if isinstance(metric, MetricWrapperBase) and metric._labelnames:
                metric.labels(*["x"] * len(metric._labelnames))
        for family in text_string_to_metric_families(generate_latest(owner.registry).decode()):
            for sample in family.samples:
                series.setdefault(sample.name, set()).update(sample.labels)
    return series


_GROUPING = re.compile(r"\b(?:by|without|on|ignoring|group_left|group_right)\s*\(([^)]*)\)")
_SELECTOR = re.compile(r"(?<![\w.$])([a-zA-Z_:][a-zA-Z0-9_:]*)\s*(\{[^}]*\})?\s*(\()?")
_KEYWORDS = {"and", "or", "unless", "bool", "offset", "inf", "nan"}


def _promql_parts(expr: str) -> tuple[list[tuple[str, set[str]]], set[str]]:
    """(metric selectors with their matcher labels, grouping labels) of a PromQL expression."""
    text = re.sub(r'"(?:[^"\\]|\\.)*"', '""', expr)
    text = re.sub(r"\[[^\]]*\]", "", text)
    grouping = {g.strip() for groups in _GROUPING.findall(text) for g in groups.split(",")}
    text = _GROUPING.sub(" ", text)
    selectors: list[tuple[str, set[str]]] = []
    for match in _SELECTOR.finditer(text):
        name, matchers, call = match[1], match[2], match[3]
        if call or name in _KEYWORDS:
            continue  # a function or an aggregation, not a metric
        labels = set(re.findall(r"([a-zA-Z_]\w*)\s*(?:=~|!~|!=|=)", matchers or ""))
        selectors.append((name, labels))
    return selectors, grouping - {""}


def test_promql_parts_finds_metrics_and_labels() -> None:
    selectors, grouping = _promql_parts(
        'histogram_quantile(0.99, sum by (le, route) (rate(a_bucket{status=~"5.."}[5m])))'
        " / on (job) up"
    )
    assert selectors == [("a_bucket", {"status"}), ("up", set())]
    assert grouping == {"le", "route", "job"}


def _dashboard_exprs(dashboard: dict[str, Any]) -> list[str]:
    exprs: list[str] = []

    def walk(panels: list[dict[str, Any]]) -> None:
        for panel in panels:
            walk(panel.get("panels", []))
            if panel.get("type") != "row":
                assert panel.get("targets"), f"panel {panel.get('title')!r} shows nothing"
            exprs.extend(t["expr"] for t in panel.get("targets", []))

    walk(dashboard["panels"])
    return exprs


def _target_labels() -> set[str]:
    labels = set(PROMETHEUS_TARGET_LABELS)
    for job in load_yaml(PROMETHEUS)["scrape_configs"]:
        for config in job["static_configs"]:
            labels |= set(config.get("labels", {}))
    return labels


def _check_expr(expr: str, series: dict[str, set[str]], allowed: set[str]) -> set[str]:
    """The metric names of ``expr``, after checking them and its labels against ``series``."""
    selectors, grouping = _promql_parts(expr)
    assert selectors, f"no metric in {expr!r}"
    seen: set[str] = set()
    for name, labels in selectors:
        if name in allowed:
            continue
        assert name in series, f"{name} is not exported (in {expr!r})"
        assert labels <= series[name] | _target_labels(), f"{name}{labels} in {expr!r}"
        seen |= series[name]
    assert grouping <= seen | _target_labels(), f"grouping {grouping - seen} in {expr!r}"
    return {name for name, _ in selectors}


@pytest.mark.parametrize("path", DASHBOARDS, ids=lambda p: p.name)
def test_dashboard_uses_only_exported_metrics(path: Path) -> None:
    series = _exported_series()
    exprs = _dashboard_exprs(json.loads(path.read_text()))
    assert exprs
    used: set[str] = set()
    for expr in exprs:
        used |= _check_expr(expr, series, allowed=set())
    # Both processes are on it, and the process collectors' series and versions of each.
    assert any(n.startswith("activeface_http_") for n in used)
    assert any(n.startswith("activeface_edge_") for n in used)
    assert {"process_cpu_seconds_total", "activeface_build_info"} <= used


@pytest.mark.parametrize("component", ["server", "edge"])
def test_the_registries_export_seconds_process_series_and_build_info(component: str) -> None:
    from prometheus_checks import check_exposition
    from prometheus_client import generate_latest

    from activeface.client.edge import _Metrics
    from activeface.server.metrics import ServerMetrics

    owner = ServerMetrics() if component == "server" else _Metrics()
    check_exposition(generate_latest(owner.registry).decode(), component)


def test_the_metric_check_refuses_an_unknown_series() -> None:
    series = _exported_series()
    with pytest.raises(AssertionError, match="not exported"):
        _check_expr("rate(activeface_edge_frame_total[5m])", series, allowed=set())
    with pytest.raises(AssertionError, match="grouping"):
        _check_expr("sum by (stage) (rate(activeface_edge_frames_total[5m]))", series, set())
    with pytest.raises(AssertionError, match="not exported"):
        _check_expr("up == 0", series, allowed=set())


def test_alert_rules_use_only_exported_metrics() -> None:
    series = _exported_series()
    rules = [r for g in load_yaml(ALERTS)["groups"] for r in g["rules"]]
    assert rules
    for rule in rules:
        # `up` is Prometheus' own series for each target.
        _check_expr(rule["expr"], series, allowed={"up"})


@pytest.mark.parametrize("path", DASHBOARDS, ids=lambda p: p.name)
def test_dashboard_queries_parse_as_promql(path: Path, tmp_path: Path) -> None:
    exprs = _dashboard_exprs(json.loads(path.read_text()))
    rules = []
    for i, expr in enumerate(exprs):
        concrete = expr.replace("$__rate_interval", "1m")
        assert "$" not in concrete, f"unresolved Grafana variable in {expr!r}"
        rules.append({"record": f"dashboard:query_{i}", "expr": concrete})
    rule_file = tmp_path / "dashboard.rules.yml"
    rule_file.write_text(yaml.safe_dump({"groups": [{"name": "dashboard", "rules": rules}]}))
    result = run_tool([_promtool(), "check", "rules", str(rule_file)])
    assert result.returncode == 0, result.stdout + result.stderr
