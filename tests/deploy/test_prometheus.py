"""A real Prometheus (Debian's package) scrapes a real service process with the project's scrape config and rules;
every PromQL expression of the Grafana dashboard and of the alert rules is evaluated through Prometheus's HTTP API.

- API keys: a keys file made by ``glfeat keys add`` in a temporary folder, with the key ``prometheus`` (its token
  written to a file the way docker-compose.yml's header makes it, ``glfeat keys add ... > token-file``) and a client
  key for the traffic;
- the service: ``python -m glfeat_service`` on a free loopback port, the shipped weights, CPU, that keys file, JSON
  logs (as in the compose file);
- Prometheus: its own process on another free loopback port (never the package's 9090 service), a temporary storage
  folder, and a copy of docker/prometheus/prometheus.yml whose discovery is replaced by the service's address, whose
  bearer ``credentials_file`` is the token file and whose intervals are 1 s, so that a few seconds give several
  scrapes and rule evaluations;
- traffic: a bounded set of good requests (small images) and bad ones (400, 404, 415, 422), so that the success,
  batch and error series exist;
- then: every dashboard expression returns data (device memory may be empty on CPU, but its metric must be
  exported), every rule expression is valid and those alerts that must not fire here return nothing, every rule
  evaluates without error, and every metric name in the dashboard and the rules is one the service exports;
- and the keys are needed: /metrics without the token, or with a wrong one, is 401, also for a Prometheus scraping
  with the project's config but no valid token (target down, the 401 as its last error).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import hashlib
import json
import math
import os
import re
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np
import pytest

httpx = pytest.importorskip("httpx")
yaml = pytest.importorskip("yaml", reason="PyYAML is needed to rewrite the Prometheus configuration")

REPO = Path(__file__).resolve().parents[2]
PROM_DIR = REPO / "docker" / "prometheus"
DASHBOARD = REPO / "docker" / "grafana" / "dashboards" / "glfeat.json"
#: Where the compose file mounts Prometheus's token (its secret glfeat_prometheus_token).
COMPOSE_TOKEN_FILE = "/run/secrets/glfeat_prometheus_token"
#: `glfeat ...` with this interpreter (the tree's installed distributions), wherever the console script is.
GLFEAT_CLI = [sys.executable, "-c", "import sys; from glfeat.cli import main; sys.exit(main())"]

# Grafana's macros and the dashboard's variable, as Grafana would expand them for "All" replicas.
GRAFANA_SUBSTITUTIONS = {"$__rate_interval": "30s", "$__interval": "5s", "$__range": "5m", "$instance": ".*"}
# Exported only by CUDA replicas: the expressions on them may be empty on this CPU service.
CUDA_ONLY = {"glfeat_device_memory_bytes"}
# Alerts whose condition depends on wall-clock speed (latency objective): only checked to evaluate.
TIMING_ALERTS = {"GLFeatLatencyObjectiveBreached"}
# Every wait below is bounded.
START_TIMEOUT_S = 180.0
DATA_TIMEOUT_S = 90.0


def _wait(predicate, timeout_s: float, what: str, proc: subprocess.Popen | None = None, log: Path | None = None):
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"{what}: the process exited with {proc.returncode}\n{_tail(log)}")
        try:
            last = predicate()
            if last:
                return last
        except (httpx.HTTPError, KeyError, ValueError, IndexError) as err:
            last = err
        time.sleep(0.25)
    pytest.fail(f"timed out after {timeout_s:.0f}s waiting for {what} (last: {last!r})\n{_tail(log)}")


def _tail(log: Path | None, lines: int = 40) -> str:
    if log is None or not log.is_file():
        return ""
    return "\n".join(log.read_text(errors="replace").splitlines()[-lines:])


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=30)


def _png(width: int, height: int, seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    image = cv2.GaussianBlur(rng.integers(0, 256, (height, width, 3), dtype=np.uint8), (5, 5), 0)
    ok, data = cv2.imencode(".png", image)
    assert ok
    return data.tobytes()


def _bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def glfeat_keys_add(key_id: str, keys_file: Path, token_file: Path) -> str:
    """``glfeat keys add KEY_ID --file KEYS_FILE > TOKEN_FILE``, as a user would paste it; returns the token."""
    with open(token_file, "w") as out:
        result = subprocess.run([*GLFEAT_CLI, "keys", "add", key_id, "--file", str(keys_file)], stdout=out,
                                stderr=subprocess.PIPE, text=True, timeout=60, check=False)  # fmt: skip
    assert result.returncode == 0, result.stderr
    token = token_file.read_text()
    assert token.endswith("\n") and token.strip() and token.count("\n") == 1, "one token line on stdout"
    return token.strip()


# --------------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("glfeat-deploy")


@pytest.fixture(scope="module")
def keys(workdir) -> dict:
    """A keys file with the keys ``prometheus`` (token in ``prometheus-token``, the compose layout) and ``tests``."""
    folder = workdir / "secrets"
    folder.mkdir()
    keys_file = folder / "api-keys"
    out = {"file": keys_file, "prometheus_token_file": folder / "prometheus-token"}
    out["prometheus"] = glfeat_keys_add("prometheus", keys_file, out["prometheus_token_file"])
    out["tests"] = glfeat_keys_add("tests", keys_file, folder / "tests-token")
    # the file holds ids and hashes only: `<key-id> <sha256-hex of the token>`, never a token
    lines = [line.split() for line in keys_file.read_text().splitlines() if line.strip()]
    assert lines == [[k, hashlib.sha256(out[k].encode()).hexdigest()] for k in ("prometheus", "tests")], lines
    assert out["prometheus"] not in keys_file.read_text() and out["tests"] not in keys_file.read_text()
    return out


@pytest.fixture(scope="module")
def client_headers(keys) -> dict[str, str]:
    return _bearer(keys["tests"])


@pytest.fixture(scope="module")
def service(workdir, free_port, keys):
    """A real service process (uvicorn) on a free loopback port with the keys file; yields its base URL."""
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("GLFEAT_")}
    env.update(
        GLFEAT_HOST="127.0.0.1",
        GLFEAT_PORT=str(port),
        GLFEAT_DEVICE="cpu",
        GLFEAT_TORCH_THREADS="1",
        GLFEAT_DECODE_WORKERS="2",
        GLFEAT_MAX_BATCH_SIZE="4",
        GLFEAT_MAX_DELAY_MS="20",
        GLFEAT_API_KEYS_FILE=str(keys["file"]),
        GLFEAT_LOG_FORMAT="json",
        GLFEAT_LOG_LEVEL="info",
        OMP_NUM_THREADS="1",
    )
    log = workdir / "service.log"
    with open(log, "w") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "glfeat_service"], cwd=REPO, env=env, stdout=out, stderr=subprocess.STDOUT
        )
    url = f"http://127.0.0.1:{port}"
    try:
        with httpx.Client(base_url=url, timeout=10) as client:
            _wait(lambda: client.get("/readyz").status_code == 200, START_TIMEOUT_S, "the service's /readyz", proc, log)
        yield url
    finally:
        _stop(proc)


def project_config(token_file: Path) -> dict:
    """docker/prometheus/prometheus.yml with the glfeat job's bearer token read from ``token_file`` instead of the
    compose secret, and the rules files by absolute path."""
    config = yaml.safe_load((PROM_DIR / "prometheus.yml").read_text())
    jobs = {job["job_name"]: job for job in config["scrape_configs"]}
    authorization = jobs["glfeat"]["authorization"]
    assert authorization == {"type": "Bearer", "credentials_file": COMPOSE_TOKEN_FILE}, authorization
    authorization["credentials_file"] = str(token_file)
    config["rule_files"] = [str(PROM_DIR / name) for name in config["rule_files"]]
    return config


@pytest.fixture(scope="module")
def test_config(workdir, service, free_port, promtool_bin, keys) -> tuple[Path, str]:
    """docker/prometheus/prometheus.yml with the discovery pointed at the test service, the token file of the key
    ``prometheus`` and 1 s intervals."""
    config = project_config(keys["prometheus_token_file"])
    prom_address = f"127.0.0.1:{free_port()}"
    config["global"].update(scrape_interval="1s", scrape_timeout="1s", evaluation_interval="1s")
    jobs = {job["job_name"]: job for job in config["scrape_configs"]}
    glfeat = jobs["glfeat"]
    (dns,) = glfeat.pop("dns_sd_configs")
    # The name a DNS answer would carry, so that the project's relabelling (replica = DNS name) is what runs.
    glfeat["static_configs"] = [
        {"targets": [service.removeprefix("http://")], "labels": {"__meta_dns_name": dns["names"][0]}}
    ]
    jobs["prometheus"]["static_configs"] = [{"targets": [prom_address]}]
    path = workdir / "prometheus.yml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    check = subprocess.run([promtool_bin, "check", "config", str(path)], capture_output=True, text=True, timeout=60)
    assert check.returncode == 0, check.stdout + check.stderr
    return path, prom_address


@pytest.fixture(scope="module")
def prometheus(workdir, test_config, prometheus_bin):
    """Our own Prometheus process; yields an httpx client on its API."""
    config, address = test_config
    with run_prometheus(prometheus_bin, config, address, workdir / "tsdb", workdir / "prometheus.log") as client:
        yield client


@contextlib.contextmanager
def run_prometheus(prometheus_bin: str, config: Path, address: str, storage: Path, log: Path):
    """A Prometheus process on ``address``; yields an httpx client on its API (``.proc`` and ``.log`` set)."""
    assert not address.endswith(":9090")
    with open(log, "w") as out:
        proc = subprocess.Popen(
            [
                prometheus_bin,
                f"--config.file={config}",
                f"--storage.tsdb.path={storage}",
                f"--web.listen-address={address}",
                "--log.level=warn",
            ],
            cwd=storage.parent,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    try:
        with httpx.Client(base_url=f"http://{address}", timeout=10) as client:
            _wait(lambda: client.get("/-/ready").status_code == 200, START_TIMEOUT_S, "Prometheus /-/ready", proc, log)
            client.proc, client.log = proc, log
            yield client
    finally:
        _stop(proc)


def query(prom, expr: str) -> dict:
    response = prom.get("/api/v1/query", params={"query": expr})
    body = response.json()
    assert response.status_code == 200 and body["status"] == "success", f"{expr}\n{json.dumps(body)[:2000]}"
    return body["data"]


def _value(prom, expr: str) -> float | None:
    result = query(prom, expr)["result"]
    return float(result[0]["value"][1]) if result else None


def _service_counter(url: str, name: str, headers: dict[str, str]) -> float:
    response = httpx.get(f"{url}/metrics", headers=headers, timeout=10)
    assert response.status_code == 200, response.text[:300]
    text = response.text
    return sum(float(line.split()[-1]) for line in text.splitlines() if line.startswith(name + " ") or
               line.startswith(name + "{"))  # fmt: skip


def _send_round(client: httpx.Client, images: list[bytes], sent: dict) -> None:
    """One of each: concurrent /extract (batches of several), /extract/batch, /match, and the bad requests."""

    def extract(data: bytes) -> int:
        return client.post("/extract", content=data, headers={"Content-Type": "image/png"}).status_code

    with concurrent.futures.ThreadPoolExecutor(4) as pool:
        codes = list(pool.map(extract, images))
    assert codes == [200] * len(images)
    files = [("images", (f"{i}.png", images[i], "image/png")) for i in range(3)]
    response = client.post("/extract/batch", files=files)
    assert response.status_code == 200, response.text
    pair = {"image0": ("a.png", images[0], "image/png"), "image1": ("b.png", images[1], "image/png")}
    response = client.post("/match", files=pair)
    assert response.status_code == 200, response.text
    sent["images"] += len(images) + 3 + 2
    png = {"Content-Type": "image/png"}
    bad = [
        ("post", "/extract", {"content": b"not an image", "headers": png}, 400),
        ("post", "/extract", {"content": images[0], "headers": {"Content-Type": "text/plain"}}, 415),
        ("post", "/extract?no_such_option=1", {"content": images[0], "headers": png}, 422),
        ("post", "/extract/batch", {"content": b"a,b", "headers": {"Content-Type": "text/csv"}}, 415),
        ("get", "/no-such-endpoint", {}, 404),
    ]
    for method, path, kw, status in bad:
        response = getattr(client, method)(path, **kw)
        assert response.status_code == status, (path, response.status_code, response.text[:300])
        sent["bad"][str(status)] = sent["bad"].get(str(status), 0) + 1


def _scraped(prometheus, service, headers) -> None:
    """Wait until Prometheus holds the service's current request and image counts."""
    api = 'glfeat_requests_total{endpoint=~"/extract|/extract/batch|/match|other"}'
    want_images = _service_counter(service, "glfeat_images_total", headers)
    want_requests = _service_counter(service, api, headers)

    def caught_up() -> bool:
        images = _value(prometheus, "sum(glfeat_images_total)") or 0
        requests = _value(prometheus, f"sum({api})") or 0
        return images >= want_images and requests >= want_requests

    _wait(caught_up, DATA_TIMEOUT_S, "Prometheus to scrape the traffic", prometheus.proc, prometheus.log)


@pytest.fixture(scope="module")
def traffic(service, prometheus, client_headers) -> dict:
    """Bounded traffic in two rounds with a scrape between them (so every counter rises between two samples and
    every rate is positive), after Prometheus has scraped the idle service twice; returns what was sent."""
    _wait(lambda: (_value(prometheus, 'count_over_time(up{job="glfeat"}[1m])') or 0) >= 2, DATA_TIMEOUT_S,
          "two scrapes of the idle service", prometheus.proc, prometheus.log)  # fmt: skip
    images = [_png(64 + 16 * (i % 3), 48 + 16 * (i % 2), i) for i in range(4)]
    sent = {"images": 0, "bad": {}}
    with httpx.Client(base_url=service, timeout=60, headers=client_headers) as client:
        for _ in range(2):
            _send_round(client, images, sent)
            _scraped(prometheus, service, client_headers)
    t_sent = time.time()
    _wait(lambda: _rules_evaluated_since(prometheus, t_sent), DATA_TIMEOUT_S, "the rules to be evaluated",
          prometheus.proc, prometheus.log)  # fmt: skip
    assert _service_counter(service, "glfeat_images_total", client_headers) >= sent["images"]
    return sent


def _rules(prom) -> list[dict]:
    body = prom.get("/api/v1/rules").json()
    assert body["status"] == "success"
    return [rule for group in body["data"]["groups"] for rule in group["rules"]]


def _rules_evaluated_since(prom, t: float) -> bool:
    rules = _rules(prom)
    stamps = [r.get("lastEvaluation", "") for r in rules]
    # RFC 3339 in UTC with nanoseconds ("0001-01-01T00:00:00Z" before the first evaluation); whole seconds suffice
    parsed = [datetime.strptime(s[:19], "%Y-%m-%dT%H:%M:%S").replace(tzinfo=UTC).timestamp() for s in stamps]
    return len(parsed) == len(rules) > 0 and min(parsed) > t + 1


# ---------------------------------------------------------------------------------------- expressions to check
def dashboard_expressions() -> list[tuple[str, str]]:
    """(panel title / refId, PromQL with Grafana's macros expanded) for every target of every panel."""
    dashboard = json.loads(DASHBOARD.read_text())
    out = []

    def walk(panels):
        for panel in panels:
            walk(panel.get("panels", []))
            for target in panel.get("targets", []):
                out.append((f"{panel['title']} / {target['refId']}", expand(target["expr"])))

    walk(dashboard["panels"])
    return out


def expand(expr: str) -> str:
    for macro, value in sorted(GRAFANA_SUBSTITUTIONS.items(), key=lambda kv: -len(kv[0])):
        expr = expr.replace(macro, value)
    assert "$" not in expr, f"unexpanded Grafana variable in {expr}"
    return expr


def rule_expressions() -> list[tuple[str, str]]:
    rules = yaml.safe_load((PROM_DIR / "rules.yml").read_text())
    return [(r.get("alert") or r["record"], r["expr"]) for g in rules["groups"] for r in g["rules"]]


def metric_names(expr: str) -> set[str]:
    return set(re.findall(r"\b((?:glfeat|process)_[a-z_]+)\b", expr))


# ------------------------------------------------------------------------------------------------------ tests
def test_promtool_checks_the_project_files(promtool_bin, tmp_path):
    """promtool on the project's config (its token file, the compose secret, replaced by one that exists: promtool
    checks that it does) and rules."""
    token_file = tmp_path / "prometheus-token"
    token_file.write_text("placeholder\n")
    path = tmp_path / "prometheus.yml"
    path.write_text(yaml.safe_dump(project_config(token_file), sort_keys=False))
    config = subprocess.run([promtool_bin, "check", "config", str(path)],
                            capture_output=True, text=True, timeout=60)  # fmt: skip
    assert config.returncode == 0, config.stdout + config.stderr
    assert "1 rule files found" in config.stdout + config.stderr
    token_file.unlink()
    missing = subprocess.run([promtool_bin, "check", "config", str(path)],
                             capture_output=True, text=True, timeout=60)  # fmt: skip
    assert missing.returncode != 0 and str(token_file) in missing.stdout + missing.stderr, "promtool checks the file"
    rules = subprocess.run([promtool_bin, "check", "rules", str(PROM_DIR / "rules.yml")],
                           capture_output=True, text=True, timeout=60)  # fmt: skip
    assert rules.returncode == 0, rules.stdout + rules.stderr
    assert f"{len(rule_expressions())} rules found" in rules.stdout + rules.stderr


def test_targets_are_scraped_with_the_project_relabelling(prometheus, traffic):
    """The scrapes succeed with the bearer token of the key ``prometheus`` (a /metrics that needs a key)."""
    targets = prometheus.get("/api/v1/targets").json()["data"]["activeTargets"]
    glfeat = [t for t in targets if t["labels"]["job"] == "glfeat"]
    assert len(glfeat) == 1 and glfeat[0]["health"] == "up" and not glfeat[0]["lastError"], glfeat
    assert glfeat[0]["labels"]["replica"] == "glfeat"  # from __meta_dns_name, as in the compose stack
    assert {t["labels"]["job"] for t in targets} == {"glfeat", "prometheus"}
    assert all(t["health"] == "up" for t in targets), targets


def test_dashboard_expressions_return_data(prometheus, traffic, service, client_headers):
    exported = _exported_names(service, client_headers)
    empty = []
    for name, expr in dashboard_expressions():
        unknown = {m for m in metric_names(expr) if m not in exported}
        assert not unknown, f"{name}: the service does not export {unknown}"
        result = query(prometheus, expr)["result"]
        if not result:
            if metric_names(expr) <= CUDA_ONLY:
                continue  # CUDA replicas only; its metric is exported (checked above)
            empty.append(f"{name}: {expr}")
    assert not empty, "dashboard expressions without data:\n" + "\n".join(empty)

    # The main panels carry numbers, not only series: traffic arrived between scrapes.
    assert _value(prometheus, expand('sum(rate(glfeat_images_total{job="glfeat"}[$__rate_interval]))')) > 0
    p95 = _value(prometheus, expand(
        'histogram_quantile(0.95, sum by (le) (rate(glfeat_request_duration_seconds_bucket{endpoint="/extract"}'
        "[$__rate_interval])))"))  # fmt: skip
    assert p95 is not None and math.isfinite(p95) and p95 > 0
    statuses = {r["metric"]["status"] for r in query(prometheus, "sum by (status) (glfeat_requests_total)")["result"]}
    assert {"200", *traffic["bad"]} <= statuses
    buckets = query(prometheus, expand(next(e for n, e in dashboard_expressions() if n.startswith("Batch size"))))
    assert len(buckets["result"]) > 2  # one series per le: a distribution, not a single number


def test_dashboard_variable_query(prometheus, traffic, service):
    dashboard = json.loads(DASHBOARD.read_text())
    for variable in dashboard["templating"]["list"]:
        match = re.fullmatch(r"label_values\((.+),\s*(\w+)\)", variable["definition"])
        assert match, variable["definition"]
        selector, label = match.groups()
        values = {r["metric"][label] for r in query(prometheus, selector)["result"]}
        assert service.removeprefix("http://") in values


def test_rule_expressions_are_valid_and_quiet(prometheus, traffic, service, client_headers):
    exported = _exported_names(service, client_headers)
    for name, expr in rule_expressions():
        unknown = {m for m in metric_names(expr) if m not in exported}
        assert not unknown, f"{name}: the service does not export {unknown}"
        result = query(prometheus, expr)["result"]
        if name not in TIMING_ALERTS:
            assert result == [], f"{name} fires on a healthy service: {result}"
    for rule in _rules(prometheus):
        assert rule["health"] == "ok" and not rule.get("lastError"), rule
        if rule["name"] not in TIMING_ALERTS:
            assert rule.get("alerts", []) == [], rule


def test_alert_expressions_fire_when_they_should(prometheus, traffic):
    """The same expressions with the thresholds at zero (a PromQL rewrite, no waiting) select the live series:
    the label matchers and the joins are right, not only the syntax."""
    rules = dict(rule_expressions())
    latency = rules["GLFeatLatencyObjectiveBreached"].replace(") > 1", ") >= 0")
    assert query(prometheus, latency)["result"], latency
    errors = rules["GLFeatHighErrorRate"].replace('status=~"5.."', 'status=~"4.."').replace(") > 0.05", ") >= 0")
    assert query(prometheus, errors)["result"], errors
    down = rules["GLFeatTargetDown"].replace("== 0", "== 1")
    assert query(prometheus, down)["result"]
    saturated = rules["GLFeatQueueSaturated"].replace('status="503"', 'status=~"4.."').replace("> 0\n", ">= 0\n")
    assert query(prometheus, saturated)["result"], saturated
    not_ready = rules["GLFeatNotReady"].replace("== 0", "== 1")
    assert query(prometheus, not_ready)["result"]
    restarted = rules["GLFeatInferenceProcessRestarted"].replace("> 0", ">= 0")
    assert query(prometheus, restarted)["result"], restarted


def _exported_names(url: str, headers: dict[str, str]) -> set[str]:
    """Every metric and sample name in the service's /metrics (HELP lines included, so labelled metrics without
    samples yet, such as the CUDA memory gauges on a CPU service, count)."""
    names = set()
    response = httpx.get(f"{url}/metrics", headers=headers, timeout=10)
    assert response.status_code == 200, response.text[:300]
    for line in response.text.splitlines():
        if line.startswith("# HELP ") or line.startswith("# TYPE "):
            names.add(line.split()[2])
        elif line and not line.startswith("#"):
            names.add(re.split(r"[{\s]", line, maxsplit=1)[0])
    return names


def _assert_refused(response: httpx.Response, challenge: str) -> None:
    """The service's 401: its error body and a bearer challenge."""
    assert response.status_code == 401, (response.status_code, response.text[:300])
    assert response.headers["WWW-Authenticate"].startswith(challenge), response.headers
    body = response.json()
    assert body["status"] == 401 and body["request_id"] == response.headers["X-Request-ID"], body


def test_the_service_needs_a_key(service, keys):
    """What the keys file changes on the running service: /metrics and the API need the token; the probes do not."""
    with httpx.Client(base_url=service, timeout=30) as client:
        for path in ("/healthz", "/readyz"):  # Docker's health check and the Kubernetes probes send no key
            assert client.get(path).status_code == 200, path
        _assert_refused(client.get("/metrics"), "Bearer")
        _assert_refused(client.get("/metrics", headers=_bearer("not-a-key")), 'Bearer error="invalid_token"')
        assert client.get("/metrics", headers=_bearer(keys["prometheus"])).status_code == 200
        image = _png(64, 48, 1)
        png = {"Content-Type": "image/png"}
        _assert_refused(client.post("/extract", content=image, headers=png), "Bearer")
        _assert_refused(client.get("/no-such-endpoint"), "Bearer")  # unknown paths too: nothing is probed
        response = client.post("/extract", content=image, headers={**png, **_bearer(keys["tests"])})
        assert response.status_code == 200, response.text[:300]


def test_a_scrape_without_the_token_is_refused(service, keys, prometheus_bin, workdir, free_port):
    """Prometheus with the project's config but a wrong token file, and a copy of the job without any authorization:
    both targets are down, with the service's 401 as the last error."""
    wrong = workdir / "wrong-token"
    wrong.write_text("not-the-prometheus-token\n")
    config = project_config(wrong)
    config["global"].update(scrape_interval="1s", scrape_timeout="1s", evaluation_interval="1s")
    config["rule_files"] = []
    glfeat = next(job for job in config["scrape_configs"] if job["job_name"] == "glfeat")
    glfeat.pop("dns_sd_configs")
    glfeat["static_configs"] = [{"targets": [service.removeprefix("http://")]}]
    anonymous = {k: v for k, v in glfeat.items() if k != "authorization"} | {"job_name": "glfeat-anonymous"}
    config["scrape_configs"] = [glfeat, anonymous]
    path = workdir / "prometheus-refused.yml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    storage, log = workdir / "tsdb-refused", workdir / "prometheus-refused.log"
    with run_prometheus(prometheus_bin, path, f"127.0.0.1:{free_port()}", storage, log) as prom:

        def refused() -> dict | None:
            targets = prom.get("/api/v1/targets").json()["data"]["activeTargets"]
            errors = {t["labels"]["job"]: t["lastError"] for t in targets if t["health"] == "down"}
            return errors if len(errors) == 2 else None

        errors = _wait(refused, DATA_TIMEOUT_S, "both targets to be scraped and refused", prom.proc, prom.log)
    assert set(errors) == {"glfeat", "glfeat-anonymous"}
    assert all("401" in error for error in errors.values()), errors


def test_nginx_balancer_in_front_of_the_service(service, nginx_bin, workdir, free_port, client_headers):
    """The compose file's nginx config, run for real: one upstream is the service, the other a port where nothing
    listens (a replica that is down). Every request still succeeds (proxy_next_upstream), /metrics stays
    per-replica (404 through the balancer), the client's Authorization reaches the service and the service's 401 the
    client, and one request id runs through: the client's, or nginx's own when it sends none, in nginx's access log,
    the service's JSON log line and the response."""
    text = (REPO / "docker" / "nginx" / "nginx.conf").read_text()
    lb_port, dead_port = free_port(), free_port()
    text = text.replace("server glfeat:8000", f"server {service.removeprefix('http://')}")
    text = text.replace("server glfeat-gpu1:8000", f"server 127.0.0.1:{dead_port}")
    text = text.replace("listen 8080;", f"listen 127.0.0.1:{lb_port};")
    assert str(dead_port) in text and str(lb_port) in text
    conf = workdir / "nginx.conf"
    conf.write_text(text)
    log = workdir / "nginx.log"
    with open(log, "w") as out:
        proc = subprocess.Popen(
            [nginx_bin, "-p", str(workdir), "-c", str(conf), "-g", f"daemon off; pid {workdir}/nginx.pid;"],
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    png = {"Content-Type": "image/png"}
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{lb_port}", timeout=60) as client:
            _wait(lambda: client.get("/nginx-health").status_code == 200, START_TIMEOUT_S, "nginx", proc, log)
            image = _png(64, 48, 0)
            for i in range(4):
                request_id = f"deploy-test-{i}"
                headers = {**png, **client_headers, "X-Request-ID": request_id}
                response = client.post("/extract", content=image, headers=headers)
                assert response.status_code == 200, response.text[:300]
                assert response.headers["X-GLFeat-Wire-Version"]
                assert response.headers["X-Request-ID"] == request_id
            assert client.get("/readyz").status_code == 200  # open, as for the replicas' health checks
            assert client.get("/metrics", headers=client_headers).status_code == 404
            bad = client.post("/extract", content=b"x", headers={**png, **client_headers})
            assert bad.status_code == 400 and bad.json()["status"] == 400  # the service's error body, not nginx's
            _assert_refused(client.post("/extract", content=image, headers=png), "Bearer")
            wrong = {**png, "Authorization": "Bearer not-a-key"}
            _assert_refused(client.post("/extract", content=image, headers=wrong), 'Bearer error="invalid_token"')

            response = client.post("/extract", content=image, headers={**png, **client_headers})
            assert response.status_code == 200, response.text[:300]
            generated = response.headers["X-Request-ID"]
            assert re.fullmatch(r"[0-9a-f]{32}", generated), generated

            def logged() -> bool:
                in_nginx = f"request_id={generated}" in log.read_text()
                access = [json.loads(line) for line in (workdir / "service.log").read_text().splitlines()
                          if line.startswith("{") and generated in line]  # fmt: skip
                return in_nginx and any(
                    line["request_id"] == generated and "key=tests" in line["message"] for line in access
                )

            _wait(logged, DATA_TIMEOUT_S, "the request id in nginx's and the service's logs", proc, log)
    finally:
        _stop(proc)
