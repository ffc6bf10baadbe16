# Prometheus for the compose deployment: scrapes both recognition service replicas and the edge.
# Fleet: one edge target per drone (its --metrics-port), each with its own `drone` label.
global:
  scrape_interval: 15s
  evaluation_interval: 15s

rule_files:
  - alerts.yml

scrape_configs:
  # Each replica directly (nginx does not serve /metrics), with a metrics-scope key: compose
  # mounts deploy/secrets/prometheus-metrics.key as this secret (docs/deploy.md).
  - job_name: activeface-server
    metrics_path: /metrics
    authorization:
      type: Bearer
      credentials_file: /run/secrets/prometheus_metrics_key
    static_configs:
      - targets: ["server-1:8000", "server-2:8000"]

  - job_name: activeface-edge
    metrics_path: /metrics
    static_configs:
      - targets: ["edge:9101"]
        labels:
          drone: d1
