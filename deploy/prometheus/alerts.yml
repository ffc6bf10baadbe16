# Alerts on the series the server and the edge export (docs/api.md, docs/edge.md). Without an
# Alertmanager they show on Prometheus' /alerts page; add `alerting:` to prometheus.yml to route.
groups:
  - name: activeface
    rules:
      - alert: ActivefaceTargetDown
        expr: up{job=~"activeface-.*"} == 0
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "{{ $labels.job }} at {{ $labels.instance }} is not answering scrapes"

      - alert: ActivefaceServerErrors
        # Share of 5xx answers; a few per cent over ten minutes is an outage, not noise.
        expr: |
          sum(rate(activeface_http_requests_total{status=~"5.."}[5m]))
            / sum(rate(activeface_http_requests_total[5m])) > 0.05
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "More than 5% of recognition requests fail with 5xx"

      - alert: ActivefaceEdgeMalformedFrames
        # A drone sending frames that break the Zenoh contract (docs/protocol.md).
        expr: sum by (drone) (rate(activeface_edge_frames_total{outcome="malformed"}[5m])) > 0
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "Drone {{ $labels.drone }} sends malformed frames"

      - alert: ActivefaceEdgeSlowPolicy
        # The policy runs on every frame: at 10 fps, a p99 over 50 ms eats half the budget.
        expr: |
          histogram_quantile(0.99,
            sum by (drone, le) (rate(activeface_edge_policy_seconds_bucket[5m]))) > 0.05
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "Policy p99 on drone {{ $labels.drone }} is over 50 ms"

      - alert: ActivefaceEdgeKeyRefused
        # The service refuses a drone's key (401/403): it flies without recognition until its
        # key file holds a key the service takes (docs/edge.md, "A refused key"). At the backoff's
        # ceiling the edge asks once a minute, so a 15-minute window sees each refusal.
        expr: sum by (drone, code) (increase(activeface_edge_key_refusals_total[15m])) > 0
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "The recognition service refuses the key of drone {{ $labels.drone }} ({{ $labels.code }})"
