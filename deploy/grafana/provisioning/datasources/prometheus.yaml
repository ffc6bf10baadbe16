# Grafana datasource: the compose file's Prometheus. The dashboard refers to it by this uid.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: activeface-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      # Prometheus scrapes every 15 s (prometheus.yml): $__rate_interval then spans 4 scrapes.
      timeInterval: 15s
