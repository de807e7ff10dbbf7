"""``POST /extract/batch`` answers per image: one result or one error per item, in request order, over the real app
(TestClient); what concerns the whole request stays a request error."""

from __future__ import annotations

import struct
import zlib
from concurrent.futures import ThreadPoolExecutor

import msgpack
import pytest

from glfeat_contract import wire
from glfeat_service import Settings

from .conftest import WAIT_S, Gate, assert_same_features, encode, make_image, sample, seeded_model, serve
from .test_wire import _result

MSGPACK = {"content-type": wire.MSGPACK}
JSON = {"content-type": wire.MSGPACK, "accept": wire.JSON}
PNG = {"content-type": "image/png"}


@pytest.fixture(scope="module")
def client(model):
    with serve(Settings(max_delay_ms=2.0, max_batch_images=4, max_pixels=200_000), model=model) as c:
        yield c


@pytest.fixture(scope="module")
def pngs():
    return [encode(make_image(120, 90, 30)), encode(make_image(100, 80, 31)), encode(make_image(90, 70, 32))]


def _bomb(width: int, height: int) -> bytes:
    """A PNG whose header claims ``width`` x ``height`` pixels (over ``max_pixels``)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(b"IEND", b"")
    )


def _single(client, data: bytes) -> tuple[int, object]:
    r = client.post("/extract?max_keypoints=200", content=data, headers=PNG)
    return r.status_code, wire.decode_extract(r.content) if r.status_code == 200 else r.json()["detail"]


@pytest.mark.parametrize("headers", [MSGPACK, JSON], ids=["msgpack", "json"])
def test_one_bad_image_fails_only_its_item(client, pngs, headers):
    body = wire.encode_images([pngs[0], b"\xff\xd8\xff\xe0 not really a jpeg", pngs[1], pngs[2]])
    r = client.post("/extract/batch?max_keypoints=200", content=body, headers=headers)
    assert r.status_code == 200, r.text
    fmt = wire.JSON if "accept" in headers else wire.MSGPACK
    items = wire.decode_batch(r.content, fmt)
    assert len(items) == 4
    bad = items[1]
    assert isinstance(bad, wire.ItemError) and bad.status == 400 and bad.index == 1
    assert "decode" in bad.detail.lower() or "jpeg" in bad.detail.lower(), bad.detail
    status, detail = _single(client, b"\xff\xd8\xff\xe0 not really a jpeg")
    assert status == 400 and detail == bad.detail  # the answer the image alone gets
    for i in (0, 2, 3):
        assert isinstance(items[i], wire.ExtractResult)
        status, alone = _single(client, pngs[[0, None, 1, 2][i]])
        assert status == 200
        assert_same_features(items[i], alone)
    # code that reads the features of every item is told which one failed and why
    with pytest.raises(AttributeError, match=r"batch item 1 failed with 400"):
        _ = [item.keypoints for item in items]


def test_every_item_failing_is_still_200_with_their_statuses(client):
    gif = b"GIF89a\x01\x00\x01\x00\x00\x00\x00;"
    body = wire.encode_images([b"junk", gif, _bomb(1000, 1000)])
    r = client.post("/extract/batch", content=body, headers=MSGPACK)
    assert r.status_code == 200, r.text
    items = wire.decode_batch(r.content)
    assert all(isinstance(i, wire.ItemError) for i in items)
    assert [(i.index, i.status) for i in items] == [(0, 400), (1, 415), (2, 413)]
    assert [i.status for i in items] == [_single(client, d)[0] for d in (b"junk", gif, _bomb(1000, 1000))]
    assert "200000" in items[2].detail or "max_pixels" in items[2].detail
    # the raw shape on the wire
    raw = msgpack.unpackb(r.content)
    assert raw["wire_version"] == wire.WIRE_VERSION
    assert raw["results"][0] == {"error": {"status": 400, "detail": items[0].detail}}


def test_multipart_batch_with_a_bad_part(client, pngs):
    files = [("a", ("a.png", pngs[0], "image/png")), ("b", ("b.png", b"\x89PNG\r\n\x1a\n broken", "image/png"))]
    r = client.post("/extract/batch", files=files)
    assert r.status_code == 200, r.text
    good, bad = wire.decode_batch(r.content)
    assert isinstance(good, wire.ExtractResult) and isinstance(bad, wire.ItemError) and bad.status == 400


def test_item_errors_are_counted(client, pngs):
    before = client.get("/metrics").text
    body = wire.encode_images([pngs[0], b"junk", b"junk"])
    assert client.post("/extract/batch", content=body, headers=MSGPACK).status_code == 200
    after = client.get("/metrics").text
    labels = {"endpoint": "/extract/batch", "status": "400"}
    assert (
        sample(after, "glfeat_item_errors_total", **labels) - sample(before, "glfeat_item_errors_total", **labels) == 2
    )


@pytest.mark.parametrize(
    ("body", "headers", "status"),
    [
        (b"\xc1\xc1", MSGPACK, 400),  # unreadable body
        (msgpack.packb([]), MSGPACK, 422),  # no image
        (msgpack.packb([1, 2]), MSGPACK, 422),  # not a list of images
        (wire.encode_images([b"x"] * 5), MSGPACK, 413),  # more than max_batch_images
        (b"\x90", {"content-type": "text/csv"}, 415),
    ],
    ids=["garbage", "empty", "ints", "too-many", "type"],
)
def test_request_level_problems_stay_request_errors(client, body, headers, status):
    r = client.post("/extract/batch", content=body, headers=headers)
    assert r.status_code == status and r.json()["status"] == status and "results" not in r.json()


def test_bad_query_stays_a_request_error(client, pngs):
    r = client.post("/extract/batch?max_keypoints=-1", content=wire.encode_images([pngs[0], b"junk"]), headers=MSGPACK)
    assert r.status_code == 422


def test_items_past_the_deadline_are_504_items():
    model = seeded_model()
    gate = Gate(model)
    settings = Settings(max_delay_ms=0.0, max_batch_size=1, request_timeout_s=0.3, warmup=False)
    try:
        with serve(settings, model=model) as client, ThreadPoolExecutor(1) as pool:
            png = encode(make_image(96, 64))
            held = pool.submit(client.post, "/extract", content=png, headers=PNG)  # holds the inference thread
            assert gate.entered.wait(WAIT_S)
            r = client.post("/extract/batch", content=wire.encode_images([png, b"junk"]), headers=MSGPACK)
            assert r.status_code == 200, r.text
            late, bad = wire.decode_batch(r.content)
            assert isinstance(late, wire.ItemError) and late.status == 504 and "deadline" in late.detail
            assert isinstance(bad, wire.ItemError) and bad.status == 400
            gate.open()
            held.result(WAIT_S)
    finally:
        gate.remove()


def test_wire_round_trip_of_mixed_items():
    items = [_result(3), wire.ItemError(415, "GIF is not supported"), _result(0)]
    for fmt in wire.FORMATS:
        back = wire.decode_batch(wire.encode_batch(items, fmt), fmt)
        assert isinstance(back[0], wire.ExtractResult) and len(back[0].keypoints) == 3
        assert back[1] == wire.ItemError(415, "GIF is not supported", 1)
        assert isinstance(back[2], wire.ExtractResult)
    bad = wire.dumps({"wire_version": 1, "results": [{"error": {"status": 200, "detail": "x"}}]})
    with pytest.raises(wire.WireError, match="error status"):
        wire.decode_batch(bad)
