"""The client's options: those of the wire contract (:mod:`glfeat_contract.options`)."""

from glfeat_contract.options import MAX_SCALES, ExtractOptions, MatchOptions, parse_scales, split_options

__all__ = ["MAX_SCALES", "ExtractOptions", "MatchOptions", "parse_scales", "split_options"]
