# Grafana data source for the compose stack: the Prometheus service of docker-compose.yml. The dashboard refers to it
# by its uid, so keep uid "prometheus" (or change both).
apiVersion: 1

datasources:
  - name: Prometheus
    uid: prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      httpMethod: POST
      timeInterval: 10s
