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
#
# API keys. Every request but /healthz and /readyz needs `Authorization: Bearer <token>`, /metrics included. Two
# files, made once before the first `up` (`glfeat keys add` prints a new token on stdout and appends its hash to the
# keys file; it comes with `pip install ./service`):
#
#   mkdir -p secrets && chmod 0700 secrets
#   glfeat keys add prometheus --file secrets/api-keys > secrets/prometheus-token    # Prometheus's own key
#   glfeat keys add alice --file secrets/api-keys                                    # a client's key: note its token
#   chmod 0644 secrets/api-keys secrets/prometheus-token
#
# secrets/api-keys holds key ids and SHA-256 hashes only; it reaches the replicas as the secret glfeat_api_keys
# (/run/secrets/glfeat_api_keys, GLFEAT_API_KEYS_FILE). secrets/prometheus-token is the token of the key
# "prometheus"; it reaches Prometheus as the secret glfeat_prometheus_token, which docker/prometheus/prometheus.yml
# sends as its bearer credentials. Compose bind-mounts secret files with their host owner and mode, and the
# containers run as other users (the replicas as 10001, Prometheus as nobody), hence the chmod; the 0700 folder keeps
# the host's other users out. Other paths: GLFEAT_API_KEYS_FILE_HOST and GLFEAT_PROMETHEUS_TOKEN_FILE_HOST.
# A key added later works at once (the replicas re-read the file when it changes). `glfeat keys revoke` replaces the
# file, which a bind mount does not follow: run `docker compose restart` after it (with the profile that is up).
# Without glfeat on the host, run the same commands in the image, e.g.
#   docker run --rm --user "$(id -u):$(id -g)" -v "$PWD/secrets:/secrets" --entrypoint glfeat glfeat:cpu \
#     keys add prometheus --file /secrets/api-keys > secrets/prometheus-token
#
# Logs are one JSON object per line (GLFEAT_LOG_FORMAT=json), for log shippers; every response carries X-Request-ID.

name: glfeat

x-glfeat-env: &glfeat-env
  GLFEAT_WEIGHTS: ${GLFEAT_WEIGHTS:-default}
  GLFEAT_PRECISION: ${GLFEAT_PRECISION:-auto}
  GLFEAT_MAX_BATCH_SIZE: ${GLFEAT_MAX_BATCH_SIZE:-16}
  GLFEAT_MAX_DELAY_MS: ${GLFEAT_MAX_DELAY_MS:-5}
  GLFEAT_MAX_QUEUE: ${GLFEAT_MAX_QUEUE:-128}
  GLFEAT_DECODE_WORKERS: ${GLFEAT_DECODE_WORKERS:-4}
  GLFEAT_REQUEST_TIMEOUT_S: ${GLFEAT_REQUEST_TIMEOUT_S:-30}
  # after SIGTERM: /readyz answers 503 for this long while requests are still served, then in-flight requests drain
  GLFEAT_SHUTDOWN_GRACE_S: ${GLFEAT_SHUTDOWN_GRACE_S:-5}
  GLFEAT_LOG_LEVEL: ${GLFEAT_LOG_LEVEL:-info}
  GLFEAT_LOG_FORMAT: ${GLFEAT_LOG_FORMAT:-json}
  GLFEAT_API_KEYS_FILE: /run/secrets/glfeat_api_keys
  # images per key and replica, e.g. 600/minute;50/second (429 above); empty: no quota
  GLFEAT_RATE_LIMIT: ${GLFEAT_RATE_LIMIT:-}
  # browser origins allowed to call the API, comma-separated; empty: no CORS headers
  GLFEAT_CORS_ORIGINS: ${GLFEAT_CORS_ORIGINS:-}

# What every replica shares: the image, hardening, graceful stop, the API keys. One process and one device per
# container.
x-glfeat: &glfeat
  init: true
  restart: unless-stopped
  # After SIGTERM: GLFEAT_SHUTDOWN_GRACE_S of /readyz 503 while serving, then in-flight requests drain for up to
  # GLFEAT_REQUEST_TIMEOUT_S + 5 s; the process exits 0. 5 + 30 + 5 s, and a margin.
  stop_grace_period: 45s
  read_only: true
  tmpfs:
    - /tmp
  cap_drop: [ALL]
  security_opt:
    - no-new-privileges:true
  expose:
    - "8000"
  secrets:
    - source: glfeat_api_keys
      target: /run/secrets/glfeat_api_keys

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
    secrets:
      - source: glfeat_prometheus_token
        target: /run/secrets/glfeat_prometheus_token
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

secrets:
  # the keys file (key ids and token hashes): one '<key-id> <sha256-hex of the token>' per line
  glfeat_api_keys:
    file: ${GLFEAT_API_KEYS_FILE_HOST:-./secrets/api-keys}
  # the token of the key "prometheus", for the scrapes of /metrics
  glfeat_prometheus_token:
    file: ${GLFEAT_PROMETHEUS_TOKEN_FILE_HOST:-./secrets/prometheus-token}

volumes:
  prometheus-data:
  grafana-data:
