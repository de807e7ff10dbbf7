"""Which compute precision ``precision="auto"`` means on a device.

* CUDA: float16 (tensor cores on every card the product supports);
* CPU with native bfloat16 arithmetic (AMX tiles or AVX512-BF16, detected at run time): bfloat16, which runs the
  fused encoder about twice as fast as float32;
* any other CPU: float32 (emulated bfloat16 would be slower than float32).

``float32`` stays the exact reference; the accuracy of ``auto`` against it is measured in ``docs/precision.md``.
"""

from __future__ import annotations

import functools

import torch

from .config import PRECISIONS


@functools.cache
def cpu_has_native_bfloat16() -> bool:
    """Whether this CPU computes bfloat16 natively (AMX or AVX512-BF16), as torch's CPU capability checks see it."""
    checks = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    return any(bool(getattr(torch.cpu, name, lambda: False)()) for name in checks)


def resolve(precision: str, device: torch.device | str) -> str:
    """The concrete precision (``float32``, ``float16`` or ``bfloat16``) that ``precision`` runs at on ``device``.

    Raises:
        ValueError: an unknown precision, or float16 on a device other than CUDA.
    """
    kind = torch.device(device).type
    if precision == "auto":
        if kind == "cuda":
            return "float16"
        return "bfloat16" if kind == "cpu" and cpu_has_native_bfloat16() else "float32"
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "float16" and kind != "cuda":
        raise ValueError("precision float16 needs a CUDA device; use bfloat16 (or auto) on CPU")
    return precision
