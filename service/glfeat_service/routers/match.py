"""``POST /match``: two images (multipart ``image0``, ``image1``) or two feature sets; mutual nearest neighbours with
optional ratio test and similarity floor, optional RANSAC verification (``glfeat.match``)."""

from __future__ import annotations

import contextlib
import time

import numpy as np
from fastapi import APIRouter, Depends, Request, Response

from glfeat import match as gmatch
from glfeat_contract import wire
from glfeat_contract.options import ExtractOptions, MatchOptions, specs

from .. import openapi
from ..deps import (
    MATCH_PARAMS,
    MULTIPART,
    PAIR_PARAMS,
    Deadline,
    MatchQuery,
    PairQuery,
    ReadyRuntime,
    ResponseFormat,
    extract_config,
    only_query,
    read_upload,
)
from ..errors import ServiceError, bad_parameter
from ..runtime import Runtime, shed_early

router = APIRouter(tags=["match"])

RANSAC_THRESHOLD = specs(MatchOptions)["ransac_threshold"][1].default
FLOAT_DTYPES = (np.float16, np.float32, np.float64)


#: Largest |coordinate| of a keypoint sent to /match (pixels; image sides are below 2**32 on the wire too).
MAX_COORDINATE = 2.0**32
#: Descriptors sent to /match must have unit L2 norm within this tolerance, per row: ``|norm - 1| <= tol``.
NORM_TOLERANCE = {np.dtype(np.float16): 2e-2, np.dtype(np.float32): 1e-2, np.dtype(np.float64): 1e-2}


def _check_features(f: wire.ExtractResult, name: str, limit: int) -> None:
    """422 (413 for too many keypoints) unless ``f`` is a feature set the matcher can take as it is: float arrays,
    finite keypoints within :data:`MAX_COORDINATE`, and descriptor rows of unit L2 norm (:data:`NORM_TOLERANCE`;
    the server does not normalise them, so zero or scaled rows are refused)."""
    if len(f.keypoints) > limit:
        raise ServiceError(413, f"{name} has {len(f.keypoints)} keypoints; the limit is {limit}")
    if f.descriptors.dtype not in FLOAT_DTYPES:
        raise bad_parameter(name, f"{name}.descriptors must be float (<f4 or <f2), got {f.descriptors.dtype}", "body")
    if f.keypoints.dtype not in FLOAT_DTYPES:
        raise bad_parameter(name, f"{name}.keypoints must be float, got {f.keypoints.dtype}", "body")
    if not (np.isfinite(f.keypoints).all() and np.isfinite(f.descriptors).all()):
        raise bad_parameter(name, f"{name} holds NaN or infinite values", "body")
    if f.keypoints.size and float(np.abs(f.keypoints).max()) > MAX_COORDINATE:
        raise bad_parameter(name, f"{name}.keypoints has coordinates beyond +-2**32 pixels", "body")
    if len(f.descriptors):
        norms = np.linalg.norm(f.descriptors.astype(np.float64), axis=1)
        tol = NORM_TOLERANCE[f.descriptors.dtype]
        bad = np.flatnonzero(np.abs(norms - 1.0) > tol)
        if bad.size:
            raise bad_parameter(
                name,
                f"{name}.descriptors: {bad.size} of {len(norms)} rows do not have unit L2 norm (|norm - 1| > {tol}; "
                f"first: row {int(bad[0])}, norm {float(norms[bad[0]]):.4g}); send normalised descriptors",
                "body",
            )


def match_features(f0: wire.ExtractResult, f1: wire.ExtractResult, options: MatchOptions) -> wire.MatchResult:
    """Worker-pool step: mutual NN (+ ratio, + floor), then optional geometric verification."""
    geometry = options.geometry
    kp0, kp1 = f0.keypoints.astype(np.float32), f1.keypoints.astype(np.float32)
    matches, scores = gmatch.mutual_nn_match(
        f0.descriptors.astype(np.float32),
        f1.descriptors.astype(np.float32),
        ratio=options.ratio,
        min_similarity=options.min_similarity,
    )
    matrix = inliers = None
    if geometry is not None:
        result = gmatch.verify_geometry(
            kp0, kp1, matches, model=geometry, threshold=options.ransac_threshold or RANSAC_THRESHOLD
        )
        matrix, inliers = result.matrix, result.inliers
        if matrix is not None and not np.isfinite(matrix).all():  # a degenerate estimate: no model
            matrix, inliers = None, np.zeros_like(inliers)
    return wire.MatchResult(
        keypoints0=kp0,
        keypoints1=kp1,
        matches=matches,
        match_scores=scores,
        image_size0=f0.image_size,
        image_size1=f1.image_size,
        geometry=geometry,
        model_matrix=matrix,
        inliers=inliers,
    )


async def _extract_pair(
    request: Request, runtime: Runtime, options: ExtractOptions, until: float, held: contextlib.ExitStack
):
    config = extract_config(options, runtime, max_keypoints_limit=runtime.settings.max_match_features)
    runtime.batcher.check(2)  # shed at once when full, before reading the body
    async with request.form(max_files=4, max_fields=8, max_part_size=runtime.settings.max_bytes) as form:
        missing = [f for f in ("image0", "image1") if f not in form]
        if missing:
            raise bad_parameter(missing[0], f"multipart body lacks the file field(s) {missing}", "body")
        parts = [await read_upload(form[f], f) for f in ("image0", "image1")]
    held.enter_context(runtime.batcher.admit(2))  # two images' places, kept until the match is answered
    runtime.quota.charge(request, 2)
    (feat0, t0), (feat1, t1) = await runtime.extract_all(parts, config, until, label="image{}")
    sets = [
        wire.ExtractResult(f.keypoints, f.scores, f.descriptors, tuple(f.image_size), {}, {}) for f in (feat0, feat1)
    ]
    timings = {k: max(t0[k], t1[k]) for k in t0}
    return sets, timings


@router.post(
    "/match",
    summary="Match two images or two feature sets",
    openapi_extra=openapi.MATCH_BODY,
    responses=openapi.responses(
        *openapi.IMAGE_ERRORS,
        ok=openapi.binary_ok("match result (keypoints0/1, matches, match_scores, geometry, model_matrix, inliers)"),
    ),
    dependencies=[Depends(shed_early), Depends(only_query(*PAIR_PARAMS, *MATCH_PARAMS))],
)
async def match(
    request: Request,
    runtime: ReadyRuntime,
    options: PairQuery,
    match_opts: MatchQuery,
    fmt: ResponseFormat,
    until: Deadline,
) -> Response:
    """Two images as multipart fields ``image0`` and ``image1`` (extraction options apply to both), or two feature
    sets as ``{"features0": ..., "features1": ...}`` in msgpack or JSON (e.g. two earlier ``/extract`` responses).
    """
    start = time.monotonic()
    content_type = request.headers.get("content-type")
    base = (content_type or "").split(";", 1)[0].strip().lower()
    held = contextlib.ExitStack()  # the places of this request, given back on every way out
    with held:
        if base == MULTIPART:
            (f0, f1), timings = await _extract_pair(request, runtime, options, until, held)
        elif (body_fmt := wire.format_of(content_type)) is not None:
            # feature sets: no inference, their own small budget of CPU work, apart from the image queue
            if runtime.match_slots.full():
                raise runtime.match_slots.refusal()
            body = await request.body()
            held.enter_context(runtime.match_slots.take(1))
            f0, f1 = await runtime.in_pool(wire.decode_match_request, body, body_fmt, deadline=until)
            runtime.quota.charge(request, 1)
            timings = {}
        else:
            raise ServiceError(
                415,
                f"send two images as {MULTIPART} or two feature sets as {wire.MSGPACK} / {wire.JSON}, not {base!r}",
            )
        return await _match_and_respond(runtime, f0, f1, timings, match_opts, fmt, until, start)


async def _match_and_respond(runtime: Runtime, f0, f1, timings: dict, match_opts: MatchOptions, fmt: str,
                             until: float, start: float) -> Response:  # fmt: skip
    limit = runtime.settings.max_match_features
    _check_features(f0, "features0", limit)
    _check_features(f1, "features1", limit)
    if f0.descriptors.shape[1] != f1.descriptors.shape[1]:
        raise bad_parameter(
            "features1",
            f"descriptor dimensions differ: {f0.descriptors.shape[1]} and {f1.descriptors.shape[1]}",
            "body",
        )
    t = time.monotonic()
    result = await runtime.in_pool(match_features, f0, f1, match_opts, deadline=until)
    result.model = runtime.model_info
    result.timings = {
        **timings,
        "match_ms": (time.monotonic() - t) * 1e3,
        "total_ms": (time.monotonic() - start) * 1e3,
    }
    body = await runtime.in_pool(wire.encode_match, result, fmt, deadline=until)
    return Response(body, media_type=fmt, headers={"X-GLFeat-Wire-Version": str(wire.WIRE_VERSION)})
