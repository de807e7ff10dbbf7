"""The FastAPI application: ``create_app(settings, model=None)``.

Lifecycle (LitServe's, each step one small function):

1. **setup** (``lifespan``): load the model once per process (``GLFeat.from_pretrained(settings.weights)`` on the
   chosen device, or the injected one), start the worker pool and the inference thread. Missing default weights fail
   the start-up with a clear message unless ``GLFEAT_ALLOW_RANDOM_WEIGHTS=1``. A warm-up pass then runs through the
   whole batching path in the background; ``/readyz`` turns 200 only after it (``/healthz`` is 200 throughout).
2. per request: **admit** (503 when full) -> **read** (413 over the byte limit) -> **decode** + **prepare** in the
   worker pool (400/413/415) -> **batch** + **predict** on the inference thread -> **unbatch** (per-image futures)
   -> **encode** in the worker pool. The whole request has one deadline (504).
3. **shutdown**: uvicorn lets in-flight requests finish; the batcher then drains its queue and the pool closes.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging

from asgi_correlation_id import CorrelationIdMiddleware
from fastapi import FastAPI
from starlette.middleware.cors import CORSMiddleware

import glfeat
from glfeat_contract import wire

from . import auth, docs, errors, logs
from .bodytime import BodyTimeMiddleware
from .framing import FramingMiddleware
from .metrics import MetricsMiddleware
from .routers import extract, health, match
from .runtime import Runtime, StartupError
from .settings import Settings

log = logging.getLogger("glfeat.service")


@contextlib.asynccontextmanager
async def lifespan(app: FastAPI):
    runtime: Runtime = app.state.runtime
    try:
        await asyncio.to_thread(runtime.setup)
    except StartupError as err:
        log.error("cannot start: %s", err)
        raise
    warm = asyncio.create_task(runtime.warm_up(), name="glfeat-warm-up")
    try:
        yield
    finally:
        if not warm.done():
            warm.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await warm
        await asyncio.to_thread(runtime.shutdown)


def create_app(settings: Settings | None = None, model: glfeat.GLFeat | None = None) -> FastAPI:
    """The service as an ASGI app.

    Args:
        settings: defaults to :class:`Settings` read from the ``GLFEAT_*`` environment.
        model: serve this model instead of loading ``settings.weights`` (tests: a seeded random ``GLFeat()``).
    """
    settings = settings or Settings()
    app = FastAPI(
        title="GLFeat feature-extraction service",
        version=glfeat.__version__,
        description=(
            "Keypoints and 128-d descriptors of images, dynamically batched, and mutual-NN matching. Responses are "
            f"msgpack (wire format v{wire.WIRE_VERSION}, see service/README.md) unless `Accept: application/json`."
        ),
        lifespan=lifespan,
        docs_url=None,  # docs.install: Swagger UI and ReDoc from local assets
        redoc_url=None,
    )
    app.state.runtime = Runtime(settings, model)
    errors.install(app)
    # innermost middleware: API keys (401) before any body is read; sets the request's key id
    app.add_middleware(auth.AccessMiddleware, store=app.state.runtime.keys, settings=settings)
    if app.state.runtime.keys is not None:
        auth.add_openapi_security(app, settings)
    app.include_router(health.router)
    app.include_router(extract.router)
    app.include_router(match.router)
    docs.install(app)
    # outermost first: metrics see every answer, including the body limit's 413
    app.add_middleware(errors.BodyLimitMiddleware, max_bytes=settings.max_bytes)
    app.add_middleware(BodyTimeMiddleware, timeout_s=settings.body_timeout_s, min_rate=settings.min_body_rate)
    app.add_middleware(FramingMiddleware)  # ambiguous framing is a 400 before any Content-Length is trusted
    app.add_middleware(MetricsMiddleware, metrics=app.state.runtime.metrics)
    # outermost: CORS answers preflights before access checks, and every response (errors, preflights) has its id
    if settings.cors_origin_list:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origin_list,
            allow_methods=["GET", "POST"],
            allow_headers=["Authorization", "Content-Type", "Accept", logs.HEADER],
            expose_headers=[logs.HEADER, "Retry-After", "X-GLFeat-Wire-Version"],
            max_age=600,
        )
    app.add_middleware(
        CorrelationIdMiddleware,
        header_name=logs.HEADER,
        generator=logs.new_request_id,
        validator=logs.valid_request_id,
        transformer=None,
    )
    return app
