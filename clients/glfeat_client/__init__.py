"""Client side of the GLFeat feature-extraction service (numpy, httpx, msgpack, h5py, Pillow; no torch).

* :class:`GLFeatClient` / :class:`AsyncGLFeatClient`: ``extract``, ``extract_batch``, ``extract_many`` (folders into
  an hloc ``features.h5``, resumable), ``match``, ``info``, ``health``; retries with backoff, several servers; an
  API key (``api_key=`` or ``$GLFEAT_API_KEY``) and a request id on every request.
* ``wire``, ``ExtractResult``, ``ItemError`` (an image of ``extract_batch`` that failed alone), ``MatchResult``,
  ``WireError``, ``ExtractOptions``, ``MatchOptions``: the wire contract
  (:mod:`glfeat_contract`), which the service and the library import too.
* :mod:`glfeat_client.hloc`: ``features.h5``, pairs files and ``matches.h5`` as hloc writes them.
* :mod:`glfeat_client.sfm`: a COLMAP database and reconstruction with pycolmap (extra ``sfm``), and localization
  of new images against it.
* ``glfeat-client`` (:mod:`glfeat_client.cli`): the same from the shell.

The names below are imported on first use, so importing the package alone loads nothing heavy.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "wire": ("glfeat_contract.wire", None),
    "WIRE_VERSION": ("glfeat_contract.wire", "WIRE_VERSION"),
    "ExtractResult": ("glfeat_contract.wire", "ExtractResult"),
    "MatchResult": ("glfeat_contract.wire", "MatchResult"),
    "WireError": ("glfeat_contract.wire", "WireError"),
    "ItemError": ("glfeat_contract.wire", "ItemError"),
    "ExtractOptions": ("options", "ExtractOptions"),
    "MatchOptions": ("options", "MatchOptions"),
    "GLFeatClient": ("client", "GLFeatClient"),
    "AsyncGLFeatClient": ("client", "AsyncGLFeatClient"),
    "Features": ("client", "Features"),
    "RetryPolicy": ("client", "RetryPolicy"),
    "NO_RETRY": ("client", "NO_RETRY"),
    "ServerPool": ("client", "ServerPool"),
    "ExtractReport": ("batch", "ExtractReport"),
    "GLFeatError": ("errors", "GLFeatError"),
    "TransportError": ("errors", "TransportError"),
    "ResponseError": ("errors", "ResponseError"),
    "ServiceError": ("errors", "ServiceError"),
    "BadRequest": ("errors", "BadRequest"),
    "Unauthorized": ("errors", "Unauthorized"),
    "RequestTimeout": ("errors", "RequestTimeout"),
    "PayloadTooLarge": ("errors", "PayloadTooLarge"),
    "UnsupportedMediaType": ("errors", "UnsupportedMediaType"),
    "InvalidRequest": ("errors", "InvalidRequest"),
    "RateLimited": ("errors", "RateLimited"),
    "ServiceUnavailable": ("errors", "ServiceUnavailable"),
    "DeadlineExceeded": ("errors", "DeadlineExceeded"),
}

__all__ = sorted([*_EXPORTS, "__version__"])


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'glfeat_client' has no attribute {name!r}")
    module, attr = _EXPORTS[name]
    mod = importlib.import_module(module if "." in module else f".{module}", __name__)
    value = mod if attr is None else getattr(mod, attr)
    globals()[name] = value
    return value


def __dir__():
    return __all__
