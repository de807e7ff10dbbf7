"""The OpenAPI document against the service's answers: a sweep of real requests through real apps (each status made
to happen: bad inputs, a held warm-up, a held network call past a short deadline, a keys file, a rate limit), then,
per endpoint, every observed status is declared and every declared status was observed; every answer carries the
headers its status declares in a declared content type, and every error body is the declared ``Error``."""

from __future__ import annotations

import json
import re
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import msgpack
import numpy as np
import pytest

from glfeat_contract import wire
from glfeat_service import Settings, create_app
from glfeat_service.keys import hash_token
from glfeat_service.openapi import Error, Readiness

from .conftest import WAIT_S, Gate, TestClient, encode, make_image, seeded_model, serve

PNG = {"content-type": "image/png"}
MSGPACK = {"content-type": wire.MSGPACK}
AMBIGUOUS = {"transfer-encoding": "chunked"}  # with a body, httpx adds its Content-Length
SMALL = {"max_delay_ms": 1.0, "max_bytes": 100_000, "max_pixels": 1_000_000, "max_side": 2000,
         "max_batch_images": 2, "max_keypoints_limit": 500, "max_match_features": 300}  # fmt: skip
GETS = ("/healthz", "/readyz", "/info", "/metrics")
TOKEN = "contract-test-token"


@dataclass
class Answer:
    operation: tuple[str, str]  # (method, path) as in the document
    status: int
    headers: dict[str, str]
    content_type: str
    body: bytes


def _features(n: int, fmt: str = wire.MSGPACK) -> dict:
    rng = np.random.default_rng(n)
    d = rng.normal(size=(n, 128)).astype(np.float32)
    f = wire.ExtractResult(rng.uniform(0, 90, (n, 2)).astype(np.float32), np.ones(n, np.float32),
                           d / np.linalg.norm(d, axis=1, keepdims=True), (96, 64))  # fmt: skip
    return wire.extract_to_obj(f, fmt)


class Sweep:
    """Sends requests and keeps every answer."""

    def __init__(self) -> None:
        self.answers: list[Answer] = []
        png = encode(make_image(96, 64))
        self.png = png
        self.pair = {"image0": ("0.png", png, "image/png"), "image1": ("1.png", png, "image/png")}
        self.features = msgpack.packb({"features0": _features(20), "features1": _features(30)})
        self.features_json = json.dumps(
            {"features0": _features(20, wire.JSON), "features1": _features(30, wire.JSON)}
        ).encode()

    def send(self, client, method: str, url: str, **kwargs) -> Answer:
        r = client.request(method, url, **kwargs)
        answer = Answer((method.lower(), url.split("?", 1)[0]), r.status_code, dict(r.headers),
                        r.headers.get("content-type", ""), r.content)  # fmt: skip
        self.answers.append(answer)
        return answer

    def one_of_each(self, client) -> None:
        """One request per image endpoint that gets past the checks (a 200 on a healthy server)."""
        self.send(client, "POST", "/extract", content=self.png, headers=PNG)
        self.send(client, "POST", "/extract/batch", content=wire.encode_images([self.png]), headers=MSGPACK)
        self.send(client, "POST", "/match", files=self.pair)


def _bad_inputs(s: Sweep, c) -> None:
    png, pair = s.png, s.pair
    for path in GETS:
        s.send(c, "GET", path)
        s.send(c, "GET", path, headers={"accept": wire.JSON})
        s.send(c, "GET", path, headers={"content-length": "0", **AMBIGUOUS})  # 400
        s.send(c, "GET", path, headers={"content-length": str(10**9)})  # 413: declared body over max_bytes
        s.send(c, "GET", path + "?verbose=1")  # 422
    # 200 in every request body type the document declares
    for ctype in ("image/png", "application/octet-stream"):
        s.send(c, "POST", "/extract", content=png, headers={"content-type": ctype})
    for ext, ctype in ((".jpg", "image/jpeg"), (".webp", "image/webp"), (".tiff", "image/tiff"), (".bmp", "image/bmp")):
        s.send(c, "POST", "/extract", content=encode(make_image(96, 64), ext), headers={"content-type": ctype})
    s.send(c, "POST", "/extract", files={"image": ("a.png", png, "image/png")}, headers={"accept": wire.JSON})
    s.send(c, "POST", "/extract/batch", content=wire.encode_images([png, png]), headers=MSGPACK)
    s.send(c, "POST", "/extract/batch", files=[("images", ("a.png", png, "image/png"))] * 2)
    s.send(c, "POST", "/match", files=pair, headers={"accept": wire.JSON})
    s.send(c, "POST", "/match", content=s.features, headers=MSGPACK)
    s.send(c, "POST", "/match", content=s.features_json, headers={"content-type": wire.JSON})
    # 400
    s.send(c, "POST", "/extract", content=b"", headers=PNG)
    s.send(c, "POST", "/extract", content=b"\xff\xd8\xff\xe0" + b"\x00" * 40, headers={"content-type": "image/jpeg"})
    s.send(c, "POST", "/extract", content=png, headers={**PNG, **AMBIGUOUS})
    s.send(c, "POST", "/extract/batch", content=b"\xc1\xc1", headers=MSGPACK)
    s.send(c, "POST", "/match", content=b"{", headers={"content-type": wire.JSON})
    s.send(c, "POST", "/match", content=b'{"features0": NaN}', headers={"content-type": wire.JSON})
    # 413
    s.send(c, "POST", "/extract", content=b"\x00" * 100_001, headers=PNG)
    s.send(c, "POST", "/extract/batch", content=wire.encode_images([png] * 3), headers=MSGPACK)
    big = msgpack.packb({"features0": _features(301), "features1": _features(10)})
    s.send(c, "POST", "/match", content=big, headers=MSGPACK)
    # 415
    s.send(c, "POST", "/extract", content=b"hello", headers={"content-type": "text/plain"})
    s.send(c, "POST", "/extract", content=b"GIF89a\x01\x00\x01\x00\x00\x00\x00;", headers=PNG)
    s.send(c, "POST", "/extract/batch", content=png, headers=PNG)
    s.send(c, "POST", "/match", content=png, headers=PNG)
    # 422
    s.send(c, "POST", "/extract?max_keypoints=-1", content=png, headers=PNG)
    s.send(c, "POST", "/extract?max_keypts=10", content=png, headers=PNG)
    s.send(c, "POST", "/extract/batch", content=msgpack.packb([]), headers=MSGPACK)
    s.send(c, "POST", "/match?ratio=0", files=pair)
    s.send(c, "POST", "/match", content=msgpack.packb({"features0": 1, "features1": 2}), headers=MSGPACK)


@pytest.fixture(scope="module")
def sweep(model, tmp_path_factory) -> Sweep:
    s = Sweep()
    with serve(Settings(**SMALL), model=model) as c:
        _bad_inputs(s, c)

    # 503: the warm-up pass is held inside the network, so the service is not ready
    held_model = seeded_model()
    gate = Gate(held_model)
    try:
        with serve(Settings(max_delay_ms=1.0), model=held_model, ready=False) as c:
            assert gate.entered.wait(WAIT_S)
            s.one_of_each(c)
            s.send(c, "GET", "/readyz")
            gate.open()
    finally:
        gate.remove()

    # 504: a request holds the only network call past a short deadline; the others wait behind it past theirs
    held_model = seeded_model()
    gate = Gate(held_model)
    settings = Settings(max_delay_ms=0.0, max_batch_size=1, request_timeout_s=0.3, warmup=False)
    try:
        with serve(settings, model=held_model) as c, ThreadPoolExecutor(1) as pool:
            held = pool.submit(s.send, c, "POST", "/extract", content=s.png, headers=PNG)
            assert gate.entered.wait(WAIT_S)
            s.one_of_each(c)
            gate.open()
            held.result(WAIT_S)
    finally:
        gate.remove()

    # 401: a keys file; the open paths stay open, the others need the token
    keys = tmp_path_factory.mktemp("keys") / "keys"
    keys.write_text(f"contract {hash_token(TOKEN).hex()}\n")
    with serve(Settings(max_delay_ms=1.0, api_keys_file=str(keys)), model=model) as c:
        s.one_of_each(c)
        for path in GETS:
            s.send(c, "GET", path)
            s.send(c, "GET", path, headers={"authorization": "Bearer wrong"})
        c.headers["authorization"] = f"Bearer {TOKEN}"
        s.one_of_each(c)
        s.send(c, "GET", "/info")
        s.send(c, "GET", "/metrics")

    # 408: every body must arrive at once (the endpoints without a body never read one)
    with serve(Settings(max_delay_ms=1.0, body_timeout_s=1e-9), model=model) as c:
        s.one_of_each(c)
        s.send(c, "POST", "/match", content=s.features, headers=MSGPACK)

    # 429: one image a minute; the first request spends it
    with serve(Settings(max_delay_ms=1.0, rate_limit="1/minute"), model=model) as c:
        s.send(c, "POST", "/extract", content=s.png, headers=PNG)
        s.one_of_each(c)  # the pair of /match costs 2 images, more than the whole quota: 413
        s.send(c, "POST", "/match", content=s.features, headers=MSGPACK)
    return s


@pytest.fixture(scope="module")
def document(model) -> dict:
    with serve(Settings(max_delay_ms=1.0), model=model, ready=False) as c:
        return c.get("/openapi.json").json()


def _operations(document: dict) -> list[tuple[str, str]]:
    return [(method, path) for path, ops in document["paths"].items() for method in ops]


def _declared(document: dict, operation: tuple[str, str]) -> dict[str, dict]:
    method, path = operation
    return document["paths"][path][method]["responses"]


OPERATIONS = [
    ("get", "/healthz"), ("get", "/readyz"), ("get", "/info"), ("get", "/metrics"),
    ("post", "/extract"), ("post", "/extract/batch"), ("post", "/match"),
]  # fmt: skip


def test_the_document_lists_every_endpoint(document):
    assert sorted(_operations(document)) == sorted(OPERATIONS)
    assert set(document["components"]["schemas"]["Error"]["properties"]) == {"detail", "status", "request_id"}


@pytest.mark.parametrize("operation", OPERATIONS, ids=lambda op: f"{op[0]} {op[1]}")
def test_observed_statuses_equal_the_declared_ones(sweep, document, operation):
    observed = {a.status for a in sweep.answers if a.operation == operation}
    declared = {int(code) for code in _declared(document, operation)}
    assert observed <= declared, f"answered but not declared: {sorted(observed - declared)}"
    assert declared <= observed, f"declared but never answered in the sweep: {sorted(declared - observed)}"


def test_answers_have_the_declared_headers_content_types_and_bodies(sweep, document):
    seen: dict[tuple, int] = defaultdict(int)
    for a in sweep.answers:
        entry = _declared(document, a.operation)[str(a.status)]
        where = f"{a.operation} {a.status}: {a.body[:200]!r}"
        for header in entry.get("headers", {}):
            assert header.lower() in a.headers, f"{where}: no {header}"
        content = entry.get("content", {})
        assert any(a.content_type.startswith(t) for t in content), f"{where}: {a.content_type} not in {list(content)}"
        if a.status >= 400:
            body = json.loads(a.body)
            model = Readiness if a.operation == ("get", "/readyz") and a.status == 503 else Error
            model.model_validate(body, strict=True)
            if model is Error:
                assert set(body) == {"detail", "status", "request_id"}, where
                assert body["status"] == a.status and body["request_id"] == a.headers["x-request-id"], where
        seen[a.operation, a.status] += 1
    assert len(seen) >= 40  # the sweep reached (almost) every (endpoint, status) pair


def test_request_bodies_declare_every_accepted_type(document):
    def body(method, path):
        return set(document["paths"][path][method]["requestBody"]["content"])

    images = {"image/jpeg", "image/png", "image/webp", "image/tiff", "image/bmp"}
    assert body("post", "/extract") == images | {"application/octet-stream", "multipart/form-data"}
    assert body("post", "/extract/batch") == {wire.MSGPACK, "multipart/form-data"}
    assert body("post", "/match") == {wire.MSGPACK, wire.JSON, "multipart/form-data"}
    metrics = _declared(document, ("get", "/metrics"))["200"]["content"]
    assert len(metrics) == 1 and next(iter(metrics)).startswith("text/plain; version=")  # not JSON


def test_docs_pages_load_only_assets_the_service_serves(model):
    """/docs and /redoc work offline: every URL their HTML references (src, href, the Swagger UI ``url:`` and the
    ReDoc ``spec-url``) is a local path that the service itself answers with 200."""
    with serve(Settings(max_delay_ms=1.0), model=model, ready=False) as c:
        for page in ("/docs", "/redoc"):
            r = c.get(page)
            assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
            urls = re.findall(r"""(?:src|href|spec-url)\s*=\s*["']([^"']+)["']""", r.text)
            urls += re.findall(r"""\burl\s*:\s*["']([^"']+)["']""", r.text)
            assert len(urls) >= 3 and "/openapi.json" in urls, urls
            assert not re.search(r"https?://|//[a-z]", r.text), "the page references another host"
            for url in urls:
                assert url.startswith("/") and not url.startswith("//"), url
                asset = c.get(url)
                assert asset.status_code == 200 and asset.content, url


def test_a_fault_of_the_service_is_a_json_500_without_internals():
    """Not part of the contract (no endpoint declares a 500), but its body is the error body all the same."""
    model = seeded_model()

    def broken(*args, **kwargs):
        raise RuntimeError("secret internals at 0x7f0000000000 in /work/main/glfeat/model.py")

    model.__dict__["_levels"] = broken
    app = create_app(Settings(inference_processes=False, max_delay_ms=0.0, warmup=False), model=model)
    with TestClient(app, raise_server_exceptions=False) as c:
        r = c.post("/extract", content=encode(make_image(96, 64)), headers=PNG)
    assert r.status_code == 500 and r.json()["detail"] == "internal server error"
    assert "secret" not in r.text and "RuntimeError" not in r.text
