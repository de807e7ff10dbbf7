"""Service settings: environment variables ``GLFEAT_<FIELD>`` (e.g. ``GLFEAT_MAX_BATCH_SIZE=16``) and the matching
``glfeat serve`` flags (``--max-batch-size 16``); flags win over the environment."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

MiB = 1024 * 1024


class Settings(BaseSettings):
    """Everything the service can be told. Each field is one environment variable and one CLI flag."""

    model_config = SettingsConfigDict(env_prefix="GLFEAT_", extra="forbid", frozen=True)

    # --- network
    host: str = Field("127.0.0.1", description="address to bind")
    port: int = Field(8000, ge=0, le=65535, description="TCP port (0: any free port)")
    log_level: Literal["critical", "error", "warning", "info", "debug"] = "info"

    # --- model
    weights: str = Field("default", description="shipped weights name or path of a checkpoint")
    allow_random_weights: bool = Field(
        False,
        description="serve a randomly initialised model when the default weights are missing from the installed "
        "library (development builds only)",
    )
    device: str | None = Field(None, description="cpu, cuda or cuda:N (default: cuda when available)")
    precision: Literal["auto", "float32", "float16", "bfloat16"] = Field(
        "auto",
        description="compute precision (auto: float16 on CUDA, bfloat16 on CPUs that compute it natively, else "
        "float32; float32 is the exact reference)",
    )
    backend: Literal["torch", "onnxruntime"] = Field(
        "torch",
        description="what computes the network's fusion levels: torch, or onnxruntime (float32, on the CPU; needs "
        "the library's onnx extra); detection and description are the same code either way",
    )
    torch_threads: int | None = Field(
        None, ge=1, description="torch intra-op CPU threads (default: torch's, divided among the inference workers)"
    )
    network_batch_size: int | None = Field(
        None,
        ge=1,
        le=256,
        description="most images per network call within a batch (default: max_batch_size on CUDA, 1 on CPU, "
        "where batched convolutions are slower per image than one image per worker)",
    )
    inference_workers: int | None = Field(
        None,
        ge=1,
        le=64,
        description="threads that run network calls at once (default: 1 on CUDA, sharing each batch; on CPU one "
        "per core, each with one torch thread, gathering and running its own batches: small convolutions scale "
        "poorly across intra-op threads)",
    )
    inference_processes: bool = Field(
        True,
        description="on CPU (torch backend, one image per network call), each inference worker decodes and extracts "
        "in a process of its own, so that it never waits for the HTTP side's Python (the interpreter lock); false: "
        "in threads of the server process",
    )
    warmup: bool = Field(True, description="run one warm-up pass before /readyz turns ready")
    retain_freed_memory: bool = Field(
        True,
        description="keep freed feature-map memory in the process (glibc malloc) instead of faulting fresh pages in "
        "for every image; see glfeat.allocator",
    )

    # --- batching
    max_batch_size: int = Field(8, ge=1, le=256, description="most images per network call")
    max_delay_ms: float = Field(5.0, ge=0.0, le=10_000.0, description="longest wait for more images after the first")
    max_batch_pixels: int = Field(16_000_000, ge=1, description="most network-input pixels (padded) in one batch")
    max_queue: int = Field(64, ge=1, description="most images admitted at once (decoding, queued or running)")
    decode_workers: int | None = Field(
        None,
        ge=1,
        le=64,
        description="threads that encode and match, and decode and prepare where the inference threads do not "
        "(default: 2 on CPU, where the inference threads decode their own images; on CUDA, where these threads "
        "decode every image the device runs, one per core less one for the event loop, 2 to 16)",
    )
    worker_nice: int = Field(
        10,
        ge=0,
        le=19,
        description="niceness added to the inference and decode threads (Linux), so that the event loop, which "
        "answers cheap requests and refusals, gets the CPU first when all cores are busy (0: unchanged)",
    )
    switch_interval_us: float = Field(
        20.0,
        ge=1.0,
        le=1_000_000.0,
        description="longest time a thread running Python keeps the interpreter lock while another thread waits for "
        "it (sys.setswitchinterval, in microseconds; Python's default is 5000): short, so that an inference thread "
        "coming back from a torch operation does not wait for the event loop's Python to finish a request",
    )
    max_match_queue: int = Field(
        8, ge=1, description="most feature-set /match requests admitted at once (CPU work, apart from the images)"
    )

    # --- limits
    request_timeout_s: float = Field(30.0, gt=0.0, description="deadline of a request from arrival (504 after)")
    shutdown_grace_s: float = Field(
        5.0,
        ge=0.0,
        le=3600.0,
        description="after SIGTERM/SIGINT, seconds of /readyz 503 while requests are still accepted and served, "
        "before the port closes and in-flight requests drain (0: close at once)",
    )
    max_bytes: int = Field(32 * MiB, ge=1, description="largest request body (413 above)")
    max_pixels: int = Field(40_000_000, ge=1, description="largest image width*height, read from the header (413)")
    max_side: int = Field(16_384, ge=1, description="largest image width or height (413)")
    max_batch_images: int = Field(32, ge=1, description="most images in one /extract/batch request (413)")
    max_keypoints_limit: int = Field(20_000, ge=1, description="largest max_keypoints a request may ask for")
    max_match_features: int = Field(10_000, ge=1, description="most keypoints per feature set sent to /match")
    body_timeout_s: float = Field(
        20.0, gt=0.0, description="the whole request body must arrive within this many seconds of the request (408)"
    )
    min_body_rate: float = Field(
        16_384.0,
        ge=0.0,
        description="slowest average body upload in bytes/s, enforced after the first 2 s (408; 0: no rate bound)",
    )

    # --- access
    api_keys_file: str | None = Field(
        None, description="file of API keys, one '<key-id> <sha256-hex of the token>' per line (reloaded on change)"
    )
    allow_unauthenticated: bool = Field(
        False, description="serve without API keys on an address other than loopback (anyone who can reach it)"
    )
    metrics_public: bool = Field(False, description="/metrics without an API key (when keys are configured)")
    docs_public: bool = Field(False, description="/docs, /redoc and /openapi.json without an API key")
    rate_limit: str | None = Field(
        None,
        description="images per API key, in the limits library's notation, e.g. '600/minute;50/second' "
        "(a sustained rate and a burst); none: no quota",
    )
    cors_origins: str = Field(
        "", description="comma-separated origins allowed to call from a browser (empty: no CORS headers at all)"
    )
    log_format: Literal["text", "json"] = Field("text", description="log lines as text, or one JSON object each")

    @model_validator(mode="after")
    def _check(self) -> Settings:
        if self.precision == "float16" and self.device is not None and not self.device.startswith("cuda"):
            raise ValueError("precision float16 needs a CUDA device; use bfloat16 or float32 on CPU")
        if self.backend == "onnxruntime" and self.precision in ("float16", "bfloat16"):
            raise ValueError("backend onnxruntime computes float32; use precision float32 or auto")
        if self.backend == "onnxruntime" and self.device is not None and self.device != "cpu":
            raise ValueError("backend onnxruntime runs on the CPU; use device cpu (or leave it unset)")
        return self

    @property
    def cors_origin_list(self) -> list[str]:
        return [o.strip() for o in self.cors_origins.split(",") if o.strip()]

    @property
    def max_delay_s(self) -> float:
        return self.max_delay_ms / 1000.0
