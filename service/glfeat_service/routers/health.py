"""``GET /healthz`` (alive), ``GET /readyz`` (weights loaded and warmed up, and not stopping), ``GET /info``,
``GET /metrics``."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Response
from fastapi.responses import JSONResponse

import glfeat
from glfeat.config import PRESETS
from glfeat_contract import wire

from .. import openapi
from ..deps import RuntimeDep, only_query

router = APIRouter(tags=["health"], dependencies=[Depends(only_query())])


@router.get(
    "/healthz",
    summary="Liveness: the process answers",
    responses=openapi.get_responses(ok={"description": "alive"}),
)
async def healthz() -> dict:
    return {"status": "alive"}


@router.get(
    "/readyz",
    summary="Readiness: weights loaded and a warm-up pass done (503 before, with Retry-After, and once the process "
    "is stopping)",
    responses=openapi.readiness_responses(),
)
async def readyz(runtime: RuntimeDep):
    """503 ``{"status": "shutting down"}`` from the stop signal on, while other requests are still served."""
    if runtime.draining:
        return JSONResponse({"status": "shutting down"}, status_code=503)
    if runtime.ready:
        return {"status": "ready"}
    return JSONResponse({"status": runtime.state}, status_code=503, headers={"Retry-After": "1"})


@router.get(
    "/info",
    summary="Model, device, precision, batching settings and limits",
    responses=openapi.get_responses(401, ok={"description": "the server's model, settings and versions"}),
)
async def info(runtime: RuntimeDep) -> dict:
    s = runtime.settings
    model = runtime.model
    return {
        "service_version": glfeat.__version__,
        "wire_version": wire.WIRE_VERSION,
        "state": runtime.state,
        "model": {
            **runtime.model_info,
            "parameters": glfeat.count_parameters(model) if model is not None else None,
            "gem": model.config.gem if model is not None else None,
            "descriptor_dim": model.config.descriptor_dim if model is not None else None,
        },
        "device": str(model.device) if model is not None else None,
        "precision": runtime.precision,
        "backend": model.backend if model is not None else None,
        "batching": {
            "max_batch_size": s.max_batch_size,
            "max_delay_ms": s.max_delay_ms,
            "max_batch_pixels": s.max_batch_pixels,
            "max_queue": s.max_queue,
            "decode_workers": runtime.decode_workers,
            "inference_workers": runtime.inference_workers,
            "inference_processes": len(runtime.processes),
            "network_batch_size": runtime.network_batch_size,
            "torch_threads": runtime.torch_threads,
        },
        "limits": {
            "request_timeout_s": s.request_timeout_s,
            "max_bytes": s.max_bytes,
            "max_pixels": s.max_pixels,
            "max_side": s.max_side,
            "max_batch_images": s.max_batch_images,
            "max_keypoints_limit": s.max_keypoints_limit,
            "max_match_features": s.max_match_features,
        },
        "presets": sorted(PRESETS),
        "formats": list(wire.FORMATS),
    }


@router.get(
    "/metrics",
    summary="Prometheus metrics (text exposition format)",
    response_class=Response,  # its media type is declared in openapi.metrics_responses, not JSON
    responses=openapi.metrics_responses(),
)
async def metrics(runtime: RuntimeDep) -> Response:
    return Response(runtime.metrics.render(), media_type=runtime.metrics.content_type)
