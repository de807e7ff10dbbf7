"""FastAPI dependencies shared by the routers (each overridable in tests with ``app.dependency_overrides``)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Annotated, Literal

from fastapi import Depends, Header, Query, Request
from starlette.datastructures import UploadFile

from glfeat.config import PRESETS, ExtractConfig, preset
from glfeat_contract import wire
from glfeat_contract.options import parse_scales

from .app import Runtime
from .decode import check_declared_type
from .errors import ServiceError, bad_parameter

MULTIPART = "multipart/form-data"
PresetName = Literal[tuple(PRESETS)]  # type: ignore[valid-type]


def get_runtime(request: Request) -> Runtime:
    return request.app.state.runtime


def ready_runtime(runtime: Annotated[Runtime, Depends(get_runtime)]) -> Runtime:
    """The runtime, or 503 (``Retry-After``) while the model is loading or warming up, or shutting down."""
    if not runtime.ready:
        raise ServiceError(503, f"not ready: {runtime.state}", {"Retry-After": "1"})
    return runtime


def response_format(accept: Annotated[str | None, Header()] = None) -> str:
    """msgpack unless the ``Accept`` header prefers ``application/json``."""
    return wire.choose_format(accept)


def deadline(runtime: Annotated[Runtime, Depends(get_runtime)]) -> float:
    """This request's deadline on the ``time.monotonic()`` clock."""
    return time.monotonic() + runtime.settings.request_timeout_s


def only_query(*names: str):
    """A dependency that answers 422 for any query parameter not in ``names`` (a typo must not pass silently)."""
    allowed = frozenset(names)

    def check(request: Request) -> None:
        unknown = sorted(set(request.query_params) - allowed)
        if unknown:
            raise bad_parameter(unknown[0], f"unknown query parameter(s) {unknown}; valid: {sorted(allowed)}")

    return check


@dataclass(frozen=True)
class ExtractParams:
    """Extraction options of a request; unset fields keep the preset's (or the library's) default."""

    preset: str | None = None
    max_keypoints: int | None = None
    detection_threshold: float | None = None
    nms_radius: int | None = None
    remove_borders: int | None = None
    subpixel: bool | None = None
    resize: int | None = None
    scales: str | None = None

    def to_config(self, runtime: Runtime, max_keypoints_limit: int | None = None) -> ExtractConfig:
        """The :class:`ExtractConfig`, checked against the settings' limits (422 when out of range)."""
        s = runtime.settings
        limit = max_keypoints_limit or s.max_keypoints_limit
        base = preset(self.preset) if self.preset else ExtractConfig()
        changes = {
            k: v
            for k, v in (
                ("max_keypoints", self.max_keypoints),
                ("detection_threshold", self.detection_threshold),
                ("nms_radius", self.nms_radius),
                ("remove_borders", self.remove_borders),
                ("subpixel", self.subpixel),
                ("resize", self.resize),
            )
            if v is not None
        }
        if self.scales is not None:
            try:
                changes["scales"] = parse_scales(self.scales)
            except ValueError as err:
                raise bad_parameter("scales", str(err)) from None
        try:
            config = base.replace(precision=s.precision, **changes)
        except (TypeError, ValueError) as err:
            raise bad_parameter("options", str(err)) from None
        if config.max_keypoints is None or config.max_keypoints > limit:
            if self.max_keypoints is not None:
                raise bad_parameter("max_keypoints", f"max_keypoints must be at most {limit} on this server")
            config = config.replace(max_keypoints=limit)  # a default above the server's limit is clamped
        if config.resize is not None and config.resize > s.max_side:
            raise bad_parameter("resize", f"resize must be at most {s.max_side} (max_side) on this server")
        return config


EXTRACT_PARAMS = (
    "preset",
    "max_keypoints",
    "detection_threshold",
    "nms_radius",
    "remove_borders",
    "subpixel",
    "resize",
    "scales",
)


def extract_params(
    preset: Annotated[PresetName | None, Query(description="a named preset; other options override it")] = None,
    max_keypoints: Annotated[int | None, Query(ge=0, description="at most this many keypoints, best first")] = None,
    detection_threshold: Annotated[
        float | None, Query(ge=0.0, le=1.0, allow_inf_nan=False, description="minimum score in [0, 1]")
    ] = None,
    nms_radius: Annotated[int | None, Query(ge=0, le=16, description="NMS window radius in pixels")] = None,
    remove_borders: Annotated[int | None, Query(ge=0, le=512, description="drop peaks this close to a border")] = None,
    subpixel: Annotated[bool | None, Query(description="sub-pixel refinement (soft-argmax)")] = None,
    resize: Annotated[
        int | None,
        Query(ge=32, description="resize the long edge to this many pixels first; keypoints stay in original pixels"),
    ] = None,
    scales: Annotated[
        str | None,
        Query(
            max_length=200,
            description="multi-scale extraction: comma-separated image scales in (0, 4], e.g. 1,0.71,0.5 (at most 8)",
        ),
    ] = None,
) -> ExtractParams:
    return ExtractParams(
        preset, max_keypoints, detection_threshold, nms_radius, remove_borders, subpixel, resize, scales
    )


async def read_upload(part, name: str) -> tuple[bytes, str | None]:
    if not isinstance(part, UploadFile):
        raise bad_parameter(name, f"multipart field {name!r} must be a file part", "body")
    data = await part.read()
    return data, part.content_type


async def read_single_image(request: Request, runtime: Runtime, field: str = "image") -> tuple[bytes, str | None]:
    """The image of a request: the raw body, or the multipart file field ``field``.

    Raises:
        ServiceError: 415 for a body type that is neither an image, octet-stream nor multipart.
    """
    content_type = request.headers.get("content-type")
    if content_type and content_type.split(";", 1)[0].strip().lower() == MULTIPART:
        async with request.form(max_files=4, max_fields=16, max_part_size=runtime.settings.max_bytes) as form:
            if field not in form:
                raise bad_parameter(field, f"multipart body lacks the file field {field!r}", "body")
            return await read_upload(form[field], field)
    check_declared_type(content_type)
    return await request.body(), content_type


#: The request bodies /extract accepts, for the OpenAPI document.
IMAGE_TYPES = ("image/jpeg", "image/png", "image/webp", "image/tiff", "image/bmp")


def image_body_openapi(fields: tuple[str, ...] = ("image",), raw: bool = True) -> dict:
    """``openapi_extra`` for an endpoint that reads images itself (raw body and/or multipart)."""
    binary = {"type": "string", "format": "binary"}
    content: dict = {}
    if raw:
        content.update({t: {"schema": binary} for t in IMAGE_TYPES})
    content[MULTIPART] = {
        "schema": {"type": "object", "properties": {f: binary for f in fields}, "required": list(fields)}
    }
    return {"requestBody": {"required": True, "content": content}}


def binary_responses(description: str) -> dict:
    return {
        200: {
            "description": description,
            "content": {
                wire.MSGPACK: {"schema": {"type": "string", "format": "binary"}},
                wire.JSON: {"schema": {"type": "object"}},
            },
        }
    }
