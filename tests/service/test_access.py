"""API keys, the secure default off loopback, ``glfeat keys`` and image quotas, against real uvicorn processes."""

from __future__ import annotations

import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from glfeat_contract import wire
from glfeat_service import Settings
from glfeat_service import keys as keyfile

from .conftest import WAIT_S, ServiceProcess, encode, make_image, sample, serve

#: Every token a test sent (valid or not): none may appear in any log line.
TOKENS: list[str] = []
WRONG = "not-a-key-0123456789abcdefghijklmnopqrstuvw"
RATE = "3 per 4 seconds"
IMAGE = encode(make_image(64, 48, seed=1))


class Server(ServiceProcess):
    """The service with the flags of these tests and ``flags``."""

    def __init__(self, tmp: Path, *flags: str, host: str = "127.0.0.1", env: dict | None = None) -> None:
        flags = ("--torch-threads", "1", "--max-delay-ms", "2", "--log-level", "info", *flags)
        super().__init__(tmp, *flags, host=host, env=env)

    def exit_code(self) -> int:
        return self.proc.wait(WAIT_S)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(WAIT_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(WAIT_S)


def auth(token: str) -> dict[str, str]:
    TOKENS.append(token)
    return {"authorization": f"Bearer {token}"}


def wait_for(predicate, what: str, timeout_s: float = 5.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"not within {timeout_s} s: {what}")


def status_of(client: httpx.Client, token: str, path: str = "/info") -> int:
    return client.get(path, headers=auth(token)).status_code


@pytest.fixture(scope="module")
def keys_path(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("keys") / "api-keys"


@pytest.fixture(scope="module")
def server(tmp_path_factory, keys_path):
    """A server with an API keys file (key ``main`` in it) and a quota of :data:`RATE`."""
    token = keyfile.add(keys_path, "main")
    srv = Server(tmp_path_factory.mktemp("log"), "--api-keys-file", str(keys_path), "--rate-limit", RATE)
    try:
        srv.wait_ready()
        with httpx.Client(base_url=srv.url, timeout=WAIT_S) as client:
            yield srv, client, token
    finally:
        srv.stop()


def new_keys(server, keys_path, *key_ids: str) -> list[str]:
    """Add keys to the running server's file; returns their tokens once the server accepts them."""
    _, client, _ = server
    tokens = [keyfile.add(keys_path, k) for k in key_ids]
    wait_for(lambda: all(status_of(client, t) == 200 for t in tokens), f"keys {key_ids} accepted")
    return tokens


def post_extract(client, token: str | None) -> httpx.Response:
    headers = {"content-type": "image/png", **(auth(token) if token else {})}
    return client.post("/extract", content=IMAGE, headers=headers)


def post_match_images(client, token: str) -> httpx.Response:
    files = {"image0": ("0.png", IMAGE, "image/png"), "image1": ("1.png", IMAGE, "image/png")}
    return client.post("/match", files=files, headers=auth(token))


def post_match_features(client, token: str) -> httpx.Response:
    rng = np.random.default_rng(0)
    desc = rng.standard_normal((20, 128)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    f = wire.ExtractResult(rng.uniform(0, 60, (20, 2)).astype(np.float32), np.ones(20, np.float32), desc, (64, 48))
    body = wire.encode_match_request(f, f)
    return client.post("/match", content=body, headers={"content-type": wire.MSGPACK, **auth(token)})


PROTECTED = [
    ("POST", "/extract"),
    ("POST", "/extract/batch"),
    ("POST", "/match"),
    ("GET", "/info"),
    ("GET", "/metrics"),
    ("GET", "/docs"),
    ("GET", "/openapi.json"),
    ("GET", "/static/docs/swagger-ui.css"),
]


def assert_401(r: httpx.Response, token_sent: bool) -> None:
    assert r.status_code == 401, (r.status_code, r.text)
    challenge = r.headers["www-authenticate"]
    assert challenge.startswith("Bearer")
    assert ('error="invalid_token"' in challenge) == token_sent
    body = r.json()
    assert body["status"] == 401 and body["detail"]
    assert WRONG not in r.text


def test_requests_without_a_valid_key_get_401(server):
    _, client, _ = server
    for method, path in PROTECTED:
        headers = {"content-type": "image/png"}
        assert_401(client.request(method, path, content=IMAGE, headers=headers), token_sent=False)
        assert_401(client.request(method, path, content=IMAGE, headers={**headers, **auth(WRONG)}), token_sent=True)
        r = client.request(method, path, headers={"authorization": "Basic dXNlcjpwYXNz"})
        assert_401(r, token_sent=False)
    for path in ("/healthz", "/readyz"):
        assert client.get(path).status_code == 200


def test_refused_before_the_body_is_read(server):
    srv, _, _ = server
    with socket.create_connection(("127.0.0.1", srv.port), timeout=WAIT_S) as s:
        # a declared body of 10 MB that never comes: the answer must not wait for it
        s.sendall(b"POST /extract HTTP/1.1\r\nHost: x\r\nContent-Type: image/png\r\nContent-Length: 10000000\r\n\r\n")
        assert s.recv(4096).startswith(b"HTTP/1.1 401 ")


def test_the_right_key_is_served(server):
    _, client, token = server
    assert post_extract(client, token).status_code == 200
    assert status_of(client, token, "/info") == 200
    assert status_of(client, token, "/metrics") == 200
    assert status_of(client, token, "/openapi.json") == 200
    r = client.get("/openapi.json", headers=auth(token)).json()
    assert r["components"]["securitySchemes"]["apiKey"]["scheme"] == "bearer"
    assert r["paths"]["/healthz"]["get"]["security"] == []


def test_a_key_revoked_by_sighup(server, keys_path):
    srv, client, main = server
    (token,) = new_keys(server, keys_path, "sighup")
    lines = keys_path.read_text().splitlines(keepends=True)
    keys_path.write_text("".join(line for line in lines if not line.startswith("sighup ")))
    reloads = srv.output().count("API keys reloaded")
    srv.proc.send_signal(signal.SIGHUP)  # no request in between: only the signal can reload
    wait_for(lambda: srv.output().count("API keys reloaded") > reloads, "reload on SIGHUP")
    assert_401(client.get("/info", headers=auth(token)), token_sent=True)
    assert_401(post_extract(client, token), token_sent=True)
    assert status_of(client, main) == 200
    assert srv.proc.poll() is None


def test_a_key_revoked_by_a_file_change(server, keys_path):
    srv, client, main = server
    (token,) = new_keys(server, keys_path, "change")
    keyfile.revoke(keys_path, "change")
    wait_for(lambda: status_of(client, token) == 401, "revocation seen without a signal")
    for path in ("/extract", "/match"):
        assert_401(client.post(path, content=IMAGE, headers={"content-type": "image/png", **auth(token)}), True)
    # a file that does not parse keeps the previous keys
    good = keys_path.read_text()
    keys_path.write_text(good + "broken line with three fields\n")
    try:
        wait_for(lambda: status_of(client, main) == 200 and "API keys not reloaded" in srv.output(), "failed reload")
        assert status_of(client, main) == 200
    finally:
        keys_path.write_text(good)


def test_glfeat_keys_end_to_end(server, keys_path, capsys):
    _, client, _ = server
    glfeat = Path(sys.executable).with_name("glfeat")
    out = subprocess.run([str(glfeat), "keys", "add", "cli", "--file", str(keys_path)],
                         capture_output=True, text=True, timeout=WAIT_S)  # fmt: skip
    assert out.returncode == 0, out.stderr
    (token,) = out.stdout.split()
    assert re.fullmatch(r"[A-Za-z0-9_-]{43}", token)
    assert token not in keys_path.read_text()
    assert oct(keys_path.stat().st_mode & 0o777) == "0o600"
    wait_for(lambda: status_of(client, token) == 200, "the printed token works")
    assert post_extract(client, token).status_code == 200

    assert keyfile.main(["list", "--file", str(keys_path)]) == 0
    listed = capsys.readouterr().out.split()
    assert "cli" in listed and "main" in listed and not any(len(x) == 64 for x in listed)
    assert keyfile.main(["add", "cli", "--file", str(keys_path)]) == 2  # duplicate id
    assert "already" in capsys.readouterr().err
    assert keyfile.main(["add", "bad id", "--file", str(keys_path)]) == 2
    assert keyfile.main(["revoke", "nobody", "--file", str(keys_path)]) == 2
    assert keyfile.main(["revoke", "cli", "--file", str(keys_path)]) == 0
    assert "Traceback" not in capsys.readouterr().err
    wait_for(lambda: status_of(client, token) == 401, "the revoked token is refused")


def assert_429(r: httpx.Response) -> int:
    assert r.status_code == 429, (r.status_code, r.text)
    body = r.json()
    assert body["status"] == 429 and "3 images per 4 seconds" in body["detail"]
    retry = int(r.headers["retry-after"])
    assert 1 <= retry <= 4
    return retry


def test_quota_counts_images_per_key(server, keys_path):
    _, client, _ = server
    one, two, three, four = new_keys(server, keys_path, "q1", "q2", "q3", "q4")
    for _ in range(3):
        assert post_extract(client, one).status_code == 200
    retry = assert_429(post_extract(client, one))
    assert_429(post_match_features(client, one))
    assert post_extract(client, two).status_code == 200  # another key is unaffected
    # a pair of images costs 2: q2 is at 3 of 3
    assert post_match_images(client, two).status_code == 200
    assert_429(post_match_features(client, two))
    # a batch of 3 images costs 3
    batch = client.post("/extract/batch", content=wire.encode_images([IMAGE] * 3),
                        headers={"content-type": wire.MSGPACK, **auth(three)})  # fmt: skip
    assert batch.status_code == 200 and len(wire.decode_batch(batch.content)) == 3
    assert_429(post_extract(client, three))
    # a refused request costs nothing: 2 of 3 used, a batch of 2 refused, then 1 more still fits
    assert post_extract(client, four).status_code == 200
    assert post_extract(client, four).status_code == 200
    assert_429(client.post("/extract/batch", content=wire.encode_images([IMAGE] * 2),
                           headers={"content-type": wire.MSGPACK, **auth(four)}))  # fmt: skip
    assert post_extract(client, four).status_code == 200
    # a batch larger than the whole quota can never pass
    big = client.post("/extract/batch", content=wire.encode_images([IMAGE] * 4),
                      headers={"content-type": wire.MSGPACK, **auth(three)})  # fmt: skip
    assert big.status_code == 413 and "at most 3" in big.json()["detail"]
    # after Retry-After the key works again, with its whole quota; two feature sets cost 1
    time.sleep(retry)
    for _ in range(3):
        assert post_match_features(client, one).status_code == 200
    assert_429(post_extract(client, one))


def test_key_ids_in_access_log_and_metrics(server):
    srv, client, main = server
    assert post_extract(client, main).status_code == 200
    assert post_extract(client, None).status_code == 401
    text = client.get("/metrics", headers=auth(main)).text
    assert sample(text, "glfeat_requests_by_key_total", key_id="main", status="200") >= 1
    assert sample(text, "glfeat_requests_by_key_total", key_id="-", status="401") >= 1
    assert sample(text, "glfeat_requests_by_key_total", key_id="q1", status="429") >= 2
    assert sample(text, "glfeat_quota_rejections_total", key_id="q1") >= 2
    assert sample(text, "glfeat_quota_rejections_total", key_id="q2") >= 1

    def logged() -> bool:
        log = srv.output()
        return re.search(r"glfeat\.service\.access: POST /extract 200 key=main \d", log) is not None and (
            re.search(r"glfeat\.service\.access: POST /extract 401 key=- \d", log) is not None
        )

    wait_for(logged, "access lines with the key id")
    log = srv.output()
    assert "POST /extract 429 key=q1" in log
    leaked = [t for t in set(TOKENS) if t in log]
    assert not leaked and TOKENS


def test_metrics_public_opens_only_metrics(tmp_path, keys_path):
    srv = Server(tmp_path, "--api-keys-file", str(keys_path), "--metrics-public", "--no-warmup")
    try:
        srv.wait_ready()
        with httpx.Client(base_url=srv.url, timeout=WAIT_S) as client:
            assert client.get("/metrics").status_code == 200
            for method, path in PROTECTED:
                if path != "/metrics":
                    assert_401(client.request(method, path, content=IMAGE), token_sent=False)
    finally:
        srv.stop()


def test_docs_public_opens_only_the_docs(tmp_path, model):
    path = tmp_path / "keys"
    keyfile.add(path, "k")
    settings = Settings(api_keys_file=str(path), docs_public=True, warmup=False)
    with serve(settings, model=model, ready=False) as client:
        for url in ("/docs", "/openapi.json", "/redoc", "/static/docs/swagger-ui.css"):
            assert client.get(url).status_code == 200, url
        for url in ("/info", "/metrics"):
            assert client.get(url).status_code == 401, url


def test_anonymous_callers_share_one_quota(model):
    with serve(Settings(rate_limit="2 per 1 minute", max_delay_ms=2.0), model=model) as client:
        for _ in range(2):
            assert post_extract(client, None).status_code == 200
        r = post_extract(client, None)
        assert r.status_code == 429 and "anonymous callers" in r.json()["detail"]
        assert 1 <= int(r.headers["retry-after"]) <= 60
        assert sample(client.get("/metrics").text, "glfeat_quota_rejections_total", key_id="-") == 1


def test_start_checks(tmp_path):
    missing = {"GLFEAT_WEIGHTS": str(tmp_path / "no-weights.pth"), "GLFEAT_ALLOW_RANDOM_WEIGHTS": "0"}
    bad_keys = tmp_path / "bad-keys"
    bad_keys.write_text("# a comment\n\nok " + "0" * 64 + "\nnot-a-hash xyz\n")
    open_off_loopback = Server(tmp_path, host="0.0.0.0", env=missing)  # refused before the (missing) model loads
    bad_file = Server(tmp_path, "--api-keys-file", str(bad_keys), env=missing)
    bad_rate = Server(tmp_path, "--rate-limit", "lots/fortnight", env=missing)
    allowed = Server(tmp_path, "--allow-unauthenticated", "--no-warmup", host="0.0.0.0")
    try:
        assert open_off_loopback.exit_code() == 2
        message = open_off_loopback.output()
        for hint in ("--api-keys-file", "GLFEAT_API_KEYS_FILE", "--allow-unauthenticated", "GLFEAT_ALLOW_UNAUTH"):
            assert hint in message
        assert "GLFEAT_WEIGHTS" not in message and "Traceback" not in message
        assert bad_file.exit_code() == 2
        assert f"{bad_keys}, line 4" in bad_file.output() and "Traceback" not in bad_file.output()
        assert bad_rate.exit_code() == 2
        assert "invalid rate_limit 'lots/fortnight'" in bad_rate.output()
        allowed.wait_ready()
        assert httpx.get(allowed.url + "/info", timeout=WAIT_S).status_code == 200
        assert "WITHOUT API keys" in allowed.output()
    finally:
        for srv in (open_off_loopback, bad_file, bad_rate, allowed):
            srv.stop()
