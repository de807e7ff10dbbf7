"""The GLFeat service wire format, version 1: one module imported by the server and the client, so they cannot drift.

Depends only on numpy and msgpack (no torch), so any client can vendor it.

Bodies are ``application/msgpack`` by default and ``application/json`` when asked for with ``Accept``. Both carry the
same structure; only arrays differ:

* msgpack: ``{"dtype": "<f4", "shape": [N, 2], "data": <bin: raw little-endian bytes, C order>}``
* JSON: ``{"dtype": "<f4", "shape": [N, 2], "data": [[x, y], ...]}`` (nested lists)

``dtype`` is a numpy array-protocol type string, one of :data:`DTYPES`. An extract response is a map with the keys
``wire_version``, ``keypoints`` (N, 2) ``<f4`` x/y in pixels of the original image (pixel centres at integers),
``scores`` (N,) ``<f4``, ``descriptors`` (N, D) ``<f4`` or ``<f2`` unit L2 norm, ``image_size`` ``[width, height]``,
``model`` ``{"name", "weights", "version"}`` and ``timings`` ``{"decode_ms", "queue_ms", "inference_ms",
"total_ms"}``.

A batch response is ``{"wire_version", "results": [item, ...]}``, one item per image in request order: the image's
extract response, or ``{"error": {"status", "detail"}}`` when that image failed alone, ``status`` being the HTTP status
it would have had in its own ``/extract`` request (400 undecodable, 413 too large, 415 unsupported format, 504 past the
request's deadline, ...). :func:`decode_batch` gives an :class:`ExtractResult` or an :class:`ItemError` per image.

A match response has ``keypoints0``, ``keypoints1``, ``image_size0``, ``image_size1``, ``matches`` (M, 2) ``<i8``
index pairs into keypoints0/keypoints1, ``match_scores`` (M,) ``<f4`` cosine similarities, ``geometry``
(``"homography"``, ``"fundamental"`` or nil), ``model_matrix`` (3, 3) ``<f8`` or nil, ``inliers`` (M,) ``|b1`` or nil,
``model`` and ``timings``. The service README (``service/README.md``) documents the requests.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

#: Bumped on any incompatible change of the structures below.
WIRE_VERSION = 1
MSGPACK = "application/msgpack"
JSON = "application/json"
FORMATS = (MSGPACK, JSON)

#: The dtypes an array may have on the wire (numpy array-protocol strings, little-endian).
DTYPES: dict[str, np.dtype] = {
    "<f4": np.dtype("<f4"),
    "<f2": np.dtype("<f2"),
    "<f8": np.dtype("<f8"),
    "<i8": np.dtype("<i8"),
    "<i4": np.dtype("<i4"),
    "|u1": np.dtype("|u1"),
    "|b1": np.dtype("|b1"),
}
MAX_NDIM = 4
#: Every integer the wire carries is bounded: each array dimension, and the product of an array's non-zero
#: dimensions, is below this; ``image_size`` sides are below ``2**32``; ``wire_version`` must equal
#: :data:`WIRE_VERSION`.
MAX_DIM = 2**31


class WireError(ValueError):
    """A payload that does not follow the wire format (wrong structure, dtype, shape or byte count)."""


class MalformedBody(WireError):
    """Bytes that are not valid msgpack / JSON at all."""


# ---------------------------------------------------------------------------------------------------------- arrays
def encode_array(array: np.ndarray, fmt: str = MSGPACK) -> dict[str, Any]:
    """One numpy array as a wire map; ``fmt`` is :data:`MSGPACK` (raw bytes) or :data:`JSON` (nested lists)."""
    a = np.asarray(array)
    dtype = a.dtype.newbyteorder("<") if a.dtype.byteorder == ">" else a.dtype
    code = dtype.str
    if code not in DTYPES:
        raise WireError(f"dtype {a.dtype} cannot go on the wire; use one of {sorted(DTYPES)}")
    a = np.ascontiguousarray(a, dtype=DTYPES[code])
    data = a.tobytes() if fmt == MSGPACK else a.tolist()
    return {"dtype": code, "shape": list(a.shape), "data": data}


def decode_array(obj: Any, name: str = "array") -> np.ndarray:
    """A wire map (raw bytes or nested lists) back to a numpy array; raises :class:`WireError` when malformed."""
    if not isinstance(obj, dict) or set(obj) != {"dtype", "shape", "data"}:
        raise WireError(f"{name} must be a map with exactly the keys dtype, shape and data")
    code, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if not isinstance(code, str) or code not in DTYPES:
        raise WireError(f"{name}.dtype must be one of {sorted(DTYPES)}, got {_short(code)}")
    if (
        not isinstance(shape, list | tuple)
        or len(shape) > MAX_NDIM
        or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < MAX_DIM for s in shape)
        or math.prod(s for s in shape if s) >= MAX_DIM
    ):
        raise WireError(
            f"{name}.shape must be a list of at most {MAX_NDIM} ints in [0, 2**31) whose non-zero product is below "
            f"2**31, got {_short(shape)}"
        )
    dtype = DTYPES[code]
    count = math.prod(shape)
    if isinstance(data, bytes | bytearray | memoryview):
        if len(data) != count * dtype.itemsize:
            raise WireError(
                f"{name}: shape {list(shape)} of {code} needs {count * dtype.itemsize} bytes, got {len(data)}"
            )
        return np.frombuffer(data, dtype=dtype).reshape(shape).copy()
    if isinstance(data, list):
        try:
            a = np.asarray(data, dtype=dtype)
        except (TypeError, ValueError, OverflowError):
            raise WireError(f"{name}.data is not a nested list of {code} numbers of shape {list(shape)}") from None
        if a.size != count or (a.size and a.shape != tuple(shape)):
            raise WireError(f"{name}.data has shape {list(a.shape)}, the map says {list(shape)}")
        return a.reshape(shape)
    raise WireError(f"{name}.data must be bytes (msgpack) or a nested list (JSON), got {type(data).__name__}")


# --------------------------------------------------------------------------------------------------------- bodies
def dumps(obj: Any, fmt: str = MSGPACK) -> bytes:
    """Serialise a structure whose arrays are already wire maps."""
    if fmt == MSGPACK:
        return msgpack.packb(obj, use_bin_type=True)
    if fmt == JSON:
        return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()
    raise WireError(f"format must be one of {FORMATS}, got {fmt!r}")


def _reject_constant(name: str):
    raise MalformedBody(f"{name} is not a number on the wire")


def loads(body: bytes, fmt: str = MSGPACK) -> Any:
    """Parse a body; raises :class:`WireError` on bytes that are not valid msgpack / JSON."""
    try:
        if fmt == MSGPACK:
            return msgpack.unpackb(body, raw=False, strict_map_key=True)
        if fmt == JSON:
            return json.loads(body, parse_constant=_reject_constant)
    except MalformedBody:
        raise
    except json.JSONDecodeError as exc:
        raise MalformedBody(f"body is not valid JSON: {exc.msg} at line {exc.lineno}, column {exc.colno}") from None
    except Exception:  # msgpack raises several unrelated types for bad input; their text names internals
        raise MalformedBody(f"body is not valid {fmt}") from None
    raise WireError(f"format must be one of {FORMATS}, got {fmt!r}")


def format_of(content_type: str | None) -> str | None:
    """:data:`MSGPACK` or :data:`JSON` for a Content-Type header (parameters ignored), else None."""
    if not content_type:
        return None
    base = content_type.split(";", 1)[0].strip().lower()
    if base in (MSGPACK, "application/x-msgpack", "application/vnd.msgpack"):
        return MSGPACK
    if base == JSON:
        return JSON
    return None


def choose_format(accept: str | None) -> str:
    """The response format for an ``Accept`` header: JSON only when it is preferred over msgpack, else msgpack."""
    if not accept:
        return MSGPACK
    best: dict[str, float] = {}
    for part in accept.split(","):
        items = part.strip().split(";")
        media = items[0].strip().lower()
        q = 1.0
        for param in items[1:]:
            key, _, value = param.strip().partition("=")
            if key.strip() == "q":
                try:
                    q = float(value)
                except ValueError:
                    q = 0.0
        fmt = format_of(media)
        if fmt is not None:
            best[fmt] = max(best.get(fmt, 0.0), q)
    if best.get(JSON, 0.0) > best.get(MSGPACK, 0.0):
        return JSON
    return MSGPACK


# -------------------------------------------------------------------------------------------------------- results
@dataclass
class ExtractResult:
    """One image's features as the service returns them (numpy arrays).

    Attributes:
        keypoints: (N, 2) float32 (x, y) in pixels of the original image.
        scores: (N,) float32.
        descriptors: (N, D) float32 or float16, unit L2 norm.
        image_size: (width, height) of the original image (after EXIF orientation).
        model: ``{"name", "weights", "version"}``.
        timings: milliseconds: ``decode_ms``, ``queue_ms``, ``inference_ms``, ``total_ms``.
    """

    keypoints: np.ndarray
    scores: np.ndarray
    descriptors: np.ndarray
    image_size: tuple[int, int]
    model: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)


@dataclass
class ItemError:
    """One image of a ``POST /extract/batch`` that failed alone (the others have their results).

    Attributes:
        status: the HTTP status the image would have had in its own ``/extract`` request (400 undecodable, 413 too
            large, 415 unsupported format, 504 past the request's deadline, ...).
        detail: what went wrong, as the service says it.
        index: the image's position in the request (-1 when unknown, e.g. before decoding).

    It has no features: reading one (``item.keypoints``) raises an AttributeError that names the failure.
    """

    status: int
    detail: str
    index: int = -1

    def __getattr__(self, name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        raise AttributeError(
            f"batch item {self.index} failed with {self.status}: {self.detail} (an ItemError has no {name!r})"
        )

    def __str__(self) -> str:
        return f"item {self.index}: {self.status}: {self.detail}"


@dataclass
class MatchResult:
    """Matches between two images as the service returns them.

    Attributes:
        keypoints0, keypoints1: (N0, 2) and (N1, 2) float32 keypoints of either image.
        matches: (M, 2) int64 index pairs ``(i0, i1)``.
        match_scores: (M,) float32 cosine similarity of each pair.
        geometry: ``"homography"``, ``"fundamental"`` or None (no verification asked for).
        model_matrix: (3, 3) float64 estimated matrix, or None (not asked for, or too few matches).
        inliers: (M,) bool inlier mask, or None when no verification was asked for.
    """

    keypoints0: np.ndarray
    keypoints1: np.ndarray
    matches: np.ndarray
    match_scores: np.ndarray
    image_size0: tuple[int, int] | None = None
    image_size1: tuple[int, int] | None = None
    geometry: str | None = None
    model_matrix: np.ndarray | None = None
    inliers: np.ndarray | None = None
    model: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)


def _short(value: Any, limit: int = 80) -> str:
    """``repr`` of a client's value, cut to ``limit`` characters (huge ints and long lists stay readable)."""
    try:
        text = repr(value)
    except ValueError:  # an int beyond Python's digit limit for str()
        return f"<{type(value).__name__} too large to show>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _size(value: Any, name: str) -> tuple[int, int]:
    if (
        not isinstance(value, list | tuple)
        or len(value) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 2**32 for v in value)
    ):
        raise WireError(f"{name} must be [width, height] as two ints in [0, 2**32), got {_short(value)}")
    return int(value[0]), int(value[1])


def _map(obj: Any, name: str) -> dict:
    if not isinstance(obj, dict):
        raise WireError(f"{name} must be a map, got {type(obj).__name__}")
    return obj


def extract_to_obj(result: ExtractResult, fmt: str = MSGPACK) -> dict[str, Any]:
    """The wire structure of one extract result (arrays as wire maps)."""
    return {
        "wire_version": WIRE_VERSION,
        "keypoints": encode_array(result.keypoints, fmt),
        "scores": encode_array(result.scores, fmt),
        "descriptors": encode_array(result.descriptors, fmt),
        "image_size": [int(result.image_size[0]), int(result.image_size[1])],
        "model": dict(result.model),
        "timings": {k: float(v) for k, v in result.timings.items()},
    }


def extract_from_obj(obj: Any, name: str = "features") -> ExtractResult:
    """An extract result from its wire structure. ``model`` and ``timings`` may be absent (a client-made set)."""
    obj = _map(obj, name)
    version = obj.get("wire_version", WIRE_VERSION)
    if version != WIRE_VERSION:
        raise WireError(f"{name}: wire_version {_short(version)} is not supported (this side speaks {WIRE_VERSION})")
    for key in ("keypoints", "descriptors"):
        if key not in obj:
            raise WireError(f"{name} lacks {key!r}")
    kp = decode_array(obj["keypoints"], f"{name}.keypoints")
    desc = decode_array(obj["descriptors"], f"{name}.descriptors")
    scores = decode_array(obj["scores"], f"{name}.scores") if obj.get("scores") is not None else None
    if kp.ndim != 2 or kp.shape[1] != 2:
        raise WireError(f"{name}.keypoints must be (N, 2), got {list(kp.shape)}")
    if desc.ndim != 2 or desc.shape[0] != kp.shape[0]:
        raise WireError(f"{name}.descriptors must be (N, D) with N = {kp.shape[0]}, got {list(desc.shape)}")
    if scores is None:
        scores = np.ones((kp.shape[0],), np.float32)
    elif scores.shape != (kp.shape[0],):
        raise WireError(f"{name}.scores must be (N,) with N = {kp.shape[0]}, got {list(scores.shape)}")
    size = _size(obj["image_size"], f"{name}.image_size") if obj.get("image_size") is not None else (0, 0)
    return ExtractResult(
        kp, scores, desc, size, _map(obj.get("model", {}), f"{name}.model"), _map(obj.get("timings", {}), "timings")
    )


def encode_extract(result: ExtractResult, fmt: str = MSGPACK) -> bytes:
    """Body of a ``POST /extract`` response."""
    return dumps(extract_to_obj(result, fmt), fmt)


def decode_extract(body: bytes, fmt: str = MSGPACK) -> ExtractResult:
    """Parse a ``POST /extract`` response body."""
    return extract_from_obj(loads(body, fmt))


def _item_to_obj(item: ExtractResult | ItemError, fmt: str) -> dict[str, Any]:
    if isinstance(item, ItemError):
        return {"error": {"status": int(item.status), "detail": str(item.detail)}}
    return extract_to_obj(item, fmt)


def _item_from_obj(obj: Any, index: int) -> ExtractResult | ItemError:
    name = f"results[{index}]"
    if isinstance(obj, dict) and "error" in obj:
        error = _map(obj["error"], f"{name}.error")
        status, detail = error.get("status"), error.get("detail")
        if not isinstance(status, int) or isinstance(status, bool) or not 400 <= status <= 599:
            raise WireError(f"{name}.error.status must be an HTTP error status (400-599), got {status!r}")
        if not isinstance(detail, str):
            raise WireError(f"{name}.error.detail must be a string, got {type(detail).__name__}")
        return ItemError(status, detail, index)
    return extract_from_obj(obj, name)


def encode_batch(results: list[ExtractResult | ItemError], fmt: str = MSGPACK) -> bytes:
    """Body of a ``POST /extract/batch`` response: one result or :class:`ItemError` per image, in request order."""
    return dumps({"wire_version": WIRE_VERSION, "results": [_item_to_obj(r, fmt) for r in results]}, fmt)


def decode_batch(body: bytes, fmt: str = MSGPACK) -> list[ExtractResult | ItemError]:
    """Parse a ``POST /extract/batch`` response body: per image, in request order, its :class:`ExtractResult` or
    the :class:`ItemError` it failed with (``[r for r in results if isinstance(r, ItemError)]`` lists the failures;
    reading ``keypoints`` of an error raises an AttributeError that quotes it)."""
    obj = _map(loads(body, fmt), "body")
    version = obj.get("wire_version", WIRE_VERSION)
    if version != WIRE_VERSION:
        raise WireError(f"body: wire_version {_short(version)} is not supported (this side speaks {WIRE_VERSION})")
    if not isinstance(obj.get("results"), list):
        raise WireError("a batch response has a list under 'results'")
    return [_item_from_obj(r, i) for i, r in enumerate(obj["results"])]


def encode_match(result: MatchResult, fmt: str = MSGPACK) -> bytes:
    """Body of a ``POST /match`` response."""

    def opt(a):
        return None if a is None else encode_array(a, fmt)

    def size(s):
        return None if s is None else [int(s[0]), int(s[1])]

    obj = {
        "wire_version": WIRE_VERSION,
        "keypoints0": encode_array(result.keypoints0, fmt),
        "keypoints1": encode_array(result.keypoints1, fmt),
        "image_size0": size(result.image_size0),
        "image_size1": size(result.image_size1),
        "matches": encode_array(np.asarray(result.matches, np.int64).reshape(-1, 2), fmt),
        "match_scores": encode_array(np.asarray(result.match_scores, np.float32), fmt),
        "geometry": result.geometry,
        "model_matrix": opt(None if result.model_matrix is None else np.asarray(result.model_matrix, np.float64)),
        "inliers": opt(None if result.inliers is None else np.asarray(result.inliers, bool)),
        "model": dict(result.model),
        "timings": {k: float(v) for k, v in result.timings.items()},
    }
    return dumps(obj, fmt)


def decode_match(body: bytes, fmt: str = MSGPACK) -> MatchResult:
    """Parse a ``POST /match`` response body."""
    obj = _map(loads(body, fmt), "body")

    def opt(key):
        return None if obj.get(key) is None else decode_array(obj[key], key)

    def size(key):
        return None if obj.get(key) is None else _size(obj[key], key)

    return MatchResult(
        keypoints0=decode_array(obj["keypoints0"], "keypoints0"),
        keypoints1=decode_array(obj["keypoints1"], "keypoints1"),
        matches=decode_array(obj["matches"], "matches"),
        match_scores=decode_array(obj["match_scores"], "match_scores"),
        image_size0=size("image_size0"),
        image_size1=size("image_size1"),
        geometry=obj.get("geometry"),
        model_matrix=opt("model_matrix"),
        inliers=opt("inliers"),
        model=dict(obj.get("model", {})),
        timings=dict(obj.get("timings", {})),
    )


# ------------------------------------------------------------------------------------------------------- requests
def encode_images(images: list[bytes]) -> bytes:
    """Body of a msgpack ``POST /extract/batch`` request: a list of encoded image files (JPEG, PNG, ...)."""
    return msgpack.packb([bytes(b) for b in images], use_bin_type=True)


def decode_images(body: bytes) -> list[bytes]:
    """The encoded image files of a msgpack batch request (a list of bin, or a map with an ``images`` list)."""
    obj = loads(body, MSGPACK)
    if isinstance(obj, dict) and set(obj) == {"images"}:
        obj = obj["images"]
    if not isinstance(obj, list) or not all(isinstance(b, bytes) for b in obj):
        raise WireError("a msgpack batch request is a list of bin values, one encoded image file each")
    return obj


def encode_match_request(features0: ExtractResult, features1: ExtractResult, fmt: str = MSGPACK) -> bytes:
    """Body of a ``POST /match`` request with two feature sets (e.g. two earlier extract responses)."""
    return dumps({"features0": extract_to_obj(features0, fmt), "features1": extract_to_obj(features1, fmt)}, fmt)


def decode_match_request(body: bytes, fmt: str = MSGPACK) -> tuple[ExtractResult, ExtractResult]:
    """The two feature sets of a ``POST /match`` request body."""
    obj = _map(loads(body, fmt), "body")
    if set(obj) != {"features0", "features1"}:
        raise WireError(f"a match request has exactly the keys features0 and features1, got {sorted(map(str, obj))}")
    return extract_from_obj(obj["features0"], "features0"), extract_from_obj(obj["features1"], "features1")
