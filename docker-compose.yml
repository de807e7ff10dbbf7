# GLFeat service with Prometheus and Grafana. Pick the replicas with a profile (docs/deployment.md has the details):
#
#   docker compose --profile gpu up -d --build         one GPU replica on GPU 0            -> http://localhost:8000
#   docker compose --profile multi-gpu up -d --build   GPUs 0 and 1 behind nginx            -> http://localhost:8080
#   docker compose --profile cpu up -d --build         one CPU replica                      -> http://localhost:8001
#   docker compose up -d                                monitoring only
#
# Prometheus: http://localhost:9090 (alerts: /alerts); Grafana: http://localhost:3000 (dashboard "GLFeat service").
# The replicas serve the trained weights inside the image (glfeat/weights/glfeat.pth); to serve another checkpoint,
# mount it into the containers and set GLFEAT_WEIGHTS to its path there.

name: glfeat

x-glfeat-env: &glfeat-env
  GLFEAT_WEIGHTS: ${GLFEAT_WEIGHTS:-default}
  GLFEAT_PRECISION: ${GLFEAT_PRECISION:-float32}
  GLFEAT_MAX_BATCH_SIZE: ${GLFEAT_MAX_BATCH_SIZE:-16}
  GLFEAT_MAX_DELAY_MS: ${GLFEAT_MAX_DELAY_MS:-5}
  GLFEAT_MAX_QUEUE: ${GLFEAT_MAX_QUEUE:-128}
  GLFEAT_DECODE_WORKERS: ${GLFEAT_DECODE_WORKERS:-4}
  GLFEAT_REQUEST_TIMEOUT_S: ${GLFEAT_REQUEST_TIMEOUT_S:-30}
  GLFEAT_LOG_LEVEL: ${GLFEAT_LOG_LEVEL:-info}

# What every replica shares: the image, hardening, graceful stop. One process and one device per container.
x-glfeat: &glfeat
  init: true
  restart: unless-stopped
  # uvicorn drains in-flight requests for up to GLFEAT_REQUEST_TIMEOUT_S + 5 s after SIGTERM.
  stop_grace_period: 45s
  read_only: true
  tmpfs:
    - /tmp
  cap_drop: [ALL]
  security_opt:
    - no-new-privileges:true
  expose:
    - "8000"

x-glfeat-gpu-build: &glfeat-gpu-build
  context: .
  dockerfile: docker/Dockerfile

services:
  # ------------------------------------------------------------------------------------------------ replicas
  glfeat:
    <<: *glfeat
    profiles: [gpu, multi-gpu]
    image: glfeat:gpu
    build: *glfeat-gpu-build
    environment:
      <<: *glfeat-env
      GLFEAT_DEVICE: cuda
    ports:
      - "${GLFEAT_HOST_PORT:-8000}:8000"
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              device_ids: ["${GLFEAT_GPU0:-0}"]
              capabilities: [gpu]

  glfeat-gpu1:
    <<: *glfeat
    profiles: [multi-gpu]
    image: glfeat:gpu
    build: *glfeat-gpu-build
    environment:
      <<: *glfeat-env
      GLFEAT_DEVICE: cuda
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              device_ids: ["${GLFEAT_GPU1:-1}"]
              capabilities: [gpu]

  glfeat-cpu:
    <<: *glfeat
    profiles: [cpu]
    image: glfeat:cpu
    build:
      context: .
      dockerfile: docker/Dockerfile
      args:
        BASE_IMAGE: ubuntu:24.04
        TORCH_INDEX_URL: https://download.pytorch.org/whl/cpu
        GLFEAT_DEVICE: cpu
    environment:
      <<: *glfeat-env
      GLFEAT_DEVICE: cpu
      GLFEAT_TORCH_THREADS: ${GLFEAT_CPU_THREADS:-4}
      GLFEAT_MAX_BATCH_SIZE: ${GLFEAT_CPU_MAX_BATCH_SIZE:-4}
    ports:
      - "${GLFEAT_CPU_HOST_PORT:-8001}:8000"
    deploy:
      resources:
        limits:
          cpus: "${GLFEAT_CPU_THREADS:-4}"
          memory: 3g

  # ---------------------------------------------------------------------------------------- load balancer
  lb:
    profiles: [multi-gpu]
    image: nginx:1.27-alpine
    restart: unless-stopped
    volumes:
      - ./docker/nginx/nginx.conf:/etc/nginx/nginx.conf:ro
    ports:
      - "${GLFEAT_LB_HOST_PORT:-8080}:8080"
    depends_on:
      glfeat:
        condition: service_healthy
      glfeat-gpu1:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8080/nginx-health"]
      interval: 15s
      timeout: 3s
      retries: 3

  # ------------------------------------------------------------------------------------------- monitoring
  prometheus:
    image: prom/prometheus:v2.53.4
    restart: unless-stopped
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
      - --web.enable-lifecycle
    volumes:
      - ./docker/prometheus:/etc/prometheus:ro
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:${PROMETHEUS_HOST_PORT:-9090}:9090"
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9090/-/ready"]
      interval: 15s
      timeout: 3s
      retries: 3

  grafana:
    image: grafana/grafana:11.3.0
    restart: unless-stopped
    environment:
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-admin}
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/grafana/dashboards/glfeat.json
    volumes:
      - ./docker/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./docker/grafana/dashboards:/etc/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "127.0.0.1:${GRAFANA_HOST_PORT:-3000}:3000"
    depends_on:
      prometheus:
        condition: service_healthy

volumes:
  prometheus-data:
  grafana-data:
