# Alerting rules for the GLFeat service (loaded by prometheus.yml; check with `promtool check rules rules.yml`).
#
# Objectives (edit the numbers to your deployment; docs/deployment.md explains them):
#   - availability: under 5% of extraction/match requests answered with a 5xx (503 load shedding and 504 deadline
#     included) over 5 minutes; client errors (4xx) are the caller's and never page.
#   - latency: p95 of /extract, /extract/batch and /match under 1 s over 10 minutes (a GPU replica answers a 640x480
#     image in tens of milliseconds; 1 s means the replica is saturated or degraded).
#   - the queue: no replica sheds load (503 while ready: `max_queue` images in flight) for 5 minutes.
#   - targets: every discovered replica answers its scrape, at least one is up and ready, and none disappeared.

groups:
  - name: glfeat
    rules:
      - alert: GLFeatHighErrorRate
        expr: |
          (
            sum by (job) (rate(glfeat_requests_total{endpoint=~"/extract|/extract/batch|/match", status=~"5.."}[5m]))
          /
            sum by (job) (rate(glfeat_requests_total{endpoint=~"/extract|/extract/batch|/match"}[5m]))
          ) > 0.05
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "GLFeat answers {{ $value | humanizePercentage }} of requests with a server error"
          description: >-
            More than 5% of /extract, /extract/batch and /match requests got a 5xx over the last 5 minutes (503: load
            shed or not ready, 504: request deadline passed, 500: a bug). See the "Errors" panel for the status codes.

      - alert: GLFeatLatencyObjectiveBreached
        expr: |
          histogram_quantile(0.95,
            sum by (job, endpoint, le) (
              rate(glfeat_request_duration_seconds_bucket{endpoint=~"/extract|/extract/batch|/match"}[10m])
            )
          ) > 1
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "GLFeat {{ $labels.endpoint }} p95 latency is {{ $value | humanizeDuration }} (objective 1s)"
          description: >-
            The 95th percentile of {{ $labels.endpoint }} has been over 1 s for 10 minutes. Compare queue wait and
            inference time on the dashboard: a long queue wait means too few replicas, a long inference time a slow or
            contended device.

      - alert: GLFeatQueueSaturated
        expr: |
          (
            sum by (job, instance) (rate(glfeat_requests_total{status="503", endpoint=~"/extract|/extract/batch|/match"}[5m]))
              > 0
          )
          and on (job, instance)
          (glfeat_ready == 1)
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "GLFeat replica {{ $labels.instance }} is shedding load (queue full)"
          description: >-
            A ready replica has answered 503 for 5 minutes: it holds max_queue images in flight. Add replicas, raise
            GLFEAT_MAX_QUEUE (more memory, longer waits) or let clients back off on Retry-After.

      - alert: GLFeatTargetDown
        expr: up{job="glfeat"} == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "GLFeat replica {{ $labels.instance }} ({{ $labels.replica }}) does not answer its scrape"
          description: "Prometheus cannot scrape /metrics of {{ $labels.instance }}: the process is down or hung."

      - alert: GLFeatNoReplicaUp
        expr: absent(up{job="glfeat"} == 1)
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "No GLFeat replica is up"
          description: "No replica of job glfeat has been scraped successfully for 2 minutes (none discovered, or all down)."

      - alert: GLFeatReplicaMissing
        expr: |
          count by (job) (up{job="glfeat"} == 1)
            < max_over_time(count by (job) (up{job="glfeat"})[1h:1m])
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "Fewer GLFeat replicas up ({{ $value }}) than in the last hour"
          description: >-
            A replica went down or left service discovery (a stopped container leaves DNS, so it never shows as
            up == 0). Resolves by itself an hour after an intended scale-down.

      - alert: GLFeatInferenceProcessRestarted
        expr: increase(glfeat_inference_process_restarts[15m]) > 0
        labels:
          severity: warning
        annotations:
          summary: "An inference process of GLFeat replica {{ $labels.instance }} died and was replaced"
          description: >-
            A CPU inference process was killed (often by the kernel's out-of-memory killer: see the container's
            memory limit) and replaced; its image was run again on the replacement. Read the replica's log.

      - alert: GLFeatNotReady
        expr: glfeat_ready == 0
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "GLFeat replica {{ $labels.instance }} answers but is not ready"
          description: "/readyz has been failing for 5 minutes: the model did not load or warm up, or it is draining."
