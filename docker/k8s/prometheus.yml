# Prometheus configuration for GLFeat on Kubernetes: every pod of the Deployment is discovered and scraped directly
# (replica = pod name). Mount it as prometheus.yml with docker/prometheus/rules.yml beside it (e.g. one ConfigMap
# made from both files); the Prometheus service account needs get/list/watch on pods in the glfeat namespace.
# /metrics needs an API key: the scrapes send the token of a key "prometheus" (in the glfeat-api-keys Secret, see
# kustomization.yaml) as a bearer token read from a file. Put the token in a Secret in Prometheus's namespace and
# mount it into the Prometheus pod at /etc/prometheus/secrets/glfeat-prometheus-token/ (read-only):
#   kubectl create secret generic glfeat-prometheus-token -n PROMETHEUS_NAMESPACE --from-file=token=./prometheus-token
# (the prometheus-operator mounts a Prometheus resource's `secrets: [glfeat-prometheus-token]` at that same path).
global:
  scrape_interval: 10s
  scrape_timeout: 5s
  evaluation_interval: 10s

rule_files:
  - rules.yml

scrape_configs:
  - job_name: glfeat
    authorization:
      type: Bearer
      credentials_file: /etc/prometheus/secrets/glfeat-prometheus-token/token
    kubernetes_sd_configs:
      - role: pod
        namespaces:
          names: [glfeat]
    relabel_configs:
      - source_labels: [__meta_kubernetes_pod_label_app_kubernetes_io_name]
        regex: glfeat
        action: keep
      - source_labels: [__meta_kubernetes_pod_annotation_prometheus_io_scrape]
        regex: "true"
        action: keep
      - source_labels: [__meta_kubernetes_pod_container_port_name]
        regex: http
        action: keep
      - source_labels: [__meta_kubernetes_pod_annotation_prometheus_io_path]
        regex: (.+)
        target_label: __metrics_path__
      - source_labels: [__meta_kubernetes_pod_name]
        target_label: replica
      - source_labels: [__meta_kubernetes_pod_node_name]
        target_label: node
