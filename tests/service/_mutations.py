"""Mutated request bodies for the fuzz tests and ``bench/fuzz_bodies.py``: JPEG/PNG byte mutations and msgpack /
JSON feature-set structures, drawn from a ``random.Random`` (deterministic for a seed)."""

from __future__ import annotations

import json
import math
import random

import msgpack
import numpy as np

CONTENT_TYPES = ["image/jpeg", "image/png", "application/octet-stream", "image/webp", "image/tiff", "image/bmp",
                 "image/gif", "text/plain", "", "image/jpeg; x=1", "IMAGE/PNG", "multipart/form-data"]  # fmt: skip
HUGE = [2**31, 2**32, 2**63 - 1, 2**64 - 1, -1, -(2**63), 10**30, 2**64]
FLOATS = [float("nan"), float("inf"), -float("inf"), 3e38, -3e38, 1e300, 0.0, 1e-45]


def mutate_image(rng: random.Random, data: bytes) -> bytes:
    """One to four mutations: bit flips, truncation, byte runs, header edits, chunk duplication."""
    b = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        op = rng.randrange(6)
        if op == 0 and b:
            for _ in range(rng.randint(1, 16)):
                b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        elif op == 1 and b:
            del b[rng.randrange(len(b)) :]
        elif op == 2 and b:
            i = rng.randrange(min(len(b), 64))  # the header: dimensions, markers, chunk lengths
            b[i : i + 4] = rng.choice([b"\xff\xff\xff\xff", b"\x00\x00\x00\x00", b"\x7f\xff\x00\x01", b"\xff\xd9"])
        elif op == 3 and b:
            i = rng.randrange(len(b))
            b[i:i] = bytes([rng.randrange(256)]) * rng.randint(1, 300)
        elif op == 4 and b:
            i, j = sorted(rng.randrange(len(b)) for _ in range(2))
            b[j:j] = b[i:j][:2000]
        else:
            b = bytearray(rng.randbytes(rng.randint(0, 64))) + b[rng.randint(0, 16) :]
    return bytes(b)


def _value(rng: random.Random, depth: int = 0):
    kind = rng.randrange(9 if depth < 3 else 6)
    if kind == 0:
        return rng.choice(HUGE)
    if kind == 1:
        return rng.choice(FLOATS)
    if kind == 2:
        return rng.randint(-3, 10)
    if kind == 3:
        return rng.choice(["<f4", "<f2", "<f8", "<i8", "|b1", "|u1", "<U8", "", "x" * 300])
    if kind == 4:
        return None
    if kind == 5:
        return rng.choice([True, False])
    if kind == 6:
        return [_value(rng, depth + 1) for _ in range(rng.randint(0, 4))]
    if kind == 7:
        return {rng.choice(["dtype", "shape", "data", "a"]): _value(rng, depth + 1) for _ in range(rng.randint(0, 3))}
    return [[_value(rng, depth + 2) for _ in range(2)] for _ in range(rng.randint(0, 3))]


def _array(rng: random.Random, n: int, d: int, binary: bool) -> dict:
    dtype = rng.choice(["<f4", "<f4", "<f2", "<f8", "<i8", "|b1"])
    a = np.random.default_rng(rng.randrange(2**32)).normal(size=(n, d))
    if d > 1 and rng.random() < 0.6:
        a /= np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-9)
    if rng.random() < 0.2 and a.size:
        a.flat[rng.randrange(a.size)] = rng.choice(FLOATS)
    if rng.random() < 0.15:
        a[:] = 0
    with np.errstate(all="ignore"):
        arr = a.astype(dtype)
    shape = list(arr.shape)
    if rng.random() < 0.15:
        shape[rng.randrange(len(shape))] = rng.choice([*HUGE, 0, n + 1])
    data = arr.tobytes() if binary else [[(x if math.isfinite(x) else 0.0) for x in row] for row in arr.tolist()]
    if binary and rng.random() < 0.1:
        data = data[: rng.randrange(len(data) + 1)]
    return {"dtype": dtype, "shape": shape, "data": data}


def feature_set(rng: random.Random, binary: bool) -> dict:
    n = rng.choice([0, 1, 3, 12])
    d = rng.choice([0, 1, 8, 128])
    f = {"keypoints": _array(rng, n, 2, binary), "descriptors": _array(rng, n, d, binary)}
    if rng.random() < 0.5:
        f["scores"] = _array(rng, n, 1, binary) if rng.random() < 0.2 else {"dtype": "<f4", "shape": [n], "data": (
            np.ones(n, np.float32).tobytes() if binary else [1.0] * n)}  # fmt: skip
    if rng.random() < 0.6:
        f["image_size"] = rng.choice([[96, 64], [rng.choice(HUGE), 1], [1.5, 2], [1], "x", [True, 3], None])
    if rng.random() < 0.2:
        f["wire_version"] = rng.choice([1, 2, 2**63 - 1, "1", None])
    for _ in range(rng.choice([0, 0, 0, 1, 2])):  # structural damage
        key = rng.choice(["keypoints", "descriptors", "scores", "model", "timings", "extra"])
        f[key] = _value(rng)
    return f


def match_body(rng: random.Random, fmt: str) -> bytes:
    """A ``/match`` feature-set body in msgpack or JSON, mostly well-formed, often subtly wrong."""
    binary = fmt == "msgpack"
    if rng.random() < 0.1:
        obj = _value(rng)
    else:
        obj = {"features0": feature_set(rng, binary), "features1": feature_set(rng, binary)}
        if rng.random() < 0.1:
            obj[rng.choice(["features2", "x"])] = _value(rng)
    if binary:
        try:
            return msgpack.packb(obj, use_bin_type=True)
        except (OverflowError, ValueError, TypeError):
            return msgpack.packb({"features0": None, "features1": None})
    text = json.dumps(obj, allow_nan=True)
    if rng.random() < 0.1:
        text = text.replace("0.0", "1e400", 1)
    return text.encode()
