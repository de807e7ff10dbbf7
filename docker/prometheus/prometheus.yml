# Prometheus for the GLFeat compose stack (docker-compose.yml mounts this folder at /etc/prometheus).
#
# Every replica is scraped directly, not through the load balancer, so that each one has its own series (instance =
# container address, replica = compose service name). Replicas are found by DNS: Docker's embedded DNS answers a
# compose service name with the addresses of all its containers, so `docker compose up --scale glfeat-cpu=3` is
# picked up without editing this file. A name whose profile is not running simply resolves to nothing.
# /metrics needs an API key: the scrapes send the token of the key "prometheus" as a bearer token, read from the
# compose secret glfeat_prometheus_token (docker-compose.yml says how to make it).
# Kubernetes: see docker/k8s/prometheus.yml for the pod-discovery job that replaces the dns_sd_configs below.

global:
  scrape_interval: 10s
  scrape_timeout: 5s
  evaluation_interval: 10s
  external_labels:
    stack: glfeat

rule_files:
  - rules.yml

# Uncomment to route the alerts in rules.yml to an Alertmanager (not part of this stack).
# alerting:
#   alertmanagers:
#     - static_configs:
#         - targets: ["alertmanager:9093"]

scrape_configs:
  - job_name: glfeat
    metrics_path: /metrics
    authorization:
      type: Bearer
      credentials_file: /run/secrets/glfeat_prometheus_token
    dns_sd_configs:
      - names: [glfeat, glfeat-gpu1, glfeat-cpu]
        type: A
        port: 8000
        refresh_interval: 15s
    relabel_configs:
      - source_labels: [__meta_dns_name]
        target_label: replica

  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
