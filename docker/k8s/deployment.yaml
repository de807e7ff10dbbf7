# One pod = one server process = one GPU (nvidia.com/gpu: 1, from the NVIDIA device plugin). Scale with replicas
# (kubectl scale deploy/glfeat --replicas=N); the scheduler spreads them over the GPU nodes. The API keys come from
# the Secret glfeat-api-keys (kustomization.yaml says how to create it), mounted read-only as a folder (no subPath,
# so that an updated Secret reaches the running pods).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: glfeat
  labels:
    app.kubernetes.io/name: glfeat
    app.kubernetes.io/component: server
spec:
  replicas: 2
  revisionHistoryLimit: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: glfeat
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # GPUs are a fixed pool: replace one pod at a time instead of asking for a spare GPU.
      maxSurge: 0
      maxUnavailable: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: glfeat
        app.kubernetes.io/component: server
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      # After SIGTERM the server answers /readyz with 503 for GLFEAT_SHUTDOWN_GRACE_S while it still serves (the
      # readiness probe and the endpoint updates take the pod out of the Service meanwhile; no preStop sleep), then
      # drains in-flight requests for up to GLFEAT_REQUEST_TIMEOUT_S + 5 s: 10 + 30 + 5 s, and a margin.
      terminationGracePeriodSeconds: 55
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: glfeat
      containers:
        - name: glfeat
          image: glfeat
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
          env:
            - name: GLFEAT_DEVICE
              value: cuda
            - name: GLFEAT_MAX_BATCH_SIZE
              value: "16"
            - name: GLFEAT_MAX_DELAY_MS
              value: "5"
            - name: GLFEAT_MAX_QUEUE
              value: "128"
            - name: GLFEAT_DECODE_WORKERS
              value: "4"
            - name: GLFEAT_REQUEST_TIMEOUT_S
              value: "30"
            - name: GLFEAT_SHUTDOWN_GRACE_S
              value: "10"
            - name: GLFEAT_API_KEYS_FILE
              value: /etc/glfeat/keys/api-keys
            - name: GLFEAT_LOG_FORMAT
              value: json
          resources:
            requests:
              cpu: "4"
              memory: 4Gi
            limits:
              memory: 8Gi
              nvidia.com/gpu: 1
          startupProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            failureThreshold: 36
          readinessProbe:  # sees the 503 of a stopping pod within its grace period: 2 probes 2 s apart
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
            - name: api-keys
              mountPath: /etc/glfeat/keys
              readOnly: true
      volumes:
        - name: tmp
          emptyDir:
            medium: Memory
            sizeLimit: 256Mi
        - name: api-keys
          secret:
            secretName: glfeat-api-keys
            # owner root, group fsGroup (10001): readable by the server, not by other users
            defaultMode: 0440
