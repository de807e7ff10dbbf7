"""Image quotas per API key (``rate_limit``, e.g. ``600/minute;50/second``: a sustained rate and a burst).

Quotas count images, not requests: ``/extract`` costs 1, ``/extract/batch`` the number of images it holds,
``/match`` 2 with two images and 1 with two feature sets. Each key id has its own allowance; callers without a key
(no keys file) share the one of ``-``. A request is charged once its body is read and its image count known, before
any inference, and only when every limit lets it through: a refused request costs nothing.

Strategy: the ``limits`` library's **moving window** on in-memory storage (one process; several replicas each count
their own). A moving window counts the images of the last window length at every instant, so a caller never gets
twice the allowance across a window boundary as with fixed windows; the price is one timestamp per image kept for a
window, bounded by the limit's amount per key. ``Retry-After`` is then exact: the whole seconds until enough of the
images in the window have aged out for this request's cost.

Over quota: 429 with ``Retry-After`` and the documented error body naming the limit, counted in
``glfeat_quota_rejections_total{key_id}``. A request that costs more than a limit's whole amount can never pass:
413, saying to send fewer images per request.
"""

from __future__ import annotations

import math
import time

import limits
from limits.storage import MemoryStorage
from limits.strategies import MovingWindowRateLimiter

from .auth import ANONYMOUS, AccessConfigError
from .errors import ServiceError


def parse_rate_limit(text: str | None) -> list[limits.RateLimitItem]:
    """The limits of a ``rate_limit`` setting (none for None or blank). Raises :class:`AccessConfigError`."""
    if text is None or not text.strip():
        return []
    try:
        return limits.parse_many(text)
    except ValueError as err:
        raise AccessConfigError(
            f"invalid rate_limit {text!r} ({err}); write e.g. '600/minute;50/second' or '3 per 2 seconds'"
        ) from None


def describe(item: limits.RateLimitItem) -> str:
    """``600 images per minute``, ``3 images per 2 seconds``."""
    unit = item.GRANULARITY.name
    period = unit if item.multiples == 1 else f"{item.multiples} {unit}s"
    return f"{item.amount} images per {period}"


class Quota:
    """The image allowance of each key id; :meth:`charge` does nothing when no limit is set."""

    def __init__(self, rate_limit: str | None, metrics=None) -> None:
        self.items = parse_rate_limit(rate_limit)
        self.metrics = metrics
        self.storage = MemoryStorage() if self.items else None
        self.limiter = MovingWindowRateLimiter(self.storage) if self.items else None

    @property
    def enabled(self) -> bool:
        return bool(self.items)

    def charge(self, request, images: int) -> None:
        """Charge ``images`` to the request's key id (``request.state.key_id``), or raise without charging.

        Runs on the event loop thread, so checking every limit and then charging them is one step for other requests.

        Raises:
            ServiceError: 429 (``Retry-After``) over quota; 413 when ``images`` exceeds a limit's whole amount.
        """
        if not self.items or images <= 0:
            return
        key_id = getattr(request.state, "key_id", ANONYMOUS) or ANONYMOUS
        who = "anonymous callers" if key_id == ANONYMOUS else f"API key {key_id!r}"
        for item in self.items:
            if images > item.amount:
                self._rejected(key_id)
                raise ServiceError(
                    413,
                    f"this request holds {images} images and the quota of {who} is {describe(item)}: "
                    f"send at most {item.amount} per request",
                )
        over = [item for item in self.items if not self.limiter.test(item, key_id, cost=images)]
        if over:
            waits = {item: self._wait_s(item, key_id, images) for item in over}
            item = max(over, key=waits.__getitem__)
            retry_after = max(1, math.ceil(waits[item]))
            self._rejected(key_id)
            raise ServiceError(
                429,
                f"quota exceeded for {who}: {describe(item)}; this request needs {images}, retry in {retry_after} s",
                {"Retry-After": str(retry_after)},
            )
        for item in self.items:
            self.limiter.hit(item, key_id, cost=images)

    def _rejected(self, key_id: str) -> None:
        if self.metrics is not None:
            self.metrics.quota_rejections.labels(key_id).inc()

    def _wait_s(self, item: limits.RateLimitItem, key_id: str, cost: int) -> float:
        """Seconds until ``item`` lets ``cost`` more images of ``key_id`` through."""
        key = item.key_for(key_id)
        expiry = item.get_expiry()
        events = getattr(self.storage, "events", None)
        if isinstance(events, dict):  # newest first; the request fits once the entry at amount - cost left the window
            with self.storage.locks[key]:
                entries = events.get(key, [])
                index = item.amount - cost
                return entries[index].atime + expiry - time.time() if index < len(entries) else 0.0
        reset, _ = self.limiter.get_window_stats(item, key_id)  # when the oldest image leaves the window
        return reset - time.time()
