"""What every activeface process's Prometheus exposition must hold (activeface.metrics)."""

from __future__ import annotations

import re

from prometheus_client.metrics_core import Metric
from prometheus_client.parser import text_string_to_metric_families

from activeface import __version__

#: A unit other than the base one in a metric's name (Prometheus asks for seconds and bytes).
_SCALED_UNIT = re.compile(r"_(?:ms|milliseconds|us|microseconds|ns|kb|mb|kib|mib)(?:_|$)")


def check_exposition(text: str, component: str) -> dict[str, Metric]:
    """The families of ``text`` (Prometheus text format), by name, after checking that durations
    are ``_seconds`` histograms, no name carries a scaled unit, the process, platform and GC
    collectors are there, and ``activeface_build_info`` names ``component`` at this version."""
    families = {family.name: family for family in text_string_to_metric_families(text)}
    scaled = sorted(name for name in families if _SCALED_UNIT.search(name))
    assert not scaled, f"metric names with a scaled unit: {scaled}"
    histograms = [f for f in families.values() if f.type == "histogram"]
    assert histograms, "no histogram"
    for family in histograms:
        assert family.name.endswith("_seconds"), f"{family.name} is a histogram, not *_seconds"
    for name in (
        "process_cpu_seconds",
        "process_resident_memory_bytes",
        "process_open_fds",
        "python_info",
        "python_gc_collections",
    ):
        assert name in families, f"{name} is missing"
    (build,) = families["activeface_build_info"].samples
    assert build.labels["component"] == component and build.labels["version"] == __version__
    assert build.value == 1
    return families


def histogram_sum_count(family: Metric) -> tuple[float, float]:
    """The ``_sum`` (seconds) and ``_count`` of an unlabelled histogram family."""
    values = {s.name.removeprefix(family.name): s.value for s in family.samples}
    return values["_sum"], values["_count"]
