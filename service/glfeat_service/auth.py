"""API keys: the keys file, the ``Authorization: Bearer <token>`` check (:class:`AccessMiddleware`) and the start-up
checks of the access settings (:func:`check_startup`).

The keys file holds one key per line, ``<key-id> <sha256-hex of the token>``; blank lines and lines starting with
``#`` are ignored. Key ids are 1 to 64 characters of ``[A-Za-z0-9._-]`` (``-`` alone is reserved for "no key"), each
at most once. Tokens are never stored: a request's token is hashed with SHA-256 and compared with every stored hash
in constant time (``hmac.compare_digest``, no early exit). :mod:`glfeat_service.keys` reads and parses the file;
``glfeat keys add|list|revoke`` edit it.

The file is read again on SIGHUP and when its inode, size or modification time change (looked at, at most once a
second, by the next request); a file that cannot be read or parsed keeps the previous keys and logs an error.

Which paths need a key once a keys file is set:

| paths | key needed |
| --- | --- |
| ``/healthz``, ``/readyz`` | never |
| ``/metrics`` | unless ``metrics_public`` |
| ``/docs``..., ``/redoc``..., ``/openapi.json``, ``/static``... (the docs and their assets) | unless ``docs_public`` |
| everything else (``/extract``, ``/extract/batch``, ``/match``, ``/info``, unknown paths) | always |

Without a keys file every path is open. The key id of a request (``-`` when it used none) is in
``request.state.key_id``, the access log line and the ``key_id`` label of ``glfeat_requests_by_key_total``.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import ipaddress
import logging
import os
import signal
import time
from collections.abc import Callable
from pathlib import Path

from .errors import error_response
from .keys import ANONYMOUS, AccessConfigError, Key, KeysFileError, hash_token, read_keys
from .settings import Settings

log = logging.getLogger("glfeat.service")

#: Shortest time between two looks at the keys file's status, in seconds.
CHECK_INTERVAL_S = 1.0

OPEN_PATHS = frozenset({"/healthz", "/readyz"})
DOCS_PREFIXES = ("/docs", "/redoc", "/openapi.json", "/static")
LOOPBACK_NAMES = frozenset({"localhost"})


def _file_status(path: Path) -> tuple[int, int, int, int] | None:
    try:
        st = path.stat()
    except OSError:
        return None
    return st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns


class KeyStore:
    """The keys of one keys file, read again when it changes (:meth:`maybe_reload`) or on demand (:meth:`reload`).

    Raises:
        KeysFileError: the file cannot be read or parsed at construction.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self._status = _file_status(self.path)
        self._keys: tuple[Key, ...] = tuple(read_keys(self.path))
        self._checked = time.monotonic()
        if not self._keys:
            log.warning("the API keys file %s holds no key: every request that needs one gets 401", self.path)
        else:
            log.info("%d API key(s) from %s", len(self._keys), self.path)

    def __len__(self) -> int:
        return len(self._keys)

    @property
    def key_ids(self) -> list[str]:
        return [k.key_id for k in self._keys]

    def reload(self) -> bool:
        """Read the file again; on failure keep the previous keys and log an error. Returns whether it loaded."""
        self._checked = time.monotonic()
        self._status = _file_status(self.path)
        try:
            keys = tuple(read_keys(self.path))
        except KeysFileError as err:
            log.error("API keys not reloaded, keeping the previous %d key(s): %s", len(self._keys), err)
            return False
        self._keys = keys
        log.info("API keys reloaded from %s: %d key(s)", self.path, len(keys))
        return True

    def maybe_reload(self) -> None:
        """Reload when the file's inode, size or modification time changed; looks at most once a second."""
        now = time.monotonic()
        if now - self._checked < CHECK_INTERVAL_S:
            return
        self._checked = now
        if _file_status(self.path) != self._status:
            self.reload()

    def authenticate(self, token: bytes) -> str | None:
        """The id of the key whose token is ``token``, or None. Compares with every key in constant time."""
        self.maybe_reload()
        presented = hash_token(token)
        found = None
        for key in self._keys:  # no early exit: the time does not depend on which key (if any) matched
            if hmac.compare_digest(key.digest, presented):
                found = key.key_id
        return found


def reload_on_sighup(store: KeyStore) -> Callable[[], None]:
    """Reload ``store`` on SIGHUP in the running event loop; returns the function that stops that. Where signals
    cannot be handled (not the main thread, no Unix signals) this does nothing."""
    sighup = getattr(signal, "SIGHUP", None)
    if sighup is None:
        return lambda: None
    loop = asyncio.get_running_loop()
    try:
        loop.add_signal_handler(sighup, store.reload)
    except (ValueError, RuntimeError, NotImplementedError):  # not the main thread (e.g. an in-process test client)
        log.debug("SIGHUP cannot reload the API keys here; they still reload when the file changes")
        return lambda: None

    def remove() -> None:
        with contextlib.suppress(Exception):
            loop.remove_signal_handler(sighup)

    return remove


def bearer_token(scope) -> bytes | None:
    """The token of the ``Authorization: Bearer <token>`` header, or None when there is no such header."""
    for name, value in scope.get("headers", ()):
        if name == b"authorization":
            scheme, _, token = value.strip().partition(b" ")
            if scheme.lower() == b"bearer" and token.strip():
                return token.strip()
            return None
    return None


def needs_key(path: str, settings: Settings) -> bool:
    """Whether a request for ``path`` needs an API key (when a keys file is set)."""
    if path in OPEN_PATHS:
        return False
    if path == "/metrics":
        return not settings.metrics_public
    if path.startswith(DOCS_PREFIXES):
        return not settings.docs_public
    return True


class AccessMiddleware:
    """Pure ASGI middleware: 401 for a request without a valid API key where one is needed, before the body is read.
    Sets ``scope["state"]["key_id"]`` (``-`` for none). With ``store`` None every request passes."""

    def __init__(self, app, store: KeyStore | None, settings: Settings) -> None:
        self.app = app
        self.store = store
        self.settings = settings

    async def __call__(self, scope, receive, send):
        if scope["type"] == "lifespan":
            stop = reload_on_sighup(self.store) if self.store is not None else (lambda: None)
            try:
                await self.app(scope, receive, send)
            finally:
                stop()
            return
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        state = scope.setdefault("state", {})
        state["key_id"] = ANONYMOUS
        if self.store is not None and needs_key(scope.get("path", ""), self.settings):
            token = bearer_token(scope)
            key_id = self.store.authenticate(token) if token is not None else None
            if key_id is None:
                await self._refuse(token is not None, scope, receive, send)
                return
            state["key_id"] = key_id
        await self.app(scope, receive, send)

    @staticmethod
    async def _refuse(token_sent: bool, scope, receive, send) -> None:
        if token_sent:
            detail = "invalid or revoked API key"
            challenge = 'Bearer error="invalid_token"'
        else:
            detail = "this path needs an API key: send 'Authorization: Bearer <token>'"
            challenge = "Bearer"
        if scope["type"] == "websocket":
            await send({"type": "websocket.close", "code": 1008})
            return
        await error_response(401, detail, {"WWW-Authenticate": challenge})(scope, receive, send)


def is_loopback(host: str) -> bool:
    """Whether ``host`` is a loopback address or ``localhost`` (only this machine can connect)."""
    if host.lower() in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_startup(settings: Settings) -> None:
    """The access settings' start-up checks, before the model loads: the keys file parses, and without one the
    service binds to loopback only unless ``allow_unauthenticated``.

    Raises:
        AccessConfigError: with a message that says what to do.
    """
    if settings.api_keys_file:
        read_keys(settings.api_keys_file)
        return
    if is_loopback(settings.host) or settings.allow_unauthenticated:
        return
    raise AccessConfigError(
        f"refusing to serve without API keys on {settings.host}, which is not a loopback address: anyone who can "
        "reach it could use the service. Either give an API keys file (--api-keys-file FILE or "
        "GLFEAT_API_KEYS_FILE=FILE; create keys with `glfeat keys add KEY_ID --file FILE`), or accept open access "
        "with --allow-unauthenticated (GLFEAT_ALLOW_UNAUTHENTICATED=1)"
    )


def add_openapi_security(app, settings: Settings) -> None:
    """Declare the bearer token in the OpenAPI document (so that the docs' "Authorize" button works), with the open
    paths marked as needing none."""
    build = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = build()
        schema.setdefault("components", {})["securitySchemes"] = {
            "apiKey": {"type": "http", "scheme": "bearer", "description": "an API key's token (glfeat keys add)"}
        }
        schema["security"] = [{"apiKey": []}]
        for path, operations in schema.get("paths", {}).items():
            if not needs_key(path, settings):
                for operation in operations.values():
                    operation["security"] = []
        app.openapi_schema = schema
        return schema

    app.openapi = openapi
