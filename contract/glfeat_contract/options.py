"""Every extraction and match option, defined once: name, type, library default, bounds and description.

:class:`ExtractOptions` and :class:`MatchOptions` are the definitions. Each field is an :func:`option`: its value
here is ``None`` (unset: the other side's default applies) and its :class:`Spec` (in the field's metadata) carries
the default of the library, the bounds and the description. Everything else is derived from them:

* the library's ``glfeat.ExtractConfig`` (fields, defaults and checks of the options marked ``library``),
* the service's query parameters (types, bounds and their OpenAPI text), parsed back into these classes,
* the client's options and ``glfeat-client`` flags (the help text is the description).

"All keypoints" is ``max_keypoints=0`` in every interface (as OpenCV's ``SIFT_create(nfeatures=0)``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from dataclasses import dataclass
from typing import Any

#: the largest image scale of multi-scale extraction (upsampling beyond it only costs time)
MAX_SCALE = 4.0
#: most image scales one extraction may ask for (a server's pixel budget bounds their cost as well)
MAX_SCALES = 8
DESCRIPTOR_DTYPES = ("float32", "float16")
GEOMETRIES = ("homography", "fundamental")


class OptionError(ValueError):
    """An option value out of its type or bounds; ``name`` is the option."""

    def __init__(self, name: str, message: str):
        super().__init__(message)
        self.name = name


@dataclass(frozen=True)
class Spec:
    """What an option is, beyond its name and type.

    Attributes:
        doc: one-line description (docstrings, OpenAPI, ``--help``).
        default: the library's default (``None``: none, e.g. no resize).
        low, high: inclusive bounds of a number (``low_open``: ``low`` itself excluded); for ``scales``, of each scale.
        choices: the allowed strings.
        library: an option of the library's ``ExtractConfig`` (else only of the wire or the client).
        query: sent to the service as a query parameter.
    """

    doc: str
    default: Any = None
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    choices: tuple[str, ...] | None = None
    library: bool = True
    query: bool = True

    def bounds(self) -> str:
        if self.low is None and self.high is None:
            return ""
        if self.high is None:
            return f"{'>' if self.low_open else '>='} {self.low:g}"
        if self.low is None:
            return f"<= {self.high:g}"
        return f"in {'(' if self.low_open else '['}{self.low:g}, {self.high:g}]"


def option(doc: str, **spec: Any) -> Any:
    """A field of an options class: unset (``None``) by default, described by a :class:`Spec`."""
    return dataclasses.field(default=None, metadata={"spec": Spec(doc, **spec)})


@functools.cache
def specs(cls) -> dict[str, tuple[type, Spec]]:
    """``name -> (value type, Spec)`` of an options class (``X | None`` unwrapped), in field order; read once per
    class (every options and config object is checked against it)."""
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        if "spec" in f.metadata:
            kind = hints[f.name]
            if typing.get_origin(kind) in (typing.Union, types.UnionType):
                kind = next(a for a in typing.get_args(kind) if a is not type(None))
            out[f.name] = (typing.get_origin(kind) or kind, f.metadata["spec"])
    return out


def parse_scales(value) -> tuple[float, ...]:
    """Image scales from ``"1,0.71,0.5"`` or a sequence of numbers: each in (0, :data:`MAX_SCALE`], distinct, at
    most :data:`MAX_SCALES`."""
    if isinstance(value, bytes) or not isinstance(value, str | list | tuple):
        raise OptionError("scales", f"scales must be numbers like '1,0.71,0.5', got {value!r}")
    items = value.split(",") if isinstance(value, str) else value
    try:
        scales = tuple(float(v) for v in items if not isinstance(v, bool) and (not isinstance(v, str) or v.strip()))
    except (TypeError, ValueError):
        raise OptionError("scales", f"scales must be numbers like '1,0.71,0.5', got {value!r}") from None
    if not isinstance(value, str) and len(scales) != len(value):
        raise OptionError("scales", f"scales must be numbers, got {value!r}")
    if not 1 <= len(scales) <= MAX_SCALES:
        raise OptionError("scales", f"scales must hold 1 to {MAX_SCALES} scales, got {value!r}")
    if any(not 0.0 < v <= MAX_SCALE for v in scales) or len(set(scales)) != len(scales):
        raise OptionError("scales", f"scales must be distinct numbers in (0, {MAX_SCALE:g}], got {value!r}")
    return scales


def check(name: str, kind: type, spec: Spec, value: Any) -> Any:
    """``value`` checked against the option's type and bounds (normalised: ``scales`` to a tuple of floats).

    Raises:
        OptionError: naming the option, its bounds and the value.
    """
    if kind is tuple:
        return parse_scales(value)
    if kind is bool:
        if not isinstance(value, bool):
            raise OptionError(name, f"{name} must be True or False, got {value!r}")
        return value
    if kind is str:
        if not isinstance(value, str) or (spec.choices is not None and value not in spec.choices):
            allowed = f"one of {list(spec.choices)}" if spec.choices else "a string"
            raise OptionError(name, f"{name} must be {allowed}, got {value!r}")
        return value
    numeric = int | float if kind is float else int
    if isinstance(value, bool) or not isinstance(value, numeric) or (kind is float and not math.isfinite(value)):
        raise OptionError(name, f"{name} must be {'a finite number' if kind is float else 'an int'}, got {value!r}")
    low, high = spec.low, spec.high
    if (low is not None and (value <= low if spec.low_open else value < low)) or (high is not None and value > high):
        raise OptionError(name, f"{name} must be {spec.bounds()}, got {value!r}")
    return value


def check_all(obj, skip_none: bool = True) -> None:
    """Check (and normalise, in place) every option field of a frozen options or config object."""
    for name, (kind, spec) in specs(type(obj)).items():
        value = getattr(obj, name)
        if value is None and (skip_none or spec.default is None):
            continue
        object.__setattr__(obj, name, check(name, kind, spec, value))


def to_text(value: Any) -> str:
    """An option value as a query parameter or flag value."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, tuple):
        return ",".join(repr(v) for v in value)
    return str(value)


class _Options:
    def __post_init__(self) -> None:
        check_all(self)

    def replace(self, **changes: Any):
        """A copy with ``changes`` applied; unknown names raise ``TypeError``."""
        return dataclasses.replace(self, **changes)

    def changes(self, library_only: bool = False) -> dict[str, Any]:
        """The options that are set, by name (only the library's with ``library_only``)."""
        return {
            name: getattr(self, name)
            for name, (_, spec) in specs(type(self)).items()
            if getattr(self, name) is not None and (spec.library or not library_only)
        }

    def query(self) -> dict[str, str]:
        """The query parameters to send (unset options and options that are not sent omitted)."""
        return {
            name: to_text(getattr(self, name))
            for name, (_, spec) in specs(type(self)).items()
            if getattr(self, name) is not None and spec.query
        }


@dataclass(frozen=True)
class ExtractOptions(_Options):
    """Options of an extraction (``/extract``, ``/extract/batch``, ``/match`` with images, and the library's
    ``ExtractConfig``). ``None`` leaves an option to the preset, the server or the library default."""

    preset: str | None = option("a named preset (GET /info lists them); the other options override it", library=False)
    max_keypoints: int | None = option(
        "at most this many keypoints, best score first; 0 keeps every NMS peak", default=5000, low=0
    )
    detection_threshold: float | None = option(
        "minimum detection score (after the sigmoid) of a kept keypoint", default=0.0, low=0.0, high=1.0
    )
    nms_radius: int | None = option(
        "non-maximum suppression radius in pixels: a keypoint is the maximum of its (2r+1) x (2r+1) window",
        default=2,
        low=0,
        high=16,
    )
    remove_borders: int | None = option(
        "drop detections closer than this many pixels to the image border", default=4, low=0, high=512
    )
    subpixel: bool | None = option("refine each peak by a soft-argmax over its NMS window", default=True)
    resize: int | None = option(
        "resize the long edge to this many pixels before the network; keypoints stay in original pixels", low=32
    )
    scales: tuple[float, ...] | None = option(
        "multi-scale extraction: image scales in (0, 4], comma-separated (e.g. 1,0.71,0.5; at most 8), each detected "
        "and described, merged by score",
        default=(1.0,),
        low=0.0,
        high=MAX_SCALE,
        low_open=True,
    )
    descriptor_dtype: str | None = option(
        "dtype of the descriptors on the wire (float16: half the bytes)",
        default="float32",
        choices=DESCRIPTOR_DTYPES,
        library=False,
    )


@dataclass(frozen=True)
class MatchOptions(_Options):
    """Options of ``/match`` and of the local mutual-nearest-neighbour matchers, which follow the same rules."""

    ratio: float | None = option("Lowe's ratio test on descriptor distances, both directions", low=0.0, high=1.0,
                                 low_open=True)  # fmt: skip
    min_similarity: float | None = option("drop matches whose cosine similarity is below this", low=-1.0, high=1.0)
    geometry: str | None = option(
        "RANSAC verification (MAGSAC++): homography or fundamental; only inliers are marked", choices=GEOMETRIES
    )
    ransac_threshold: float | None = option(
        "RANSAC inlier threshold in pixels", default=3.0, low=0.0, high=1000.0, low_open=True
    )


def split_options(options: dict[str, Any], extract_cls=ExtractOptions) -> tuple[dict[str, Any], dict[str, Any]]:
    """Keyword options split into ``extract_cls`` and :class:`MatchOptions` fields; an unknown name raises TypeError."""
    extract_names = {f.name for f in dataclasses.fields(extract_cls)}
    match_names = {f.name for f in dataclasses.fields(MatchOptions)}
    unknown = sorted(set(options) - extract_names - match_names)
    if unknown:
        raise TypeError(f"unknown option(s) {unknown}; valid: {sorted(extract_names | match_names)}")
    return (
        {k: v for k, v in options.items() if k in extract_names},
        {k: v for k, v in options.items() if k in match_names},
    )


#: Named presets shared by the library, its commands, the service and the client. The name says the settings.
PRESETS: dict[str, ExtractOptions] = {
    "glfeat-n5000": ExtractOptions(max_keypoints=5000),
    "glfeat-n2048": ExtractOptions(max_keypoints=2048),
    "glfeat-n1024-r640": ExtractOptions(max_keypoints=1024, resize=640),
    "glfeat-n5000-r1024": ExtractOptions(max_keypoints=5000, resize=1024),
    "glfeat-all-t0.2": ExtractOptions(max_keypoints=0, detection_threshold=0.2),
    # multi-scale, for large scale changes (wide-baseline matching, zoom): half- and quarter-octave pyramids over one
    # octave and one and a half; 1.75x, 2.8x and 3.1x the pixels of single scale
    "glfeat-ms3-n5000": ExtractOptions(max_keypoints=5000, scales=(1.0, 0.7071, 0.5)),
    "glfeat-ms5-n5000": ExtractOptions(max_keypoints=5000, scales=(1.0, 0.8409, 0.7071, 0.5946, 0.5)),
    "glfeat-ms7-n5000": ExtractOptions(max_keypoints=5000, scales=(1.0, 0.8409, 0.7071, 0.5946, 0.5, 0.4204, 0.3536)),
}


def preset_options(name: str) -> ExtractOptions:
    """The options registered under ``name``; an unknown name raises :class:`OptionError` listing the presets."""
    try:
        return PRESETS[name]
    except KeyError:
        raise OptionError("preset", f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None
