# Prometheus configuration for GLFeat on Kubernetes: every pod of the Deployment is discovered and scraped directly
# (replica = pod name). Mount it as prometheus.yml with docker/prometheus/rules.yml beside it (e.g. one ConfigMap
# made from both files); the Prometheus service account needs get/list/watch on pods in the glfeat namespace.
global:
  scrape_interval: 10s
  scrape_timeout: 5s
  evaluation_interval: 10s

rule_files:
  - rules.yml

scrape_configs:
  - job_name: glfeat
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
