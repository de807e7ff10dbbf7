"""API keys, request ids, 401/408/429 handling of GLFeatClient / AsyncGLFeatClient and ``glfeat-client``.

Against real processes on loopback: the session's real service (no keys), the real loopback proxy of
``conftest.py`` in front of it (answers 401 without the right ``Bearer`` token, or 408/429/503 with ``Retry-After``,
and records the headers it got), and real services started with an API keys file and a rate limit. The key is
looked for, and must be absent, in every captured log line, exception text, repr and CLI output.
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import pickle
import re
import secrets
import shutil
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest

from glfeat_client import (
    NO_RETRY,
    AsyncGLFeatClient,
    BadRequest,
    GLFeatClient,
    InvalidRequest,
    RateLimited,
    RequestTimeout,
    ResponseError,
    RetryPolicy,
    ServiceError,
    TransportError,
    Unauthorized,
    wire,
)
from glfeat_client.cli import build_parser
from glfeat_client.client import _Call, _json, _parse_with

from .conftest import ROOT

HEX_ID = re.compile(r"[0-9a-f]{32}")
FAST = RetryPolicy(attempts=4, backoff_s=0.01, max_retry_after_s=0.5)
#: sub-commands of ``glfeat-client`` that talk to a server, with their required arguments
SERVER_COMMANDS = {
    "extract": ["images", "--out", "f.h5"],
    "match": ["f.h5", "--pairs", "exhaustive", "--out", "m.h5"],
    "sfm": ["images", "--out", "out"],
    "localize": ["q.jpg", "--model", "out"],
    "info": [],
}


@pytest.fixture
def token() -> str:
    return "glf_" + secrets.token_urlsafe(24)


@pytest.fixture(autouse=True)
def no_key_in_environment(monkeypatch):
    """Each test says itself whether ``GLFEAT_API_KEY`` is set (the CLI's subprocesses inherit the environment)."""
    monkeypatch.delenv("GLFEAT_API_KEY", raising=False)


@pytest.fixture
def logs(caplog):
    """Every log record of the test, at DEBUG (the client's, httpx's and httpcore's included)."""
    caplog.set_level(logging.DEBUG)
    return caplog


def assert_secret_absent(secret: str, *texts) -> None:
    for text in texts:
        assert secret not in str(text)


@pytest.fixture(scope="module")
def photo(photos):
    return photos[0]


# ----------------------------------------------------------------------------------------- the key, client side
def sent_headers(client) -> httpx.Headers:
    """The headers a request of ``client`` carries."""
    return client._request(_Call("GET", "/info", _json), client.pool.servers[0])["headers"]


def test_api_key_argument_environment_and_headers(monkeypatch, token):
    with GLFeatClient("http://127.0.0.1:1") as c:
        assert not c.has_api_key and repr(c) == "GLFeatClient('http://127.0.0.1:1')"
    monkeypatch.setenv("GLFEAT_API_KEY", token + "\n")  # e.g. GLFEAT_API_KEY="$(cat key.txt)" with its newline
    with GLFeatClient("http://127.0.0.1:1") as c:
        assert c.has_api_key and sent_headers(c)["authorization"] == f"Bearer {token}"
        assert repr(c) == "GLFeatClient('http://127.0.0.1:1', api_key='***')"
    with GLFeatClient("http://127.0.0.1:1", api_key="other") as c:  # the argument wins over the environment
        assert sent_headers(c)["authorization"] == "Bearer other"
    with GLFeatClient("http://127.0.0.1:1", api_key="") as c:  # "": none, whatever the environment says
        assert not c.has_api_key and "authorization" not in sent_headers(c)
    with GLFeatClient("http://127.0.0.1:1", headers={"Authorization": "Basic abc"}) as c:  # the caller's own header
        assert not c.has_api_key and sent_headers(c)["authorization"] == "Basic abc"
    with pytest.raises(ValueError, match="not both"):
        GLFeatClient("http://127.0.0.1:1", api_key=token, headers={"authorization": "Basic abc"})
    with pytest.raises(ValueError, match="printable ASCII") as err:
        AsyncGLFeatClient("http://127.0.0.1:1", api_key=f"Bearer {token}")
    assert_secret_absent(token, err.value, repr(err.value))


# ----------------------------------------------------------------------------------------- request ids
def test_one_request_id_per_call_kept_across_retries(url, photo, make_proxy, token):
    """Two 503s then the real answer: the three attempts carry the same X-Request-ID (uuid4 hex), numbered by
    X-Request-Attempt, and the key; the next call has a new id."""
    proxy = make_proxy(url, fail_first=2, retry_after="0.05")
    with GLFeatClient(proxy.url, retry=FAST, api_key=token) as c:
        c.extract(photo, max_keypoints=64)
        c.extract(photo, max_keypoints=64)
    sent = proxy.headers_of("/extract")
    assert [s for _, s in proxy.requests("/extract")] == [503, 503, 200, 200]
    ids = [h["x-request-id"] for h in sent]
    assert all(HEX_ID.fullmatch(i) for i in ids)
    assert ids[0] == ids[1] == ids[2] != ids[3]
    assert [h["x-request-attempt"] for h in sent] == ["1", "2", "3", "1"]
    assert all(h["authorization"] == f"Bearer {token}" for h in sent)


def test_errors_of_the_real_service_carry_the_request_id(client, url, photo, make_proxy):
    """Errors that the real service answers carry the call's id, as attribute and at the end of the message; it
    is the id the service logged (the one it echoes, or the one sent when it echoes none)."""
    with pytest.raises(BadRequest) as err:
        client.extract(b"\xff\xd8\xff\xe0 not a jpeg")
    assert HEX_ID.fullmatch(err.value.request_id) and str(err.value).endswith(f"(request id {err.value.request_id})")

    proxy = make_proxy(url)
    with GLFeatClient(proxy.url) as c, pytest.raises(InvalidRequest) as err:
        c.extract(photo, preset="no-such-preset")
    assert err.value.request_id == proxy.headers_of("/extract")[0]["x-request-id"]
    assert f"(request id {err.value.request_id})" in str(err.value)
    copy = pickle.loads(pickle.dumps(err.value))  # e.g. from a process pool
    assert str(copy) == str(err.value) and copy.request_id == err.value.request_id and copy.status == 422


def test_the_id_the_server_echoed_wins(url, photo, make_proxy):
    proxy = make_proxy(url, fail_first=1, headers={"X-Request-ID": "lb-7.replica_2"})
    with GLFeatClient(proxy.url, retry=NO_RETRY) as c, pytest.raises(ServiceError) as err:
        c.extract(photo)
    assert err.value.request_id == "lb-7.replica_2" and str(err.value).endswith("(request id lb-7.replica_2)")
    assert proxy.headers_of()[0]["x-request-id"] != "lb-7.replica_2"


def test_transport_and_response_errors_carry_the_request_id(dead_url, url, token, logs):
    retry = RetryPolicy(backoff_s=0.01, give_up_unreachable_s=0.2)
    with GLFeatClient(dead_url, retry=retry, api_key=token) as c, pytest.raises(TransportError) as err:
        c.info()
    assert err.value.attempts >= 2 and HEX_ID.fullmatch(err.value.request_id)
    assert str(err.value).endswith(f"(request id {err.value.request_id})")
    assert "probing again" in logs.text and err.value.request_id in logs.text  # the retry's debug line
    assert_secret_absent(token, err.value, repr(err.value), logs.text)

    # /healthz answers JSON where the wire format is expected: a ResponseError, with the id the service echoed
    with GLFeatClient(url) as c, pytest.raises(ResponseError) as err:
        c._send(_Call("GET", "/healthz", _parse_with(wire.decode_extract)))
    assert HEX_ID.fullmatch(err.value.request_id)
    assert str(err.value).endswith(f"(request id {err.value.request_id})")


# ----------------------------------------------------------------------------------------- 401
def test_401_is_unauthorized_and_not_retried(url, photo, make_proxy, token, logs):
    proxy = make_proxy(url, token=token)
    with GLFeatClient(proxy.url, retry=FAST) as c, pytest.raises(Unauthorized) as err:
        c.extract(photo)
    e = err.value
    assert e.status == 401 and e.attempts == 1 and not e.key_sent and len(proxy.requests()) == 1
    assert "no API key was sent" in str(e) and "api_key=" in str(e) and "GLFEAT_API_KEY" in str(e)
    assert "--api-key" in str(e) and e.request_id == proxy.headers_of()[0]["x-request-id"]

    wrong = "glf_" + secrets.token_urlsafe(24)
    with GLFeatClient(proxy.url, retry=FAST, api_key=wrong) as c, pytest.raises(Unauthorized) as err:
        c.extract(photo)
    assert err.value.key_sent and "not accepted" in str(err.value) and len(proxy.requests()) == 2
    assert_secret_absent(wrong, err.value, repr(err.value), logs.text)

    with GLFeatClient(proxy.url, api_key=token) as c:
        assert c.extract(photo, max_keypoints=32).keypoints.shape == (32, 2)
        assert c.info()["model"]["weights"] == "alike-n"
    assert_secret_absent(token, logs.text, repr(c))

    quoting = make_proxy(url, fail_first=1, status=401, detail=f"key {token} is revoked")  # a server quoting it
    with GLFeatClient(quoting.url, api_key=token) as c, pytest.raises(Unauthorized) as err:
        c.info()
    assert "key [api key] is revoked" in str(err.value)
    assert_secret_absent(token, err.value, repr(err.value), err.value.detail, err.value.args)


def test_key_from_the_environment(url, photo, make_proxy, token, monkeypatch, logs):
    proxy = make_proxy(url, token=token)
    monkeypatch.setenv("GLFEAT_API_KEY", token)

    async def run():
        async with AsyncGLFeatClient(proxy.url) as c:
            return await c.extract(photo, max_keypoints=16), repr(c)

    features, text = asyncio.run(run())
    assert features.keypoints.shape == (16, 2) and "***" in text
    with GLFeatClient(proxy.url) as c:
        assert c.info()["wire_version"] == wire.WIRE_VERSION
    assert all(h["authorization"] == f"Bearer {token}" for h in proxy.headers_of())
    assert_secret_absent(token, logs.text, text)


def test_async_client_401(url, photo, make_proxy, token):
    proxy = make_proxy(url, token=token)

    async def run():
        async with AsyncGLFeatClient(proxy.url, retry=FAST) as c:
            await c.extract(photo)

    with pytest.raises(Unauthorized) as err:
        asyncio.run(run())
    assert err.value.attempts == 1 and HEX_ID.fullmatch(err.value.request_id)


# ----------------------------------------------------------------------------------------- 429 and 408
def test_429_is_retried_after_retry_after(url, photo, make_proxy, client):
    direct = client.extract(photo, max_keypoints=64)
    proxy = make_proxy(url, fail_first=2, retry_after="0.2", status=429)
    with GLFeatClient(proxy.url, retry=FAST) as c:
        got = c.extract(photo, max_keypoints=64)
    assert [s for _, s in proxy.requests("/extract")] == [429, 429, 200]
    assert (got.keypoints == direct.keypoints).all()

    proxy = make_proxy(url, fail_first=100, retry_after="0.05", status=429)
    with GLFeatClient(proxy.url, retry=RetryPolicy(attempts=3, backoff_s=0.01)) as c, pytest.raises(RateLimited) as err:
        c.extract(photo)
    e = err.value
    assert e.status == 429 and e.retry_after == pytest.approx(0.05) and e.attempts == 3
    assert len(proxy.requests()) == 3 and len({h["x-request-id"] for h in proxy.headers_of()}) == 1
    assert e.request_id == proxy.headers_of()[0]["x-request-id"] and "quota exceeded" in str(e)


def test_429_with_two_servers_moves_to_the_other(url, photo, make_proxy):
    limited = make_proxy(url, fail_first=1000, retry_after="30", status=429)
    free = make_proxy(url)
    with GLFeatClient(limited.url, free.url, retry=FAST) as c:
        for _ in range(3):
            c.extract(photo, max_keypoints=32)
    assert len(limited.requests()) == 1 and len(free.requests("/extract")) == 3


def test_async_429_then_success(url, photo, make_proxy):
    proxy = make_proxy(url, fail_first=1, retry_after="0.1", status=429)

    async def run():
        async with AsyncGLFeatClient(proxy.url, retry=FAST) as c:
            return await c.extract(photo, max_keypoints=16)

    assert asyncio.run(run()).keypoints.shape == (16, 2)
    assert [s for _, s in proxy.requests("/extract")] == [429, 200]


def test_408_is_retried(url, photo, make_proxy):
    proxy = make_proxy(url, fail_first=1, retry_after=None, status=408)
    with GLFeatClient(proxy.url, retry=FAST) as c:
        assert c.extract(photo, max_keypoints=16).keypoints.shape == (16, 2)
    assert [s for _, s in proxy.requests("/extract")] == [408, 200]
    proxy = make_proxy(url, fail_first=1, retry_after=None, status=408)
    with GLFeatClient(proxy.url, retry=NO_RETRY) as c, pytest.raises(RequestTimeout) as err:
        c.extract(photo)
    assert err.value.retry_after is None and err.value.attempts == 1


# ----------------------------------------------------------------------------------------- the CLI
def test_every_server_command_takes_api_key():
    parser = build_parser()
    for command, args in SERVER_COMMANDS.items():
        assert parser.parse_args([command, *args, "--api-key", "k"]).api_key == "k"
        assert parser.parse_args([command, *args]).api_key is None  # the client then reads $GLFEAT_API_KEY
    with pytest.raises(SystemExit):
        parser.parse_args(["pairs", "f.h5", "--out", "p.txt", "--api-key", "k"])


def test_cli_401_is_one_line_and_exit_3(url, make_proxy, token, cli, photos, tmp_path, monkeypatch):
    proxy = make_proxy(url, token=token)
    r = cli("info", "--url", proxy.url)
    assert r.returncode == 3 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and r.stderr.startswith("error: 401 from ")
    assert "--api-key" in r.stderr and "request id" in r.stderr

    images = tmp_path / "images"
    images.mkdir()
    for p in photos[:3]:
        shutil.copy(p, images / p.name)
    h5 = tmp_path / "features.h5"
    wrong = "glf_" + secrets.token_urlsafe(24)
    r = cli("extract", images, "--out", h5, "--url", proxy.url, "--api-key", wrong, "--no-progress",
            "--max-keypoints", "128")  # fmt: skip
    # concurrent uploads cut off by the 401 may log a warning after the error line; the error is one of the lines
    errors = [line for line in r.stderr.splitlines() if line.startswith("error:")]
    assert r.returncode == 3 and "Traceback" not in r.stderr and len(errors) == 1 and "not accepted" in errors[0]
    assert_secret_absent(wrong, r.stdout, r.stderr)

    r = cli("extract", images, "--out", h5, "--url", proxy.url, "--api-key", token, "--no-progress",
            "--max-keypoints", "128")  # fmt: skip
    assert r.returncode == 0, r.stderr
    monkeypatch.setenv("GLFEAT_API_KEY", token)
    r = cli("match", h5, "--pairs", "exhaustive", "--out", tmp_path / "matches.h5", "--url", proxy.url,
            "--no-progress")  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "3 pairs matched" in r.stdout
    r = cli("info", "--url", proxy.url)
    assert r.returncode == 0 and '"ready"' in r.stdout
    assert len(proxy.requests("/match")) == 3
    assert all(h["authorization"] == f"Bearer {token}" for h in proxy.headers_of("/match"))
    assert all(h["authorization"] in (f"Bearer {token}", f"Bearer {wrong}") for h in proxy.headers_of("/extract"))
    assert_secret_absent(token, r.stdout, r.stderr)


# ----------------------------------------------------------------------------------------- the real service's keys
def _needs_server_access_control():
    if not (ROOT / "service" / "glfeat_service" / "auth.py").is_file():
        pytest.skip("the service has no API keys yet (service/glfeat_service/auth.py)")


@pytest.fixture(scope="module")
def service_token() -> str:
    return "glf_" + secrets.token_urlsafe(24)


@pytest.fixture(scope="module")
def keys_file(tmp_path_factory, service_token):
    path = tmp_path_factory.mktemp("keys") / "api_keys.txt"
    path.write_text(f"# test keys\nclient-tests {hashlib.sha256(service_token.encode()).hexdigest()}\n")
    return path


@pytest.fixture(scope="module")
def keyed_server(start_server, keys_file, service_token):
    """A real service that needs an API key (and logs at info: the access log)."""
    _needs_server_access_control()
    return start_server("--max-batch-size", "1", "--api-keys-file", str(keys_file), "--log-level", "info",
                        token=service_token)  # fmt: skip


@pytest.fixture(scope="module")
def limited_server(start_server, keys_file, service_token):
    """A real service with keys and a quota of 2 images per second per key."""
    _needs_server_access_control()
    return start_server("--max-batch-size", "1", "--api-keys-file", str(keys_file), "--rate-limit", "2/second",
                        token=service_token)  # fmt: skip


def test_real_service_keys(keyed_server, photo, service_token, logs, cli, monkeypatch):
    url = keyed_server.url
    raw = httpx.post(url + "/extract", content=photo.read_bytes(), headers={"content-type": "image/jpeg"})
    assert raw.status_code == 401 and raw.headers["www-authenticate"].startswith("Bearer")

    with GLFeatClient(url, retry=FAST) as c, pytest.raises(Unauthorized) as err:
        c.extract(photo)
    assert err.value.attempts == 1 and not err.value.key_sent and HEX_ID.fullmatch(err.value.request_id)
    wrong = "glf_" + secrets.token_urlsafe(24)
    with GLFeatClient(url, retry=FAST, api_key=wrong) as c, pytest.raises(Unauthorized) as err:
        c.info()
    assert err.value.key_sent and err.value.attempts == 1
    assert_secret_absent(wrong, err.value, repr(err.value))

    with GLFeatClient(url, api_key=service_token) as c:
        assert c.health() == {url: "ready"}
        f = c.extract(photo, max_keypoints=64)
        assert f.keypoints.shape == (64, 2) and len(c.match(f, f).matches) == 64
        with pytest.raises(BadRequest) as err:  # an error behind the key still carries the request id
            c.extract(b"\xff\xd8\xff\xe0 not a jpeg")
        assert HEX_ID.fullmatch(err.value.request_id)
    monkeypatch.setenv("GLFEAT_API_KEY", service_token)
    with GLFeatClient(url) as c:
        assert c.info()["model"]["weights"] == "alike-n"
    r = cli("info", "--url", url)
    assert r.returncode == 0, r.stderr
    monkeypatch.delenv("GLFEAT_API_KEY")
    r = cli("info", "--url", url)
    assert r.returncode == 3 and len(r.stderr.strip().splitlines()) == 1 and "--api-key" in r.stderr
    r = cli("info", "--url", url, "--api-key", service_token)
    assert r.returncode == 0, r.stderr
    assert_secret_absent(service_token, logs.text, r.stdout, r.stderr, keyed_server.log.read_text())


def test_real_service_echoes_the_request_id(keyed_server, service_token):
    r = httpx.get(keyed_server.url + "/info", headers={"X-Request-ID": "client-test.1"})
    assert r.status_code == 401 and r.headers["x-request-id"] == "client-test.1"
    assert r.json()["request_id"] == "client-test.1"
    r = httpx.get(keyed_server.url + "/readyz", headers={"X-Request-ID": "not valid!"})
    assert r.status_code == 200 and HEX_ID.fullmatch(r.headers["x-request-id"])


def test_real_service_quota(limited_server, photos, service_token, make_proxy, logs):
    """Six images at once against 2 per second: without retries some get RateLimited (Retry-After), with them all
    pass after waiting."""
    url = limited_server.url
    with GLFeatClient(url, api_key=service_token, retry=NO_RETRY) as c, ThreadPoolExecutor(6) as pool:
        outcomes = list(pool.map(lambda p: _outcome(c, p), photos[:6]))
    limited = [o for o in outcomes if isinstance(o, RateLimited)]
    assert limited and all(isinstance(o, wire.ExtractResult | RateLimited) for o in outcomes)
    assert all(o.retry_after is not None and 0 < o.retry_after <= 2 for o in limited)
    assert all(HEX_ID.fullmatch(o.request_id) and o.attempts == 1 for o in limited)

    proxy = make_proxy(url)
    policy = RetryPolicy(attempts=12, backoff_s=0.05, max_retry_after_s=2)
    with GLFeatClient(proxy.url, api_key=service_token, retry=policy) as c, ThreadPoolExecutor(6) as pool:
        results = list(pool.map(lambda p: c.extract(p, max_keypoints=32), photos[:6]))
    assert all(r.keypoints.shape == (32, 2) for r in results)
    statuses = [s for _, s in proxy.requests("/extract")]
    assert 429 in statuses and statuses.count(200) == 6
    assert_secret_absent(service_token, logs.text, limited_server.log.read_text())


def _outcome(c, path):
    try:
        return c.extract(path, max_keypoints=32)
    except RateLimited as err:
        return err
