# Prometheus for the compose deployment: scrapes the recognition service and the edge.
# Fleet: one edge target per drone (its --metrics-port), each with its own `drone` label.
global:
  scrape_interval: 15s
  evaluation_interval: 15s

rule_files:
  - alerts.yml

scrape_configs:
  - job_name: activeface-server
    metrics_path: /metrics
    static_configs:
      - targets: ["server:8000"]

  - job_name: activeface-edge
    metrics_path: /metrics
    static_configs:
      - targets: ["edge:9101"]
        labels:
          drone: d1
