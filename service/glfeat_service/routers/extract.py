"""``POST /extract`` (one image) and ``POST /extract/batch`` (several, results in order)."""

from __future__ import annotations

import time

from fastapi import APIRouter, Depends, Request, Response

from glfeat_contract import wire

from .. import openapi, pipeline
from ..deps import (
    EXTRACT_PARAMS,
    MULTIPART,
    Deadline,
    ExtractQuery,
    ReadyRuntime,
    ResponseFormat,
    descriptor_dtype,
    extract_config,
    only_query,
    read_single_image,
    read_upload,
)
from ..errors import ServiceError, bad_parameter
from ..runtime import Runtime, shed_early

router = APIRouter(tags=["extract"])

HEADERS = {"X-GLFeat-Wire-Version": str(wire.WIRE_VERSION)}


def _respond(body: bytes, fmt: str) -> Response:
    return Response(body, media_type=fmt, headers=HEADERS)


@router.post(
    "/extract",
    summary="Keypoints and descriptors of one image",
    openapi_extra=openapi.EXTRACT_BODY,
    responses=openapi.responses(
        *openapi.IMAGE_ERRORS,
        ok=openapi.binary_ok("extract result (wire format: keypoints, scores, descriptors, image_size, ...)"),
    ),
    dependencies=[Depends(shed_early), Depends(only_query(*EXTRACT_PARAMS))],
)
async def extract(
    request: Request, runtime: ReadyRuntime, options: ExtractQuery, fmt: ResponseFormat, until: Deadline
) -> Response:
    """One image as the raw body (``Content-Type: image/jpeg|png|webp|tiff|bmp``) or the multipart field ``image``.

    Keypoints are always in pixels of the original image (after its EXIF orientation), whatever ``resize`` is.
    """
    start = time.monotonic()
    config = extract_config(options, runtime)
    runtime.batcher.check(1)  # shed at once when full, before reading the body
    data, content_type = await read_single_image(request, runtime)
    with runtime.batcher.admit(1):  # a place only for a complete body
        runtime.quota.charge(request, 1)
        features, timings = await runtime.extract(data, content_type, config, until)
        timings["total_ms"] = (time.monotonic() - start) * 1e3
        body = await runtime.in_pool(
            _encode_one, features, descriptor_dtype(options), runtime.model_info, timings, fmt, deadline=until
        )
    return _respond(body, fmt)


def _encode_one(features, dtype: str | None, model_info: dict, timings: dict[str, float], fmt: str) -> bytes:
    """Worker-pool step: features -> wire result (descriptors in ``dtype``) -> encoded body."""
    return wire.encode_extract(pipeline.to_result(features, dtype, model_info, timings), fmt)


def _encode_all(outcomes: list, dtype: str | None, model_info: dict, total_ms: float, fmt: str) -> bytes:
    """Worker-pool step: per-image outcomes (features and timings, or item errors) -> encoded batch body."""
    results = [
        item if isinstance(item, wire.ItemError)
        else pipeline.to_result(item[0], dtype, model_info, {**item[1], "total_ms": total_ms})
        for item in outcomes
    ]  # fmt: skip
    return wire.encode_batch(results, fmt)


async def _read_batch(request: Request, runtime: Runtime) -> list[tuple[bytes, str | None]]:
    content_type = request.headers.get("content-type")
    base = (content_type or "").split(";", 1)[0].strip().lower()
    limit = runtime.settings.max_batch_images
    if base == MULTIPART:
        async with request.form(
            max_files=limit + 1, max_fields=limit + 1, max_part_size=runtime.settings.max_bytes
        ) as form:
            parts = list(form.multi_items())
            if len(parts) > limit:
                raise ServiceError(413, f"{len(parts)} images exceed the limit of {limit} per request")
            return [await read_upload(part, name) for name, part in parts]
    if wire.format_of(content_type) == wire.MSGPACK:
        images = wire.decode_images(await request.body())
        if len(images) > limit:
            raise ServiceError(413, f"{len(images)} images exceed the limit of {limit} per request")
        return [(data, None) for data in images]
    raise ServiceError(415, f"send the batch as {MULTIPART} or {wire.MSGPACK} (a list of image files), not {base!r}")


def _check_batch_type(content_type: str | None) -> None:
    base = (content_type or "").split(";", 1)[0].strip().lower()
    if base != MULTIPART and wire.format_of(content_type) != wire.MSGPACK:
        raise ServiceError(
            415, f"send the batch as {MULTIPART} or {wire.MSGPACK} (a list of image files), not {base!r}"
        )


@router.post(
    "/extract/batch",
    summary="Keypoints and descriptors of several images, results in order",
    openapi_extra=openapi.BATCH_BODY,
    responses=openapi.responses(
        *openapi.BATCH_ERRORS,
        ok=openapi.binary_ok(
            "batch result: {wire_version, results: [extract result or {error: {status, detail}}, ...]}"
        ),
    ),
    dependencies=[Depends(shed_early), Depends(only_query(*EXTRACT_PARAMS))],
)
async def extract_batch(
    request: Request, runtime: ReadyRuntime, options: ExtractQuery, fmt: ResponseFormat, until: Deadline
) -> Response:
    """Several images: a msgpack list of encoded image files, or multipart file parts (any field names, in order).

    The same options apply to every image; the images are batched with each other and with concurrent requests.
    The answer holds one item per image, in order: its result, or ``{"error": {"status", "detail"}}`` when that
    image failed alone (undecodable, too large, past the deadline, ...), with the status its own ``/extract``
    would have had. The request fails as a whole only for what concerns all of it (body, query, key, quota, load).
    """
    start = time.monotonic()
    config = extract_config(options, runtime)
    _check_batch_type(request.headers.get("content-type"))
    runtime.batcher.check(1)  # shed at once when full, before reading the body
    images = await _read_batch(request, runtime)  # places only for complete bodies, below
    if not images:
        raise bad_parameter("images", "the batch holds no image", "body")
    runtime.quota.charge(request, len(images))
    with runtime.batcher.admit(len(images)):
        outcomes = await runtime.extract_all(images, config, until, label="image {}", per_item=True)
        total_ms = (time.monotonic() - start) * 1e3
        for outcome in outcomes:
            if isinstance(outcome, wire.ItemError):
                runtime.metrics.observe_item_error("/extract/batch", outcome.status)
        # the results are there: encoding them gets a moment even when items already ran into the deadline
        body = await runtime.in_pool(
            _encode_all, outcomes, descriptor_dtype(options), runtime.model_info, total_ms, fmt,
            deadline=max(until, time.monotonic() + 5.0),
        )  # fmt: skip
    return _respond(body, fmt)
