"""The client's options: those of the wire contract (:mod:`glfeat_contract.options`), plus what only the client does."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from glfeat_contract import options as contract
from glfeat_contract.options import MAX_SCALES, MatchOptions, OptionError, option, parse_scales, specs

__all__ = ["MAX_SCALES", "ExtractOptions", "MatchOptions", "OptionError", "parse_scales", "specs", "split_options"]


@dataclass(frozen=True)
class ExtractOptions(contract.ExtractOptions):
    """Options of ``/extract``, ``/extract/batch`` and ``/match`` with images (:class:`glfeat_contract.options.
    ExtractOptions`), and ``downscale_upload``: with ``resize``, downscale the image on the client (after its EXIF
    orientation), send the smaller image and map keypoints back to original pixels — less upload for large photos;
    features of the same downscaled image, not bit-identical to a server-side resize. Not sent to the server."""

    downscale_upload: bool = option(
        "with resize: downscale on the client before upload (less traffic)", default=False, library=False, query=False
    )

    def __post_init__(self) -> None:
        if self.downscale_upload is None:
            object.__setattr__(self, "downscale_upload", False)
        super().__post_init__()
        if self.downscale_upload and self.resize is None:
            raise OptionError("downscale_upload", "downscale_upload needs resize (the long edge to downscale to)")


def split_options(options: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Keyword options split into :class:`ExtractOptions` and :class:`MatchOptions` fields; an unknown name raises
    TypeError."""
    return contract.split_options(options, ExtractOptions)
