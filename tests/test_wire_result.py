"""``glfeat.in_process.wire_result``, the last step of the service and of the in-process extractor: descriptors
in the requested wire dtype, float16 cast exactly as numpy casts it."""

from __future__ import annotations

import numpy as np
import pytest

from glfeat.features import Features
from glfeat.in_process import to_float16, wire_result


def _bits(a: np.ndarray) -> np.ndarray:
    """float16 values as their bit patterns, every NaN as one pattern (payloads may differ)."""
    return np.where(np.isnan(a), np.uint16(0x7E00), a.view(np.uint16))


def test_to_float16_equals_numpy_bit_for_bit():
    sweep = np.arange(0, 2**32, 4099, dtype=np.uint64).astype(np.uint32).view(np.float32)  # every exponent, both signs
    edges = np.array([65504, 65519.99, 65520, 6.1e-5, 5.96e-8, 2.98e-8, 2.99e-8, -0.0, np.inf, -np.inf], np.float32)
    values = np.concatenate([sweep, edges])
    with np.errstate(over="ignore"):
        expected = values.astype(np.float16)
    got = to_float16(values)
    assert got.dtype == np.float16 and got.shape == values.shape
    np.testing.assert_array_equal(_bits(got), _bits(expected))


def test_to_float16_takes_any_layout_and_leaves_its_input_alone():
    rng = np.random.default_rng(0)
    base = rng.standard_normal((64, 256)).astype(np.float32)
    strided = base[:, ::2]  # not contiguous
    frozen = base[:32].copy()
    frozen.flags.writeable = False
    doubles = base.astype(np.float64)
    for array in (strided, frozen, doubles):
        before = array.copy()
        np.testing.assert_array_equal(to_float16(array), array.astype(np.float16))
        np.testing.assert_array_equal(array, before)


@pytest.mark.parametrize("dtype", [None, "float32", "float16"])
def test_wire_result_descriptors_in_the_requested_dtype(dtype):
    rng = np.random.default_rng(1)
    descriptors = rng.standard_normal((100, 128)).astype(np.float32)
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    features = Features(
        keypoints=rng.uniform(0, 100, (100, 2)).astype(np.float32),
        scores=rng.uniform(0, 1, 100).astype(np.float32),
        descriptors=descriptors,
        image_size=(120, 100),
    )
    result = wire_result(features, dtype, {"name": "test"})
    want = np.float16 if dtype == "float16" else np.float32
    assert result.descriptors.dtype == want
    np.testing.assert_array_equal(result.descriptors, descriptors.astype(want))
    assert result.keypoints.dtype == result.scores.dtype == np.float32
    assert result.image_size == (120, 100)
