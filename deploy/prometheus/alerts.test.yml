# Unit tests of alerts.yml: promtool test rules deploy/prometheus/alerts.test.yml
rule_files:
  - alerts.yml

evaluation_interval: 1m

tests:
  - name: a down target alerts after 2 minutes, a healthy one never
    interval: 1m
    input_series:
      - series: 'up{job="activeface-server", instance="server:8000"}'
        values: "1 0 0 0 0"
      - series: 'up{job="activeface-edge", instance="edge:9101", drone="d1"}'
        values: "1 1 1 1 1"
    alert_rule_test:
      - eval_time: 1m
        alertname: ActivefaceTargetDown
        exp_alerts: []
      - eval_time: 4m
        alertname: ActivefaceTargetDown
        exp_alerts:
          - exp_labels:
              severity: critical
              job: activeface-server
              instance: server:8000
            exp_annotations:
              summary: "activeface-server at server:8000 is not answering scrapes"

  - name: 10% of requests failing alerts, 1% does not
    interval: 1m
    input_series:
      # 100 requests a minute, 10 of them answered 503.
      - series: 'activeface_http_requests_total{route="/v1/identify", method="POST", status="200", job="activeface-server"}'
        values: "0+90x30"
      - series: 'activeface_http_requests_total{route="/v1/identify", method="POST", status="503", job="activeface-server"}'
        values: "0+10x30"
    alert_rule_test:
      - eval_time: 20m
        alertname: ActivefaceServerErrors
        exp_alerts:
          - exp_labels:
              severity: warning
            exp_annotations:
              summary: "More than 5% of recognition requests fail with 5xx"

  - name: a low error share stays quiet
    interval: 1m
    input_series:
      - series: 'activeface_http_requests_total{route="/v1/identify", method="POST", status="200", job="activeface-server"}'
        values: "0+99x30"
      - series: 'activeface_http_requests_total{route="/v1/identify", method="POST", status="500", job="activeface-server"}'
        values: "0+1x30"
    alert_rule_test:
      - eval_time: 20m
        alertname: ActivefaceServerErrors
        exp_alerts: []

  - name: malformed frames from one drone alert with its label
    interval: 1m
    input_series:
      - series: 'activeface_edge_frames_total{outcome="malformed", drone="d1", job="activeface-edge"}'
        values: "0+3x20"
      - series: 'activeface_edge_frames_total{outcome="received", drone="d2", job="activeface-edge"}'
        values: "0+600x20"
    alert_rule_test:
      - eval_time: 15m
        alertname: ActivefaceEdgeMalformedFrames
        exp_alerts:
          - exp_labels:
              severity: warning
              drone: d1
            exp_annotations:
              summary: "Drone d1 sends malformed frames"

  - name: a slow policy alerts for that drone only
    interval: 1m
    input_series:
      # d1: every decision between 50 and 100 ms; d2: every decision under 5 ms.
      - series: 'activeface_edge_policy_seconds_bucket{le="0.005", drone="d1", job="activeface-edge"}'
        values: "0+0x30"
      - series: 'activeface_edge_policy_seconds_bucket{le="0.05", drone="d1", job="activeface-edge"}'
        values: "0+0x30"
      - series: 'activeface_edge_policy_seconds_bucket{le="0.1", drone="d1", job="activeface-edge"}'
        values: "0+600x30"
      - series: 'activeface_edge_policy_seconds_bucket{le="+Inf", drone="d1", job="activeface-edge"}'
        values: "0+600x30"
      - series: 'activeface_edge_policy_seconds_bucket{le="0.005", drone="d2", job="activeface-edge"}'
        values: "0+600x30"
      - series: 'activeface_edge_policy_seconds_bucket{le="0.05", drone="d2", job="activeface-edge"}'
        values: "0+600x30"
      - series: 'activeface_edge_policy_seconds_bucket{le="0.1", drone="d2", job="activeface-edge"}'
        values: "0+600x30"
      - series: 'activeface_edge_policy_seconds_bucket{le="+Inf", drone="d2", job="activeface-edge"}'
        values: "0+600x30"
    alert_rule_test:
      - eval_time: 20m
        alertname: ActivefaceEdgeSlowPolicy
        exp_alerts:
          - exp_labels:
              severity: warning
              drone: d1
            exp_annotations:
              summary: "Policy p99 on drone d1 is over 50 ms"

  - name: a refused key alerts for that drone, an accepted one never
    interval: 1m
    input_series:
      # d1: one refused trial a minute (the backoff's ceiling); d2 never refused.
      - series: 'activeface_edge_key_refusals_total{code="wrong_api_key", drone="d1", job="activeface-edge"}'
        values: "0+1x30"
      - series: 'activeface_edge_key_refusals_total{code="wrong_api_key", drone="d2", job="activeface-edge"}'
        values: "0+0x30"
    alert_rule_test:
      - eval_time: 20m
        alertname: ActivefaceEdgeKeyRefused
        exp_alerts:
          - exp_labels:
              severity: warning
              drone: d1
              code: wrong_api_key
            exp_annotations:
              summary: "The recognition service refuses the key of drone d1 (wrong_api_key)"
