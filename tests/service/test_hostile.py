"""Hostile input against a real uvicorn process on 127.0.0.1 (``python -m glfeat_service``), over raw sockets and
httpx: malformed bodies for every endpoint, odd headers, query strings, methods and paths, and smuggling-style
framing. No answer is a 5xx; every error is the documented JSON body with its status; no body names an exception
class, an object, an address or a file path; and the server logs no traceback and counts no 5xx."""

from __future__ import annotations

import json
import os
import re
import socket
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import httpx
import msgpack
import numpy as np
import pytest

from glfeat_contract import wire
from glfeat_service.framing import PARSE_ERROR
from glfeat_service.openapi import Error

from .conftest import WAIT_S, ServiceProcess, encode, make_image, sample
from .test_uvicorn import stop

INTERNALS = re.compile(
    r"0x[0-9a-f]{6,}|\b[A-Z][A-Za-z]*(Error|Exception)\b:?|Traceback|/work/|site-packages|<_io|\.py\b|object at",
)
LIMITS = ("--max-bytes", "300000", "--max-pixels", "1000000", "--max-side", "2000", "--max-batch-images", "3",
          "--max-keypoints-limit", "500", "--max-match-features", "300")  # fmt: skip
PNG = {"content-type": "image/png"}
MSGPACK = {"content-type": wire.MSGPACK}
JSON = {"content-type": wire.JSON}


@dataclass
class Answer:
    status: int
    headers: dict[str, str]
    body: bytes


class Server(ServiceProcess):
    """The service with random weights and :data:`LIMITS`, ready, with a client of its own."""

    def __init__(self, folder: Path) -> None:
        super().__init__(folder, "--log-level", "warning", "--allow-random-weights", "--torch-threads", "1",
                         "--max-delay-ms", "1", *LIMITS)  # fmt: skip
        self.wait_ready()
        self.http = httpx.Client(base_url=self.url, timeout=WAIT_S)

    def raw(self, data: bytes, close_write: bool = False, timeout: float = 10.0) -> list[Answer]:
        """Send ``data`` on a new connection and read until the server closes it (or ``timeout``)."""
        received = b""
        with socket.create_connection(("127.0.0.1", self.port), timeout=timeout) as s:
            try:
                s.sendall(data)
                if close_write:
                    s.shutdown(socket.SHUT_WR)
                while chunk := s.recv(65536):
                    received += chunk
            except (ConnectionResetError, BrokenPipeError):
                pass  # the server answered and closed while the rest was still being sent
            except TimeoutError:
                pytest.fail(f"the server kept the connection open past {timeout} s; got {received[:300]!r}")
        return parse_answers(received)


def parse_answers(data: bytes) -> list[Answer]:
    """The HTTP/1.1 responses in ``data`` (Content-Length or chunked bodies; interim 1xx skipped)."""
    answers = []
    while data:
        head, sep, data = data.partition(b"\r\n\r\n")
        assert sep, f"incomplete response head: {head[:300]!r}"
        lines = head.decode("latin-1").split("\r\n")
        status = int(lines[0].split(" ", 2)[1])
        headers = {}
        for line in lines[1:]:
            name, _, value = line.partition(":")
            assert name.lower() not in headers, f"duplicate response header {name}"
            headers[name.lower()] = value.strip()
        if 100 <= status < 200:
            continue
        if "content-length" in headers:
            n = int(headers["content-length"])
            body, data = data[:n], data[n:]
        elif headers.get("transfer-encoding") == "chunked":
            body = b""
            while True:
                size_line, _, data = data.partition(b"\r\n")
                size = int(size_line.split(b";")[0], 16)
                body, data = body + data[:size], data[size + 2 :]
                if size == 0:
                    break
        else:
            body, data = data, b""
        answers.append(Answer(status, headers, body))
    return answers


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = Server(tmp_path_factory.mktemp("hostile"))
    try:
        yield s
    finally:
        s.http.close()
        stop(s.proc)


# ------------------------------------------------------------------------------------------------------ the inputs
PNG_BYTES = encode(make_image(96, 64))
JPEG_BYTES = encode(make_image(96, 64), ".jpg")
PAIR = {"image0": ("0.png", PNG_BYTES, "image/png"), "image1": ("1.png", PNG_BYTES, "image/png")}


def png_header(width: int, height: int) -> bytes:
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(b"IEND", b"")
    )


def features(n: int = 4, **over) -> dict:
    kp = {"dtype": "<f4", "shape": [n, 2], "data": np.arange(2 * n, dtype=float).reshape(n, 2).tolist()}
    de = {"dtype": "<f4", "shape": [n, 4], "data": np.eye(n, 4).tolist()}
    return {"keypoints": kp, "descriptors": de, **over}


def pair_json(f0: dict | None = None, f1: dict | None = None) -> bytes:
    return json.dumps({"features0": f0 or features(), "features1": f1 or features()}).encode()


def arr(shape: list, data, dtype: str = "<f4") -> dict:
    return {"dtype": dtype, "shape": shape, "data": data}


def raw_request(head: str, body: bytes = b"") -> bytes:
    return head.replace("\n", "\r\n").encode("latin-1") + body


# how each case is sent: "h" httpx (method, url, kwargs); "r" raw bytes on a socket; "w" the same, then the write
# side closed (a request cut off)
def call(method: str, url: str, **kwargs) -> tuple[str, tuple]:
    return "h", (method, url, kwargs)


def ex(body: bytes, ctype: str | bytes = "image/png", query: str = "", **headers) -> tuple[str, tuple]:
    return call("POST", "/extract" + query, content=body, headers={"content-type": ctype, **headers})


def batch(body: bytes, ctype: str = wire.MSGPACK) -> tuple[str, tuple]:
    return call("POST", "/extract/batch", content=body, headers={"content-type": ctype})


def match(body: bytes, ctype: str = wire.JSON) -> tuple[str, tuple]:
    return call("POST", "/match", content=body, headers={"content-type": ctype})


def raw(method: str, path: str, *lines: str, body: bytes = b"", cut: bool = False) -> tuple[str, bytes]:
    head = "\n".join([f"{method} {path} HTTP/1.1", "Host: t", "Connection: close", *lines]) + "\n\n"
    return ("w" if cut else "r"), raw_request(head, body)


def mp(*fields: str) -> dict:
    return {f: (f"{f}.png", PNG_BYTES, "image/png") for f in fields}


TE = "Transfer-Encoding: chunked"
CT = "Content-Type: image/png"
JPEG = "image/jpeg"
PNG_T = "image/png"
END = b"0\r\n\r\n"  # the last chunk
F = features
CASES: list[tuple[str, set[int], tuple]] = [
    # /extract: malformed images
    ("empty", {400}, ex(b"")),
    ("zero-bytes", {400}, ex(b"\x00" * 4096)),
    ("garbage", {400}, ex(os.urandom(5000), "application/octet-stream")),
    ("png-cut-100", {400}, ex(PNG_BYTES[:100])),
    ("png-cut-half", {400}, ex(PNG_BYTES[: len(PNG_BYTES) // 2])),
    ("png-signature", {400}, ex(PNG_BYTES[:8])),
    ("png-bad-crc", {400}, ex(PNG_BYTES[:29] + b"\x00" * 4 + PNG_BYTES[33:])),
    ("png-0x0", {400}, ex(png_header(0, 0))),
    ("png-bomb", {413}, ex(png_header(100_000, 100_000))),
    ("png-huge-side", {413}, ex(png_header(2**31 - 1, 1))),
    ("jpeg-cut-200", {400}, ex(JPEG_BYTES[:200], JPEG)),
    ("jpeg-cut-half", {200, 400}, ex(JPEG_BYTES[: len(JPEG_BYTES) // 2], JPEG)),
    ("jpeg-soi", {400}, ex(b"\xff\xd8\xff", JPEG)),
    ("bmp-garbage", {400}, ex(b"BM" + os.urandom(200), "image/bmp")),
    ("tiff-garbage", {400}, ex(b"II*\x00" + os.urandom(200), "image/tiff")),
    ("webp-garbage", {400}, ex(b"RIFF\x10\x00\x00\x00WEBPVP8 " + os.urandom(64), "image/webp")),
    ("gif", {415}, ex(b"GIF89a\x01\x00\x01\x00\x00\x00\x00;", "image/gif")),
    ("heif", {415}, ex(b"\x00\x00\x00\x18ftypheic" + b"\x00" * 32, "application/octet-stream")),
    ("html", {415}, ex(b"<html></html>", "text/html")),
    ("ctype-params", {200}, ex(PNG_BYTES, "image/png;;; charset=utf-8;x")),
    ("ctype-8k", {415}, ex(PNG_BYTES, "x/" + "y" * 8000)),
    ("ctype-unicode", {415}, ex(PNG_BYTES, "image/pñg".encode())),
    ("multipart-no-boundary", {400}, ex(b"--x\r\n", "multipart/form-data")),
    ("multipart-garbage", {400, 422}, ex(os.urandom(500), "multipart/form-data; boundary=zz")),
    ("multipart-text-field", {422}, call("POST", "/extract", data={"image": "text"}, files={"x": ("x", b"1", "a/b")})),
    ("multipart-cut-png", {400}, call("POST", "/extract", files={"image": ("a.png", PNG_BYTES[:60], "image/png")})),
    ("multipart-many-files", {400}, call("POST", "/extract", files=[("f", ("a", b"1", "a/b"))] * 10)),
    ("body-over-limit", {413}, ex(b"\x00" * 300_001)),
    ("chunked-over-limit", {413}, ex(b"\x00" * 50_000 for _ in range(8))),
    # /extract: query strings
    ("q-big-float", {422}, ex(PNG_BYTES, query="?max_keypoints=1e99")),
    ("q-big-int", {422}, ex(PNG_BYTES, query="?max_keypoints=" + "9" * 5000)),
    ("q-nan", {422}, ex(PNG_BYTES, query="?detection_threshold=nan")),
    ("q-inf", {422}, ex(PNG_BYTES, query="?detection_threshold=-inf")),
    ("q-scales-empty", {200, 422}, ex(PNG_BYTES, query="?scales=1,,,,")),
    ("q-scales-long", {422}, ex(PNG_BYTES, query="?scales=" + "1," * 3000)),
    ("q-preset-path", {422}, ex(PNG_BYTES, query="?preset=../../etc/passwd")),
    ("q-1000-unknown", {422}, ex(PNG_BYTES, query="?" + "&".join(f"p{i}=1" for i in range(1000)))),
    ("q-repeated", {200, 422}, ex(PNG_BYTES, query="?max_keypoints=10&max_keypoints=20")),
    ("q-500-repeated", {200, 422}, ex(PNG_BYTES, query="?" + "&".join(["nms_radius=2"] * 500))),
    ("q-unicode-name", {422}, ex(PNG_BYTES, query="?ключ=1")),
    ("q-nul", {422}, ex(PNG_BYTES, query="?max_keypoints=%00")),
    ("q-bad-percent", {400, 422}, raw("POST", "/extract?%zz=%", CT, "Content-Length: 0")),
    ("accept-garbage", {200}, ex(PNG_BYTES, accept="a/b;q=x;;,,*")),
    # /extract/batch
    ("batch-garbage", {400}, batch(b"\xc1\xc1")),
    ("batch-cut", {400}, batch(wire.encode_images([PNG_BYTES] * 2)[:-100])),
    ("batch-trailing", {400}, batch(wire.encode_images([PNG_BYTES]) + b"\x00")),
    ("batch-ints", {422}, batch(msgpack.packb([1, 2]))),
    ("batch-huge-int", {422}, batch(msgpack.packb(2**64 - 1))),
    ("batch-neg-int", {422}, batch(msgpack.packb(-(2**63)))),
    ("batch-map", {422}, batch(msgpack.packb({"images": "x"}))),
    ("batch-str", {422}, batch(msgpack.packb(["abc"]))),
    ("batch-ext", {422}, batch(msgpack.packb([msgpack.ExtType(5, b"x")]))),
    ("batch-deep", {400, 422}, batch(b"\x91" * 100_000 + b"\xc0")),
    ("batch-bin-4g", {400}, batch(b"\x91\xc6\xff\xff\xff\xff" + b"\x00" * 10)),
    ("batch-array-4g", {400}, batch(b"\xdd\xff\xff\xff\xff")),
    ("batch-too-many", {413}, batch(wire.encode_images([PNG_BYTES] * 4))),
    ("batch-one-cut", {200}, batch(wire.encode_images([PNG_BYTES, PNG_BYTES[:50]]))),  # an item error
    ("batch-empty", {422}, batch(msgpack.packb([]))),
    ("batch-json", {415}, batch(b"[]", wire.JSON)),
    ("batch-no-type", {415}, call("POST", "/extract/batch", content=b"\x90")),
    ("batch-multipart-empty", {400, 422}, batch(b"--zz--\r\n", "multipart/form-data; boundary=zz")),
    # /match: feature sets
    ("json-nan", {400}, match(b'{"features0": NaN, "features1": 1}')),
    ("json-infinity", {400}, match(pair_json().replace(b"0.0", b"Infinity", 1))),
    ("json-deep-lists", {400}, match(b"[" * 100_000 + b"]" * 100_000)),
    ("json-deep-maps", {400}, match(b'{"a":' * 30_000 + b"1" + b"}" * 30_000)),
    ("json-5000-digits", {400}, match(b'{"features0": ' + b"9" * 5000 + b"}")),
    ("json-bad-utf8", {400}, match(b'{"features0": "\xff\xfe"}')),
    ("json-top-list", {422}, match(b"[1, 2]")),
    ("json-wrong-types", {422}, match(b'{"features0": "x", "features1": []}')),
    ("json-huge-size", {422}, match(pair_json(F(image_size=[10**30, 1])))),
    ("json-huge-shape", {422}, match(pair_json(F(keypoints=arr([10**30, 2], [[1, 2]]))))),
    ("json-huge-value", {422}, match(pair_json(F(keypoints=arr([1, 2], [[10**400, 1]]))))),
    ("json-1e400", {422}, match(pair_json(F(1)).replace(b"0.0", b"1e400", 1))),
    ("json-strings", {422}, match(pair_json(F(keypoints=arr([1, 2], [["a", "b"]]))))),
    ("json-ragged", {422}, match(pair_json(F(keypoints=arr([2, 2], [[1], [1, 2, 3]]))))),
    ("json-dtype", {422}, match(pair_json(F(keypoints=arr([1, 2], [[1, 2]], "<U8"))))),
    ("json-neg-shape", {422}, match(pair_json(F(keypoints=arr([-1, 2], []))))),
    ("json-dim-mismatch", {422}, match(pair_json(F(), F(descriptors=arr([4, 8], np.eye(4, 8).tolist()))))),
    ("json-wire-version", {422}, match(pair_json(F(wire_version=10**30)))),
    ("json-too-many", {413}, match(pair_json(F(301)))),
    ("json-ok", {200}, call("POST", "/match", content=pair_json(), headers={"content-type": wire.JSON})),
    ("msgpack-int-keys", {400}, match(msgpack.packb({1: 2}), wire.MSGPACK)),
    ("msgpack-huge-shape", {422},
     match(msgpack.packb({"features0": F(keypoints=arr([2**64 - 1, 2], b"")), "features1": F()}), wire.MSGPACK)),
    ("msgpack-bytes-short", {422},
     match(msgpack.packb({"features0": F(keypoints=arr([4, 2], b"\x00" * 7)), "features1": F()}), wire.MSGPACK)),
    ("msgpack-bool-keypoints", {422},
     match(msgpack.packb({"features0": F(keypoints=arr([4, 2], b"\x01" * 8, "|b1")), "features1": F()}), wire.MSGPACK)),
    ("match-one-image", {422}, call("POST", "/match", files=mp("image0"))),
    ("match-garbage-image", {400}, call("POST", "/match", files={**mp("image1"), "image0": ("a", b"junk", PNG_T)})),
    ("match-cut-images", {400},
     call("POST", "/match", files={"image0": ("a", PNG_BYTES[:90], PNG_T), "image1": ("b", JPEG_BYTES[:90], JPEG)})),
    ("match-text", {415}, match(b"hi", "text/plain")),
    ("match-bad-params", {422}, call("POST", "/match?ratio=abc&geometry=../x", files=mp("image0", "image1"))),
    # the endpoints without a body
    ("get-unknown-param", {422}, call("GET", "/healthz?x=1")),
    ("get-100-repeated", {422}, call("GET", "/info?" + "&".join(["x=1"] * 100))),
    ("get-bad-byte-param", {422}, call("GET", "/metrics?%ff=1")),
    ("get-with-body", {200}, raw("GET", "/readyz", "Content-Length: 5", body=b"hello")),
    # methods
    ("get-extract", {405}, call("GET", "/extract")),
    ("put-match", {405}, call("PUT", "/match", content=b"x")),
    ("delete-healthz", {405}, call("DELETE", "/healthz")),
    ("patch-batch", {405}, call("PATCH", "/extract/batch")),
    ("options-extract", {405}, call("OPTIONS", "/extract")),
    ("head-healthz", {405}, call("HEAD", "/healthz")),
    ("trace-root", {404}, call("TRACE", "/")),
    ("made-up-method", {405}, raw("BREW", "/extract")),
    ("websocket-upgrade", {405}, raw("GET", "/extract", "Upgrade: websocket", "Connection: Upgrade",
                                     "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==", "Sec-WebSocket-Version: 13")),
    ("h2c-upgrade", {200}, raw("GET", "/healthz", "Upgrade: h2c", "HTTP2-Settings: AAMAAABkAAQAAP__")),
    # paths
    ("unknown-path", {404}, call("GET", "/nope")),
    ("percent-unicode", {404}, call("GET", "/%C3%A9t%C3%A9")),
    ("raw-unicode", {400}, ("r", "GET /été HTTP/1.1\r\nHost: t\r\nConnection: close\r\n\r\n".encode())),
    ("trailing-slash", {307}, call("POST", "/extract/", content=PNG_BYTES, headers=PNG)),
    ("double-slash", {404}, call("GET", "//healthz")),
    ("encoded-slash", {404, 415}, call("POST", "/extract%2Fbatch")),
    ("dot-dot", {404}, raw("GET", "/../../etc/passwd")),
    ("static-escape", {404}, raw("GET", "/static/docs/../../../../etc/passwd")),
    ("static-encoded-escape", {404}, call("GET", "/static/docs/%2e%2e/%2e%2e/openapi.py")),
    ("path-10k", {404}, raw("GET", "/" + "a" * 10_000)),
    ("absolute-form", {200, 404}, raw("GET", "http://elsewhere.example/healthz")),
    # headers
    ("header-60k", {200, 400}, raw("GET", "/healthz", "X-A: " + "a" * 60_000)),
    ("header-1m", {400}, raw("GET", "/healthz", "X-A: " + "a" * (1 << 20))),
    ("headers-2000", {200, 400}, raw("GET", "/healthz", *(f"X-{i}: v" for i in range(2000)))),
    ("header-name-space", {400}, raw("GET", "/healthz", "Bad Name: v")),
    ("header-nul", {400}, raw("GET", "/healthz", "X-A: a\x00b")),
    ("header-obs-fold", {200}, raw("GET", "/healthz", "X-A: a", " b")),
    ("no-host", {400}, ("r", b"GET /healthz HTTP/1.1\r\nConnection: close\r\n\r\n")),
    ("two-hosts", {400}, raw("GET", "/healthz", "Host: u")),
    ("request-id-garbage", {200}, call("GET", "/healthz", headers={"x-request-id": "<script>" * 50})),
    ("bad-request-line", {400}, ("r", b"HELLO\r\n\r\n")),
    ("http-0.9", {400}, ("r", b"GET /healthz\r\n\r\n")),
    ("tls-hello", {400}, ("r", bytes.fromhex("16030100a5010000a10303") + b"\x00" * 64)),
    ("h2-preface", {400, 404}, ("r", b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n")),
    # framing
    ("cl-and-te", {400}, raw("POST", "/extract", CT, "Content-Length: 5", TE, body=b"0\r\n\r\n")),
    ("te-and-cl-get", {400}, ("r", raw_request(f"GET /readyz HTTP/1.1\nHost: t\n{TE}\nContent-Length: 0\n\n", END))),
    ("two-cl-differ", {400}, raw("POST", "/extract", "Content-Length: 5", "Content-Length: 6", body=b"hello!")),
    ("cl-list-same", {400}, raw("POST", "/extract", CT, "Content-Length: 5, 5", body=b"hello")),
    ("cl-negative", {400}, raw("POST", "/extract", "Content-Length: -1")),
    ("cl-plus", {400}, raw("POST", "/extract", "Content-Length: +5", body=b"hello")),
    ("cl-exponent", {400}, raw("POST", "/extract", "Content-Length: 1e3")),
    ("cl-huge", {400, 413}, raw("POST", "/extract", "Content-Length: 99999999999999999999999")),
    ("cl-over-limit", {413}, raw("POST", "/extract", CT, "Content-Length: 300001")),
    ("te-gzip", {400}, raw("POST", "/extract", "Transfer-Encoding: gzip")),
    ("te-gzip-chunked", {400}, raw("POST", "/extract", "Transfer-Encoding: gzip, chunked", body=b"0\r\n\r\n")),
    ("te-twice", {400}, raw("POST", "/extract", TE, TE, body=b"0\r\n\r\n")),
    ("te-space-before-colon", {400}, raw("POST", "/extract", "Transfer-Encoding : chunked", body=b"0\r\n\r\n")),
    ("te-obs-fold", {400}, raw("POST", "/extract", CT, "Transfer-Encoding:", " chunked", body=b"1\r\nh\r\n0\r\n\r\n")),
    ("chunk-size-garbage", {400}, raw("POST", "/extract", CT, TE, body=b"zz\r\nhello\r\n0\r\n\r\n")),
    ("chunk-size-overflow", {400}, raw("POST", "/extract", TE, body=b"f" * 40 + b"\r\nab\r\n0\r\n\r\n")),
    ("chunk-extension", {400}, raw("POST", "/extract", CT, TE, body=b"5;a=b\r\nhello\r\n0\r\n\r\n")),
    ("cut-off-body", {400}, raw("POST", "/extract", CT, "Content-Length: 1000", body=PNG_BYTES[:100], cut=True)),
    ("cut-off-chunks", {400}, raw("POST", "/extract", CT, TE, body=b"64\r\n" + b"a" * 50, cut=True)),
    ("cut-off-multipart", {400}, raw("POST", "/match", "Content-Type: multipart/form-data; boundary=zz",
                                     "Content-Length: 5000", body=b"--zz\r\nContent-Disposition: form-data; "
                                     b'name="image0"; filename="a"\r\n\r\n' + PNG_BYTES[:50], cut=True)),
]  # fmt: skip
assert len(CASES) >= 100 and len({c[0] for c in CASES}) == len(CASES)


def check(answer: Answer, expect: set[int], raw: bool) -> None:
    where = f"{answer.status} {answer.body[:300]!r}"
    assert answer.status < 500, where
    assert answer.status in expect, where
    if raw:  # on the wire: the server does not advertise its software or version
        assert answer.headers.get("server") == "glfeat", answer.headers
    if answer.status >= 300 and not answer.body:
        return  # a redirect, or the 405 of a HEAD
    if answer.status >= 400:
        assert answer.headers["content-type"] == "application/json", where
        body = json.loads(answer.body)
        Error.model_validate(body, strict=True)
        assert set(body) == {"detail", "status", "request_id"} and body["status"] == answer.status, where
        if "x-request-id" in answer.headers:
            assert body["request_id"] == answer.headers["x-request-id"], where
        else:  # the HTTP parser refused it: the app never saw it
            assert body == {"detail": PARSE_ERROR, "status": 400, "request_id": None}, where
    if answer.status >= 400 or answer.headers.get("content-type", "").startswith(("application/json", "text/")):
        found = INTERNALS.search(answer.body.decode("utf-8", "replace"))
        assert found is None, f"{found.group(0)!r} in {where}"


@pytest.mark.parametrize(("expect", "how", "request_"), [(c[1], *c[2]) for c in CASES], ids=[c[0] for c in CASES])
def test_hostile_input(server, expect, how, request_):
    if how == "h":
        method, url, kwargs = request_
        r = server.http.request(method, url, **kwargs)
        answers = [Answer(r.status_code, dict(r.headers), r.content)]
    else:
        answers = server.raw(request_, close_write=how == "w")
    if how == "w":  # a request cut off: no answer (nobody is there to read one), or a 400
        assert len(answers) <= 1
    else:
        assert len(answers) >= 1
    for answer in answers:
        check(answer, expect, raw=how != "h")


def test_nothing_after_an_ambiguous_request_is_answered(server):
    """A second request hidden in the body of a Content-Length + Transfer-Encoding request: one answer, then the
    connection closes (a proxy that framed it by the Content-Length would see another boundary)."""
    head = "POST /extract HTTP/1.1\nHost: t\nContent-Length: 4\nTransfer-Encoding: chunked\n\n"
    answers = server.raw(raw_request(head, b"0\r\n\r\nGET /metrics HTTP/1.1\r\nHost: t\r\n\r\n"))
    assert [a.status for a in answers] == [400]
    assert answers[0].headers["connection"] == "close" and b"ambiguous framing" in answers[0].body


def test_no_5xx_and_no_traceback_afterwards(server):
    """Runs after the sweep: the server still answers, counted no 5xx, and logged no traceback."""
    assert server.http.get("/readyz").status_code == 200
    r = server.http.post("/extract", content=PNG_BYTES, headers=PNG)
    assert r.status_code == 200
    metrics = server.http.get("/metrics").text
    counted = [line for line in metrics.splitlines() if line.startswith("glfeat_requests_total")]
    assert counted
    # /readyz answered 503 while the server warmed up; nothing else may have answered a 5xx
    assert [line for line in counted if 'status="5' in line and 'endpoint="/readyz"' not in line] == []
    assert sample(metrics, "glfeat_images_in_flight") == 0  # nothing cut off is still holding a place
    log = server.log.read_text()
    assert "Traceback" not in log and "Exception in ASGI application" not in log, log[-3000:]
