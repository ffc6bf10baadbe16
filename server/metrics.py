"""Prometheus metrics of the recognition service (one registry per app instance).

Durations in seconds; the buckets start at 0.1 ms because matching and decoding take well under
1 ms. The registry also carries the process collectors and ``activeface_build_info``.
"""

from __future__ import annotations

from prometheus_client import Counter, Gauge, Histogram

from activeface.metrics import LATENCY_BUCKETS_S, process_registry


class ServerMetrics:
    def __init__(self) -> None:
        self.registry = process_registry("server")
        self.requests = Counter(
            "activeface_http_requests",
            "HTTP requests by route template, method and status code.",
            ["route", "method", "status"],
            registry=self.registry,
        )
        self.request_seconds = Histogram(
            "activeface_http_request_duration_seconds",
            "HTTP request latency by route template.",
            ["route"],
            buckets=LATENCY_BUCKETS_S,
            registry=self.registry,
        )
        self.stage_seconds = Histogram(
            "activeface_pipeline_stage_duration_seconds",
            "Recognition pipeline stage latency (decode, detect, embed, match).",
            ["stage"],
            buckets=LATENCY_BUCKETS_S,
            registry=self.registry,
        )
        self.connections_refused = Counter(
            "activeface_http_connections_refused",
            "Connections answered and closed before routing (headers_too_large, "
            "header_timeout, bad_request).",
            ["reason"],
            registry=self.registry,
        )
        self.auth_refusals = Counter(
            "activeface_auth_refusals",
            "Requests refused for their key, token or cookie, by reason (missing, wrong, scope, "
            "expired) and route template.",
            ["reason", "route"],
            registry=self.registry,
        )
        self.images_waiting = Gauge(
            "activeface_images_waiting",
            "Requests waiting for the pixel budget to decode and detect.",
            registry=self.registry,
        )
        self.gallery_identities = Gauge(
            "activeface_gallery_identities", "Enrolled identities.", registry=self.registry
        )
        self.gallery_embeddings = Gauge(
            "activeface_gallery_embeddings", "Enrolled embeddings.", registry=self.registry
        )

    def observe_stages(self, timing_ms: dict[str, float]) -> None:
        for stage, ms in timing_ms.items():
            if stage != "total":
                self.stage_seconds.labels(stage=stage).observe(ms / 1000.0)
