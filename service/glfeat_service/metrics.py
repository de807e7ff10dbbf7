"""Prometheus metrics, one registry per app (so that several apps in one process, e.g. tests, do not collide).

Request, queue and compute time are exported separately, as Triton does. ``rate(glfeat_images_total[1m])`` is the
throughput in images per second.
"""

from __future__ import annotations

import logging
import time

import torch
from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    Info,
    ProcessCollector,
    generate_latest,
)

#: Paths that get their own ``endpoint`` label; anything else is counted as ``other`` (bounded cardinality).
ENDPOINTS = (
    "/extract",
    "/extract/batch",
    "/match",
    "/healthz",
    "/readyz",
    "/info",
    "/metrics",
    "/docs",
    "/openapi.json",
)

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)
BATCH_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64, 128, 256)
KEYPOINT_BUCKETS = (0, 10, 100, 250, 500, 1000, 2000, 4000, 8000, 16000, 32000)

#: One line per request: method, path, status, key id (``-``: none), duration.
access_log = logging.getLogger("glfeat.service.access")


class Metrics:
    """The service's metrics. ``render()`` gives the text exposition for ``GET /metrics``."""

    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        self.registry = r = CollectorRegistry()
        ProcessCollector(registry=r)
        self.requests = Counter(
            "glfeat_requests", "HTTP requests answered", ["endpoint", "status"], registry=r
        )  # exported as glfeat_requests_total
        self.request_duration = Histogram(
            "glfeat_request_duration_seconds", "Time from request arrival to response", ["endpoint"],
            buckets=LATENCY_BUCKETS, registry=r,
        )  # fmt: skip
        self.queue_wait = Histogram(
            "glfeat_queue_wait_seconds",
            "Time an image waited for its network call",
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.inference = Histogram(
            "glfeat_inference_duration_seconds", "Duration of one network call (a batch)", buckets=LATENCY_BUCKETS,
            registry=r,
        )  # fmt: skip
        self.batch_size = Histogram("glfeat_batch_size", "Images per network call", buckets=BATCH_BUCKETS, registry=r)
        self.queue_depth = Gauge("glfeat_queue_depth", "Images waiting for the inference thread", registry=r)
        self.in_flight = Gauge("glfeat_images_in_flight", "Images admitted and not yet answered", registry=r)
        self.matches_in_flight = Gauge(
            "glfeat_feature_matches_in_flight", "Feature-set /match requests admitted and not yet answered", registry=r
        )
        self.seconds_per_pixel = Gauge(
            "glfeat_inference_seconds_per_pixel",
            "Measured network time per network-input pixel (moving average; 0 before the first call)",
            ["device"],
            registry=r,
        )
        self.refused_late = Gauge(
            "glfeat_images_refused_late",
            "Images answered 504 without running: past or estimated past their deadline, or abandoned",
            registry=r,
        )
        self.process_restarts = Gauge(
            "glfeat_inference_process_restarts",
            "Inference processes started to replace one that died, since the server started",
            registry=r,
        )
        self.drain_rate = Gauge(
            "glfeat_drain_images_per_second", "Images answered by the network per second, recent window", registry=r
        )
        self.images = Counter("glfeat_images", "Images processed by the network", registry=r)  # glfeat_images_total
        self.keypoints = Histogram(
            "glfeat_keypoints_per_image", "Keypoints returned per image", buckets=KEYPOINT_BUCKETS, registry=r
        )
        self.model_info = Info("glfeat_model", "The model being served", registry=r)  # glfeat_model_info
        self.ready = Gauge("glfeat_ready", "1 once the model is loaded and warmed up", registry=r)
        self.device_memory = Gauge(
            "glfeat_device_memory_bytes", "Accelerator memory held by torch", ["kind"], registry=r
        )
        self.requests_by_key = Counter(
            "glfeat_requests_by_key", "HTTP requests answered, by API key id ('-': none)", ["key_id", "status"],
            registry=r,
        )  # fmt: skip
        self.item_errors = Counter(
            "glfeat_item_errors", "Images of a multi-image request that failed alone (the request answered 200), by "
            "the status each would have had", ["endpoint", "status"], registry=r,
        )  # fmt: skip
        self.quota_rejections = Counter(
            "glfeat_quota_rejections", "Requests refused by an API key's image quota", ["key_id"], registry=r
        )

    def bind(self, batcher, device: torch.device, match_slots=None) -> None:
        """Read live values from the batcher, the feature-match places (and the CUDA allocator) at scrape time."""
        self.queue_depth.set_function(lambda: batcher.queue_depth)
        self.in_flight.set_function(lambda: batcher.admitted)
        self.seconds_per_pixel.labels(str(device)).set_function(lambda: batcher.seconds_per_pixel or 0.0)
        self.refused_late.set_function(lambda: batcher.refused_late)
        self.drain_rate.set_function(lambda: batcher.drain_rate() or 0.0)
        if match_slots is not None:
            self.matches_in_flight.set_function(lambda: match_slots.held)
        if device.type == "cuda":
            self.device_memory.labels("allocated").set_function(lambda: torch.cuda.memory_allocated(device))
            self.device_memory.labels("reserved").set_function(lambda: torch.cuda.memory_reserved(device))
            self.device_memory.labels("max_allocated").set_function(lambda: torch.cuda.max_memory_allocated(device))

    def bind_processes(self, processes) -> None:
        """Count the replacements of the inference processes (:class:`glfeat_service.processes.InferenceProcess`)."""
        self.process_restarts.set_function(lambda: sum(max(0, p.started - 1) for p in processes))

    def observe_batch(self, size: int, inference_s: float, queue_waits_s: list[float]) -> None:
        """Called by the batcher on the inference thread after each network call."""
        self.batch_size.observe(size)
        self.inference.observe(inference_s)
        self.images.inc(size)
        for wait in queue_waits_s:
            self.queue_wait.observe(wait)

    def observe_request(self, path: str, status: int, seconds: float, key_id: str = "-") -> None:
        endpoint = path if path in ENDPOINTS else "other"
        self.requests.labels(endpoint, str(status)).inc()
        self.request_duration.labels(endpoint).observe(seconds)
        self.requests_by_key.labels(key_id, str(status)).inc()

    def observe_item_error(self, path: str, status: int) -> None:
        """One image of a request that failed alone (``glfeat_item_errors_total``); the request itself is counted
        by its own status."""
        self.item_errors.labels(path if path in ENDPOINTS else "other", str(status)).inc()

    def render(self) -> bytes:
        return generate_latest(self.registry)


class MetricsMiddleware:
    """Pure ASGI middleware: counts every HTTP response by endpoint, status and API key id, times it, and writes its
    access log line (the key id is the one :class:`~glfeat_service.auth.AccessMiddleware` put in the scope's state).
    """

    def __init__(self, app, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500

        async def send_wrapper(message):
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            seconds = time.perf_counter() - start
            path = scope.get("path", "")
            key_id = scope.get("state", {}).get("key_id", "-")
            self.metrics.observe_request(path, status, seconds, key_id)
            access_log.info("%s %s %d key=%s %.1fms", scope.get("method", "-"), path, status, key_id, seconds * 1e3)
