"""FastAPI dependencies shared by the routers, as typed ``Annotated`` aliases (each overridable in tests with
``app.dependency_overrides``).

The extraction and match query parameters are derived from :mod:`glfeat_contract.options` (names, types, bounds and
their OpenAPI descriptions are defined there once) and parsed back into its ``ExtractOptions`` / ``MatchOptions``.
"""

from __future__ import annotations

import inspect
import time
from typing import Annotated, Any, Literal

from fastapi import Depends, Header, Query, Request
from starlette.datastructures import UploadFile

from glfeat.config import ExtractConfig
from glfeat_contract import wire
from glfeat_contract.options import PRESETS, ExtractOptions, MatchOptions, OptionError, Spec, specs

from .decode import check_declared_type
from .errors import ServiceError, bad_parameter
from .runtime import Runtime

MULTIPART = "multipart/form-data"


async def get_runtime(request: Request) -> Runtime:
    return request.app.state.runtime


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]


async def ready_runtime(runtime: RuntimeDep) -> Runtime:
    """The runtime, or 503 (``Retry-After``) while the model is loading or warming up, or shutting down."""
    if not runtime.ready:
        raise ServiceError(503, f"not ready: {runtime.state}", {"Retry-After": "1"})
    return runtime


ReadyRuntime = Annotated[Runtime, Depends(ready_runtime)]


async def response_format(accept: Annotated[str | None, Header()] = None) -> str:
    """msgpack unless the ``Accept`` header prefers ``application/json``."""
    return wire.choose_format(accept)


ResponseFormat = Annotated[str, Depends(response_format)]


async def deadline(runtime: RuntimeDep) -> float:
    """This request's deadline on the ``time.monotonic()`` clock."""
    return time.monotonic() + runtime.settings.request_timeout_s


Deadline = Annotated[float, Depends(deadline)]


def only_query(*names: str):
    """A dependency that answers 422 for any query parameter not in ``names`` (a typo must not pass silently)."""
    allowed = frozenset(names)

    async def check(request: Request) -> None:
        unknown = sorted(set(request.query_params) - allowed)
        if unknown:
            raise bad_parameter(unknown[0], f"unknown query parameter(s) {unknown}; valid: {sorted(allowed)}")

    return check


# ----------------------------------------------------------------------------------- options as query parameters
def _query_annotation(name: str, kind: type, spec: Spec) -> Any:
    """The query parameter of one option: its type, bounds and description for validation and OpenAPI."""
    if name == "preset":
        return Annotated[Literal[tuple(PRESETS)] | None, Query(description=spec.doc)]  # type: ignore[valid-type]
    if kind is tuple:  # scales travel as "1,0.71,0.5"
        return Annotated[str | None, Query(max_length=200, description=spec.doc)]
    if spec.choices is not None:
        return Annotated[Literal[spec.choices] | None, Query(description=spec.doc)]  # type: ignore[valid-type]
    if kind in (int, float):
        bounds = {"gt" if spec.low_open else "ge": spec.low, "le": spec.high}
        bounds = {k: v for k, v in bounds.items() if v is not None}
        if kind is float:
            bounds["allow_inf_nan"] = False
        return Annotated[kind | None, Query(description=spec.doc, **bounds)]
    return Annotated[kind | None, Query(description=spec.doc)]


def _options_dependency(cls, exclude: tuple[str, ...] = ()):
    """A dependency whose query parameters are the ``query`` options of ``cls`` (but ``exclude``), returning a
    ``cls`` instance."""
    fields = {name: (kind, spec) for name, (kind, spec) in specs(cls).items() if spec.query and name not in exclude}

    async def parse(**values: Any):
        try:
            return cls(**{k: v for k, v in values.items() if v is not None})
        except OptionError as err:
            raise bad_parameter(err.name, str(err)) from None

    parse.__signature__ = inspect.Signature(
        [
            inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=None,
                              annotation=_query_annotation(name, kind, spec))
            for name, (kind, spec) in fields.items()
        ],
        return_annotation=cls,
    )  # fmt: skip
    parse.__name__ = f"{cls.__name__.lower()}_query"
    return parse, tuple(fields)


extract_options, EXTRACT_PARAMS = _options_dependency(ExtractOptions)
#: /match with images: the extraction options but the descriptors' wire dtype (the server matches in float32)
pair_options, PAIR_PARAMS = _options_dependency(ExtractOptions, exclude=("descriptor_dtype",))
match_options, MATCH_PARAMS = _options_dependency(MatchOptions)
ExtractQuery = Annotated[ExtractOptions, Depends(extract_options)]
PairQuery = Annotated[ExtractOptions, Depends(pair_options)]
MatchQuery = Annotated[MatchOptions, Depends(match_options)]


def extract_config(options: ExtractOptions, runtime: Runtime, max_keypoints_limit: int | None = None) -> ExtractConfig:
    """The library config of a request's options with the server's precision, checked against the settings' limits
    (422 when out of range). ``max_keypoints=0`` (all peaks) and a preset above the limit get the limit."""
    s = runtime.settings
    limit = max_keypoints_limit or s.max_keypoints_limit
    try:
        config = ExtractConfig.from_options(options, precision=runtime.precision)
    except (TypeError, ValueError) as err:
        raise bad_parameter(getattr(err, "name", "options"), str(err)) from None
    if config.max_keypoints == 0 or config.max_keypoints > limit:
        if options.max_keypoints is not None and options.max_keypoints > limit:
            raise bad_parameter("max_keypoints", f"max_keypoints must be at most {limit} on this server")
        config = config.replace(max_keypoints=limit)
    if config.resize is not None and config.resize > s.max_side:
        raise bad_parameter("resize", f"resize must be at most {s.max_side} (max_side) on this server")
    return config


def descriptor_dtype(options: ExtractOptions) -> str:
    """The descriptors' dtype on the wire: the option, else its default."""
    return options.descriptor_dtype or specs(ExtractOptions)["descriptor_dtype"][1].default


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
