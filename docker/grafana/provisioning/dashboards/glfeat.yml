# Loads every dashboard JSON in /etc/grafana/dashboards (docker-compose.yml mounts docker/grafana/dashboards there).
apiVersion: 1

providers:
  - name: glfeat
    orgId: 1
    folder: GLFeat
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /etc/grafana/dashboards
      foldersFromFilesStructure: false
