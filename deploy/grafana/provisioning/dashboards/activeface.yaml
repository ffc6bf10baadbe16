# Grafana dashboard provider: loads every JSON under the mounted dashboards folder.
apiVersion: 1
providers:
  - name: activeface
    folder: activeface
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 60
    options:
      path: /etc/grafana/dashboards
