"""The wire format module shared by the server and the client."""

from __future__ import annotations

import json
import subprocess
import sys

import msgpack
import numpy as np
import pytest

from glfeat_contract import wire


@pytest.mark.parametrize("fmt", wire.FORMATS)
@pytest.mark.parametrize("code", sorted(wire.DTYPES))
def test_array_round_trip(code, fmt):
    rng = np.random.default_rng(0)
    a = (rng.random((5, 3)) * 100).astype(wire.DTYPES[code])
    obj = wire.encode_array(a, fmt)
    assert obj["dtype"] == code and obj["shape"] == [5, 3]
    back = wire.decode_array(wire.loads(wire.dumps(obj, fmt), fmt))
    assert back.dtype == a.dtype and back.shape == a.shape
    np.testing.assert_array_equal(back, a)


def test_msgpack_arrays_are_raw_little_endian_bytes():
    a = np.arange(6, dtype=">f4").reshape(3, 2)  # big-endian input is sent little-endian
    obj = msgpack.unpackb(wire.dumps({"a": wire.encode_array(a)}), raw=False)["a"]
    assert obj == {"dtype": "<f4", "shape": [3, 2], "data": np.arange(6, dtype="<f4").tobytes()}


def test_empty_arrays_keep_their_shape():
    for fmt in wire.FORMATS:
        a = np.zeros((0, 128), np.float16)
        back = wire.decode_array(wire.loads(wire.dumps(wire.encode_array(a, fmt), fmt), fmt))
        assert back.shape == (0, 128) and back.dtype == np.float16


@pytest.mark.parametrize(
    "obj",
    [
        {"dtype": "<f4", "shape": [2, 2], "data": b"\x00" * 15},  # byte count
        {"dtype": ">f4", "shape": [1], "data": b"\x00" * 4},  # big-endian dtype
        {"dtype": "<U4", "shape": [1], "data": b"\x00" * 16},  # not a numeric dtype
        {"dtype": "<f4", "shape": [-1], "data": b""},  # negative dimension
        {"dtype": "<f4", "shape": [1, 1, 1, 1, 1], "data": b"\x00" * 4},  # too many dimensions
        {"dtype": "<f4", "shape": [2], "data": [1.0, 2.0], "extra": 1},  # unknown key
        {"dtype": "<f4", "shape": [3], "data": [1.0, 2.0]},  # list length
        {"dtype": "<f4", "shape": [2], "data": ["a", "b"]},  # not numbers
        {"dtype": "<f4", "shape": [2], "data": 7},  # neither bytes nor list
        [1, 2, 3],
    ],
)
def test_malformed_arrays_raise_wire_error(obj):
    with pytest.raises(wire.WireError):
        wire.decode_array(obj)


def _result(n=7, dim=128, desc_dtype=np.float32):
    rng = np.random.default_rng(1)
    desc = rng.normal(size=(n, dim)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    return wire.ExtractResult(
        keypoints=rng.random((n, 2)).astype(np.float32) * 100,
        scores=rng.random(n).astype(np.float32),
        descriptors=desc.astype(desc_dtype),
        image_size=(640, 480),
        model={"name": "glfeat", "weights": "random", "version": "0.1.0"},
        timings={"decode_ms": 1.0, "queue_ms": 2.0, "inference_ms": 3.0, "total_ms": 7.0},
    )


@pytest.mark.parametrize("fmt", wire.FORMATS)
@pytest.mark.parametrize("desc_dtype", [np.float32, np.float16])
def test_extract_and_batch_round_trip(fmt, desc_dtype):
    r = _result(desc_dtype=desc_dtype)
    back = wire.decode_extract(wire.encode_extract(r, fmt), fmt)
    for name in ("keypoints", "scores", "descriptors"):
        np.testing.assert_array_equal(getattr(back, name), getattr(r, name))
        assert getattr(back, name).dtype == getattr(r, name).dtype
    assert back.image_size == (640, 480) and back.model == r.model and back.timings == r.timings
    batch = wire.decode_batch(wire.encode_batch([r, _result(0)], fmt), fmt)
    assert [len(b.keypoints) for b in batch] == [7, 0]


def test_top_level_keys_are_the_documented_ones():
    obj = msgpack.unpackb(wire.encode_extract(_result()), raw=False)
    assert set(obj) == {"wire_version", "keypoints", "scores", "descriptors", "image_size", "model", "timings"}
    assert obj["wire_version"] == wire.WIRE_VERSION
    j = json.loads(wire.encode_extract(_result(), wire.JSON))
    assert set(j) == set(obj) and j["keypoints"]["dtype"] == "<f4" and len(j["keypoints"]["data"]) == 7


@pytest.mark.parametrize("fmt", wire.FORMATS)
def test_match_round_trip(fmt):
    m = wire.MatchResult(
        keypoints0=np.ones((3, 2), np.float32),
        keypoints1=np.zeros((4, 2), np.float32),
        matches=np.array([[0, 1], [2, 3]], np.int64),
        match_scores=np.array([0.9, 0.8], np.float32),
        image_size0=(10, 20),
        image_size1=(30, 40),
        geometry="homography",
        model_matrix=np.eye(3),
        inliers=np.array([True, False]),
        model={"name": "glfeat"},
        timings={"total_ms": 1.0},
    )
    back = wire.decode_match(wire.encode_match(m, fmt), fmt)
    np.testing.assert_array_equal(back.matches, m.matches)
    np.testing.assert_array_equal(back.inliers, m.inliers)
    np.testing.assert_array_equal(back.model_matrix, m.model_matrix)
    assert back.inliers.dtype == bool and back.matches.dtype == np.int64 and back.geometry == "homography"
    assert back.image_size0 == (10, 20) and back.image_size1 == (30, 40)
    # no verification: nil on the wire
    m.geometry, m.model_matrix, m.inliers = None, None, None
    back = wire.decode_match(wire.encode_match(m, fmt), fmt)
    assert back.geometry is None and back.model_matrix is None and back.inliers is None


@pytest.mark.parametrize("fmt", wire.FORMATS)
def test_match_request_round_trip(fmt):
    a, b = _result(5), _result(9)
    f0, f1 = wire.decode_match_request(wire.encode_match_request(a, b, fmt), fmt)
    np.testing.assert_array_equal(f0.descriptors, a.descriptors)
    assert len(f1.keypoints) == 9


def test_match_request_needs_consistent_feature_sets():
    bad = {"keypoints": wire.encode_array(np.zeros((3, 2), np.float32)),
           "descriptors": wire.encode_array(np.zeros((4, 128), np.float32))}  # fmt: skip
    body = wire.dumps({"features0": bad, "features1": bad})
    with pytest.raises(wire.WireError, match="descriptors"):
        wire.decode_match_request(body)
    with pytest.raises(wire.WireError, match="features0 and features1"):
        wire.decode_match_request(wire.dumps({"features0": bad}))


def test_images_request_round_trip_and_errors():
    assert wire.decode_images(wire.encode_images([b"ab", b"c"])) == [b"ab", b"c"]
    assert wire.decode_images(msgpack.packb({"images": [b"x"]})) == [b"x"]
    with pytest.raises(wire.WireError):
        wire.decode_images(msgpack.packb(["not bytes"]))


def test_malformed_bodies():
    with pytest.raises(wire.MalformedBody):
        wire.loads(b"\xc1\xc1", wire.MSGPACK)  # 0xc1 is never valid msgpack
    with pytest.raises(wire.MalformedBody):
        wire.loads(b"{", wire.JSON)
    with pytest.raises(wire.MalformedBody):
        wire.loads(b'{"a": NaN}', wire.JSON)
    with pytest.raises(wire.WireError, match="wire_version"):
        wire.extract_from_obj({"wire_version": 99})


@pytest.mark.parametrize(
    ("accept", "fmt"),
    [
        (None, wire.MSGPACK),
        ("*/*", wire.MSGPACK),
        ("application/json", wire.JSON),
        ("application/msgpack", wire.MSGPACK),
        ("application/json;q=0.5, application/msgpack", wire.MSGPACK),
        ("application/msgpack;q=0.1, application/json", wire.JSON),
        ("text/html", wire.MSGPACK),
    ],
)
def test_choose_format(accept, fmt):
    assert wire.choose_format(accept) == fmt


def test_wire_module_does_not_import_torch():
    code = "import sys, glfeat_contract.wire; sys.exit(1 if 'torch' in sys.modules else 0)"
    assert subprocess.run([sys.executable, "-c", code], timeout=60).returncode == 0
