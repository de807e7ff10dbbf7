"""Request ids and CORS, on a real uvicorn process: every response carries ``X-Request-ID`` (the caller's when it is
valid, else a new one), error bodies carry it, and the request's log lines (JSON format) carry it; CORS headers go
only to the allowed origins."""

from __future__ import annotations

import json
import time
from pathlib import Path

import httpx
import pytest

from .conftest import ServiceProcess, encode, make_image
from .test_uvicorn import stop

ORIGIN = "https://app.example.org"


class Server(ServiceProcess):
    """The service with ``flags``, ready."""

    def __init__(self, folder: Path, *flags: str) -> None:
        super().__init__(folder, *flags)
        self.wait_ready()

    def records(self) -> list[dict]:
        return [json.loads(line) for line in self.log.read_text().splitlines() if line.startswith("{")]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = Server(
        tmp_path_factory.mktemp("ids"),
        "--log-format", "json", "--log-level", "info", "--cors-origins", f"{ORIGIN}, https://other.example.org",
    )  # fmt: skip
    yield s
    stop(s.proc)


def test_every_response_has_a_request_id(server):
    png = encode(make_image(96, 64))
    answers = [
        httpx.get(server.url + "/healthz"),
        httpx.get(server.url + "/nope"),
        httpx.post(server.url + "/extract", content=png, headers={"Content-Type": "image/png"}),
        httpx.post(server.url + "/extract", content=b"garbage", headers={"Content-Type": "image/png"}),
        httpx.post(server.url + "/extract?max_keypoints=-1", content=png, headers={"Content-Type": "image/png"}),
        httpx.request("OPTIONS", server.url + "/extract", headers={"Origin": ORIGIN,
                                                                    "Access-Control-Request-Method": "POST"}),
    ]  # fmt: skip
    ids = [r.headers.get("x-request-id") for r in answers]
    assert [r.status_code for r in answers] == [200, 404, 200, 400, 422, 200]
    assert all(ids) and len(set(ids)) == len(ids)
    for r in answers[1:5]:
        if r.status_code >= 400:
            assert r.json()["request_id"] == r.headers["x-request-id"]


@pytest.mark.parametrize(
    "sent, kept",
    [("abc-123_X.9", True), ("a" * 128, True), ("a" * 129, False), ("bad id", False), ("é", False), ("", False)],
)
def test_a_valid_caller_id_is_kept_and_an_invalid_one_replaced(server, sent, kept):
    r = httpx.get(server.url + "/healthz", headers={"X-Request-ID": sent.encode("utf-8")})
    got = r.headers["x-request-id"]
    assert (got == sent) is kept
    if not kept:
        assert len(got) == 32 and all(c in "0123456789abcdef" for c in got)


def test_the_request_id_is_in_that_requests_log_lines(server):
    rid = "trace-me-0001"
    r = httpx.post(
        server.url + "/extract", content=b"\x89PNG\r\n\x1a\n broken", headers={"Content-Type": "image/png",
                                                                               "X-Request-ID": rid},
    )  # fmt: skip
    assert r.status_code == 400 and r.json()["request_id"] == rid
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and not any(rec["request_id"] == rid for rec in server.records()):
        time.sleep(0.1)
    mine = [rec for rec in server.records() if rec["request_id"] == rid]
    assert mine, server.log.read_text()[-2000:]
    assert all(set(rec) >= {"time", "level", "logger", "message", "request_id"} for rec in mine)
    assert any("/extract" in rec["message"] and "400" in rec["message"] for rec in mine)  # the access line
    others = [rec for rec in server.records() if rec["request_id"] not in (rid, "-")]
    assert all(rid not in rec["message"] for rec in others)


def test_cors_preflight_for_an_allowed_origin_only(server):
    ask = {"Access-Control-Request-Method": "POST", "Access-Control-Request-Headers": "authorization, content-type"}
    ok = httpx.request("OPTIONS", server.url + "/extract", headers={"Origin": ORIGIN, **ask})
    assert ok.status_code == 200
    assert ok.headers["access-control-allow-origin"] == ORIGIN
    assert "authorization" in ok.headers["access-control-allow-headers"].lower()
    other = httpx.request("OPTIONS", server.url + "/extract", headers={"Origin": "https://evil.example", **ask})
    assert other.status_code >= 400 and "access-control-allow-origin" not in other.headers
    simple = httpx.get(server.url + "/healthz", headers={"Origin": ORIGIN})
    assert simple.headers["access-control-allow-origin"] == ORIGIN
    assert "x-request-id" in simple.headers["access-control-expose-headers"].lower()
    assert (
        "access-control-allow-origin"
        not in httpx.get(server.url + "/healthz", headers={"Origin": "https://e.x"}).headers
    )


def test_no_cors_by_default(tmp_path):
    s = Server(tmp_path, "--log-level", "warning")
    try:
        ask = {"Origin": ORIGIN, "Access-Control-Request-Method": "POST"}
        pre = httpx.request("OPTIONS", s.url + "/extract", headers=ask)
        assert pre.status_code == 405 and not any(h.startswith("access-control-") for h in pre.headers)
        get = httpx.get(s.url + "/healthz", headers={"Origin": ORIGIN})
        assert get.status_code == 200 and not any(h.startswith("access-control-") for h in get.headers)
    finally:
        stop(s.proc)
