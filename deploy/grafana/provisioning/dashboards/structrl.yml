# Grafana dashboard provider: the JSON dashboards under deploy/grafana/dashboards
# (mounted at /var/lib/grafana/dashboards by docker-compose.yml).
apiVersion: 1
providers:
  - name: structrl
    folder: StructRL
    type: file
    disableDeletion: true
    options:
      path: /var/lib/grafana/dashboards
