"""Frozen configuration objects for the network and for keypoint extraction.

Change a setting with :func:`dataclasses.replace`; an unknown field raises ``TypeError`` and an out-of-range value
raises ``ValueError`` from ``__post_init__``.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass

from glfeat_contract.options import PRESETS as PRESET_OPTIONS
from glfeat_contract.options import ExtractOptions, OptionError, check_all, preset_options

#: ONNX opset of ``glfeat export onnx`` (:mod:`glfeat.onnx`, which needs torch; this module does not): 17 runs on
#: ONNX Runtime >= 1.14 and TensorRT >= 8.6.
DEFAULT_OPSET = 17

PRECISIONS = ("auto", "float32", "float16", "bfloat16")


@dataclass(frozen=True)
class GLFeatConfig:
    """Architecture of the network (Section II-A of the paper).

    Attributes:
        gem: include the global enhancement module (positional embedding + non-local block) on F4.
            ``False`` gives the paper's "w.o. GEM" ablation, which is ALIKE-N layer for layer.
        channels: widths of F1..F4 (ALIKE-N: 16, 32, 64, 128).
        fusion_channels: width of each level after its 1x1 conv in the fusion module.
        descriptor_dim: descriptor length; the head outputs ``descriptor_dim + 1`` channels (the last is the score).
    """

    gem: bool = True
    channels: tuple[int, int, int, int] = (16, 32, 64, 128)
    fusion_channels: int = 32
    descriptor_dim: int = 128

    def __post_init__(self) -> None:
        if len(self.channels) != 4 or any(int(c) <= 0 for c in self.channels):
            raise ValueError(f"channels must be four positive ints, got {self.channels!r}")
        if self.gem and (self.channels[3] % 4 != 0 or self.channels[3] < 8):
            raise ValueError(
                f"with gem=True channels[3] must be a multiple of 4 (the 2-D positional embedding uses "
                f"4 channels per frequency), got {self.channels[3]}"
            )
        if self.fusion_channels <= 0 or self.descriptor_dim <= 0:
            raise ValueError("fusion_channels and descriptor_dim must be positive")


def _option_fields() -> list[tuple[str, type, dataclasses.Field]]:
    """The library's fields of :class:`glfeat_contract.options.ExtractOptions`: its type and default, same checks."""
    hints = typing.get_type_hints(ExtractOptions)
    fields = []
    for f in dataclasses.fields(ExtractOptions):
        spec = f.metadata["spec"]
        if spec.library:
            kind = hints[f.name] if spec.default is None else _not_none(hints[f.name])
            fields.append((f.name, kind, dataclasses.field(default=spec.default, metadata=f.metadata)))
    return fields


def _not_none(annotation):
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    return args[0] if len(args) == 1 else annotation


_OptionFields = dataclasses.make_dataclass("_OptionFields", _option_fields(), frozen=True)
_OptionFields.__module__ = __name__


@dataclass(frozen=True)
class ExtractConfig(_OptionFields):
    """How keypoints are detected and described at inference time.

    The extraction options (``max_keypoints``, ``detection_threshold``, ``nms_radius``, ``remove_borders``,
    ``subpixel``, ``resize``, ``scales``) are those of the wire contract (:mod:`glfeat_contract.options`: names,
    defaults, bounds and descriptions are defined there once); the two below are the library's own.

    Attributes:
        subpixel_temperature: temperature of the sub-pixel soft-argmax, on the score scale.
        precision: ``auto`` (default: float16 on CUDA, bfloat16 on CPUs that compute it natively, else float32; see
            :mod:`glfeat.precision`), ``float32`` (the exact reference), ``float16`` (CUDA only) or ``bfloat16``.
    """

    subpixel_temperature: float = 0.1
    precision: str = "auto"

    def __post_init__(self) -> None:
        if self.max_keypoints is None:
            raise ValueError("max_keypoints must be an int >= 0; 0 keeps every NMS peak")
        if isinstance(self.scales, str | bytes):  # text is for query strings and flags, not the library
            raise ValueError(f"scales must be a sequence of numbers such as (1.0, 0.71), got {self.scales!r}")
        try:
            check_all(self, skip_none=False)
        except OptionError as err:
            raise ValueError(str(err)) from None
        if self.subpixel_temperature <= 0:
            raise ValueError(f"subpixel_temperature must be positive, got {self.subpixel_temperature!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")

    @property
    def keypoint_limit(self) -> int | None:
        """``max_keypoints`` as a limit: ``None`` when every peak is kept (``max_keypoints=0``)."""
        return self.max_keypoints or None

    def replace(self, **changes) -> ExtractConfig:
        """A copy with ``changes`` applied; unknown names raise ``TypeError``."""
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_options(cls, options: ExtractOptions, **library: object) -> ExtractConfig:
        """The config of wire options: the preset's settings, then the options set, then ``library`` fields."""
        base = cls(**preset_options(options.preset).changes(library_only=True)) if options.preset else cls()
        return base.replace(**options.changes(library_only=True), **library)


#: Named presets shared by the library, the CLI, the service and the client (:data:`glfeat_contract.options.PRESETS`).
PRESETS: dict[str, ExtractConfig] = {
    name: ExtractConfig(**options.changes(library_only=True)) for name, options in PRESET_OPTIONS.items()
}


def preset(name: str) -> ExtractConfig:
    """The :class:`ExtractConfig` registered under ``name``."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None
