"""Client side of the GLFeat feature-extraction service.

For now this package holds the versioned wire format (:mod:`glfeat_client.wire`), which the service imports too; the
HTTP client library comes later.
"""

from .wire import WIRE_VERSION, ExtractResult, MatchResult, WireError

__version__ = "0.1.0"

__all__ = ["WIRE_VERSION", "ExtractResult", "MatchResult", "WireError", "__version__"]
