"""The GLFeat feature-extraction service: FastAPI, dynamic batching, msgpack wire format, Prometheus metrics.

``glfeat serve`` (or ``python -m glfeat_service``) runs it; :func:`glfeat_service.app.create_app` builds the ASGI app.
"""

from .app import create_app
from .settings import Settings

__all__ = ["Settings", "create_app"]
