"""The deployment files without a Docker engine: real checkers where a registry has one (hadolint for the Dockerfile,
Docker Compose v2's ``config`` for the compose file, ``nginx -t`` for the balancer), and structural checks in Python
of what the checkers do not know about (non-root user, health check on /readyz, dependency layer first, weights in
the image, the replicas that Prometheus scrapes and nginx balances, the Kubernetes manifests).
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
DOCKER = REPO / "docker"
yaml = pytest.importorskip("yaml", reason="PyYAML is needed to read the compose, Prometheus and Kubernetes files")

DOCKERFILE = DOCKER / "Dockerfile"
COMPOSE_FILE = REPO / "docker-compose.yml"
NGINX_CONF = DOCKER / "nginx" / "nginx.conf"
K8S = DOCKER / "k8s"
PROFILES = ("gpu", "multi-gpu", "cpu")
CONTAINER_UID = 10001
SOURCE_DIRS = ("glfeat", "service", "clients/glfeat_client")


# ---------------------------------------------------------------------------------------------------- Dockerfile
def parse_dockerfile(path: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) pairs, continuation lines joined, comments and blank lines dropped."""
    instructions, current = [], ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not current and (not line or line.startswith("#")):
            continue
        if current and line.startswith("#"):  # comment inside a continued instruction
            continue
        if line.endswith("\\"):
            current += line[:-1] + " "
            continue
        current += line
        keyword, _, rest = current.partition(" ")
        instructions.append((keyword.upper(), rest.strip()))
        current = ""
    assert not current, "the Dockerfile ends inside a continued line"
    return instructions


def stages(instructions):
    """[(stage name, [instructions of the stage])]."""
    out = []
    for keyword, args in instructions:
        if keyword == "FROM":
            words = args.split()
            name = words[words.index("AS") + 1] if "AS" in words else str(len(out))
            out.append((name, []))
        elif out:
            out[-1][1].append((keyword, args))
    return out


def exec_form(args: str) -> list[str] | None:
    """The JSON array of an exec-form instruction, or None for shell form."""
    try:
        value = json.loads(args)
    except json.JSONDecodeError:
        return None
    return value if isinstance(value, list) and all(isinstance(v, str) for v in value) else None


def copy_sources(args: str) -> list[str]:
    words = [w for w in shlex.split(args) if not w.startswith("--")]
    return words[:-1]


def hadolint(hadolint_bin, path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [hadolint_bin, "--no-color", "--config", str(DOCKER / "hadolint.yaml"), str(path)],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip


def test_hadolint(hadolint_bin, tmp_path):
    result = hadolint(hadolint_bin, DOCKERFILE)
    assert result.returncode == 0, result.stdout + result.stderr
    # the same checker on a broken copy: shell-form entrypoint and root user
    broken = tmp_path / "Dockerfile"
    text = DOCKERFILE.read_text().replace(
        'ENTRYPOINT ["python", "-m", "glfeat_service"]', "ENTRYPOINT python -m glfeat_service"
    )
    broken.write_text(text.replace("USER 10001:10001", "USER root"))
    result = hadolint(hadolint_bin, broken)
    assert result.returncode != 0 and "DL3025" in result.stdout and "DL3002" in result.stdout, result.stdout


def test_dockerfile_is_multi_stage_with_non_root_runtime():
    all_stages = stages(parse_dockerfile(DOCKERFILE))
    names = [name for name, _ in all_stages]
    assert names[:1] == ["builder"] and names[-1] == "runtime", names
    runtime = all_stages[-1][1]
    copies_from_builder = [a for k, a in runtime if k == "COPY" and "--from=builder" in a]
    assert any("/opt/venv" in a for a in copies_from_builder), "the runtime stage must take the venv from the builder"
    assert not any(k == "RUN" and "pip install" in a for k, a in runtime), "no pip install in the runtime stage"
    users = [a for k, a in runtime if k == "USER"]
    assert users, "the runtime stage must switch to a non-root USER"
    user = users[-1].split(":")[0]
    assert user not in ("root", "0"), users[-1]
    assert user in (str(CONTAINER_UID), "glfeat")
    assert any(k == "RUN" and f"--uid {CONTAINER_UID}" in a for k, a in runtime), "the user must exist in the image"


def test_dockerfile_healthcheck_entrypoint_and_port():
    runtime = stages(parse_dockerfile(DOCKERFILE))[-1][1]
    health = [a for k, a in runtime if k == "HEALTHCHECK"]
    assert len(health) == 1, health
    command = health[0].split(" CMD ", 1)[1]
    argv = exec_form(command)
    assert argv == ["glfeat-healthcheck"], command
    installed = [a for k, a in runtime if k == "COPY" and a.endswith("/usr/local/bin/glfeat-healthcheck")]
    assert installed and "docker/healthcheck.py" in installed[0] and "--chmod=0755" in installed[0]
    assert "/readyz" in (DOCKER / "healthcheck.py").read_text()

    entry = [a for k, a in runtime if k == "ENTRYPOINT"]
    assert len(entry) == 1 and exec_form(entry[0]) == ["python", "-m", "glfeat_service"], entry
    assert not any(k == "CMD" and exec_form(a) is None for k, a in runtime), "CMD must be exec form too"
    assert (REPO / "service" / "__main__.py").is_file() or pytest.skip("service/__main__.py not written yet")

    env = " ".join(a for k, a in runtime if k == "ENV")
    assert "GLFEAT_HOST=0.0.0.0" in env and "GLFEAT_PORT=8000" in env
    assert [a for k, a in runtime if k == "EXPOSE"] == ["8000"]


def test_healthcheck_script_probes_readyz(free_port):
    """The script exits 0 only for a 200 from /readyz: run it against a tiny local server answering 503 then 200."""
    import http.server
    import threading

    answers = [503, 200]
    seen = []

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            seen.append(self.path)
            self.send_response(answers.pop(0) if answers else 500)
            self.end_headers()

        def log_message(self, *args):
            pass

    port = free_port()
    server = http.server.ThreadingHTTPServer(("127.0.0.1", port), Handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        env = {"GLFEAT_PORT": str(port), "PATH": "/usr/bin:/bin"}
        cmd = [sys.executable, str(DOCKER / "healthcheck.py")]
        first = subprocess.run(cmd, env=env, capture_output=True, timeout=30, check=False)
        second = subprocess.run(cmd, env=env, capture_output=True, timeout=30, check=False)
    finally:
        server.shutdown()
        server.server_close()
    assert (first.returncode, second.returncode) == (1, 0)
    assert seen == ["/readyz", "/readyz"]
    closed = subprocess.run(cmd, env={"GLFEAT_PORT": str(port)}, capture_output=True, timeout=30, check=False)
    assert closed.returncode == 1  # nothing listening


def test_dependency_layer_comes_before_the_source():
    builder = stages(parse_dockerfile(DOCKERFILE))[0][1]
    steps = [(k, a) for k, a in builder if k in ("COPY", "RUN")]

    def first(pred):
        return next(i for i, (k, a) in enumerate(steps) if pred(k, a))

    torch_step = first(lambda k, a: k == "RUN" and "torch==" in a)
    deps_step = first(lambda k, a: k == "RUN" and "pip install -r" in a)
    source_step = first(lambda k, a: k == "COPY" and any(s.rstrip("/") in SOURCE_DIRS for s in copy_sources(a)))
    install_step = first(lambda k, a: k == "RUN" and "pip install --no-deps" in a)
    assert torch_step < deps_step < source_step < install_step
    before_source = [s for k, a in steps[:source_step] if k == "COPY" for s in copy_sources(a)]
    assert set(before_source) <= {"docker/deps.py", "pyproject.toml", "README.md", "clients/pyproject.toml",
                                  "clients/README.md"}, before_source  # fmt: skip


def test_deps_script_lists_the_runtime_requirements():
    sys.path.insert(0, str(DOCKER))
    try:
        import deps
    finally:
        sys.path.remove(str(DOCKER))
    reqs = deps.requirements([str(REPO / "pyproject.toml"), str(REPO / "clients" / "pyproject.toml")])
    names = {deps.requirement_name(r) for r in reqs}
    assert "torch" not in names and "glfeat" not in names and "glfeat-client" not in names
    assert {"fastapi", "uvicorn", "numpy", "msgpack", "prometheus-client", "pydantic-settings"} <= names
    assert {"httpx"} <= names  # from the client's pyproject
    assert not {"pytest", "ruff"} & names, "test extras must stay out of the image"


def _third_party_imports(paths: list[Path]) -> dict[str, str]:
    """Top-level module name -> first file importing it, for absolute imports that are neither the standard
    library nor the project's own packages."""
    import ast

    own = {"glfeat", "service", "glfeat_client"}
    found = {}
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                if top not in sys.stdlib_module_names and top not in own:
                    found.setdefault(top, str(path.relative_to(REPO)))
    return found


def _closure(names: set[str], normalise) -> set[str]:
    """The distributions ``names`` install: themselves and their dependencies (no extras), read from the metadata of
    this environment."""
    import importlib.metadata

    todo, seen = list(names), set()
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        try:
            requires = importlib.metadata.requires(name) or []
        except importlib.metadata.PackageNotFoundError:
            continue
        todo += [normalise(r) for r in requires if "extra ==" not in r.replace('"', "").replace("'", "")]
    return seen


def test_image_requirements_cover_the_runtime_imports():
    """Everything the served code imports is installed in the image: the image gets only the requirements of the two
    pyproject files (plus torch) and their dependencies, not what happens to be in a developer's virtualenv."""
    import importlib.metadata

    sys.path.insert(0, str(DOCKER))
    try:
        import deps
    finally:
        sys.path.remove(str(DOCKER))
    reqs = deps.requirements([str(REPO / "pyproject.toml"), str(REPO / "clients" / "pyproject.toml")])
    installed = _closure({deps.requirement_name(r) for r in reqs} | {"torch"}, deps.requirement_name)
    served = [
        *sorted((REPO / "service").rglob("*.py")),
        *sorted((REPO / "glfeat").glob("*.py")),  # the package's top level: what the service imports
        *sorted((REPO / "clients" / "glfeat_client").rglob("*.py")),
    ]
    # the client's optional extras (e.g. `sfm` = pycolmap for `glfeat-client sfm`) are client-side tools, imported
    # only inside the functions that need them; the image does not install them
    client_meta = tomllib.loads((REPO / "clients" / "pyproject.toml").read_text())["project"]
    optional = {deps.requirement_name(r) for extra in client_meta.get("optional-dependencies", {}).values()
                for r in extra}  # fmt: skip
    distributions = importlib.metadata.packages_distributions()
    missing = {}
    for module, where in _third_party_imports(served).items():
        names = {deps.requirement_name(d) for d in distributions.get(module, [module])}
        if not names & installed and not (names & optional and where.startswith("clients/")):
            missing[module] = f"{where} (distribution {sorted(names)})"
    assert not missing, f"imported by the served code but not a requirement in pyproject.toml: {missing}"


# -------------------------------------------------------------------------------------------------- .dockerignore
def dockerignore_rules() -> list[tuple[bool, re.Pattern]]:
    rules = []
    for line in (REPO / ".dockerignore").read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        negate = line.startswith("!")
        pattern = line[1:] if negate else line
        pattern = pattern.strip("/")
        regex = ""
        i = 0
        while i < len(pattern):
            if pattern.startswith("**/", i):
                regex += "(?:.*/)?"
                i += 3
            elif pattern.startswith("**", i):
                regex += ".*"
                i += 2
            elif pattern[i] == "*":
                regex += "[^/]*"
                i += 1
            elif pattern[i] == "?":
                regex += "[^/]"
                i += 1
            elif pattern[i] == "[":
                end = pattern.index("]", i)
                regex += pattern[i : end + 1]
                i = end + 1
            else:
                regex += re.escape(pattern[i])
                i += 1
        rules.append((negate, re.compile(regex + r"\Z")))
    return rules


def in_build_context(path: str, rules) -> bool:
    """Docker's rule: the last pattern that matches the path or one of its parent folders decides."""
    parts = path.split("/")
    candidates = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    included = True
    for negate, regex in rules:
        if any(regex.match(c) for c in candidates):
            included = negate
    return included


def test_dockerignore_keeps_what_the_dockerfile_copies_and_the_weights():
    rules = dockerignore_rules()
    for keyword, args in parse_dockerfile(DOCKERFILE):
        if keyword != "COPY" or "--from=" in args:
            continue
        for source in copy_sources(args):
            assert (REPO / source).exists(), f"COPY {source}: no such file in the repository"
            probe = source.rstrip("/")
            if (REPO / probe).is_dir():
                files = [p for p in (REPO / probe).rglob("*.py") if "__pycache__" not in p.parts][:1]
                assert files, f"no Python files under {probe}"
                probe = files[0].relative_to(REPO).as_posix()
            assert in_build_context(probe, rules), f"{probe} (COPY {source}) is excluded by .dockerignore"
    assert in_build_context("glfeat/weights/glfeat.pth", rules), "the shipped weights must reach the image"
    assert in_build_context("glfeat/weights/LICENSE", rules)
    excluded_paths = [
        ".venv/bin/python",
        ".git/HEAD",
        "tests/test_network.py",
        "glfeat/__pycache__/model.cpython-311.pyc",
        "runs/x/ckpt.pth",
        "data.h5",
        "docs/deployment.md",
    ]
    for excluded in excluded_paths:
        assert not in_build_context(excluded, rules), f"{excluded} must stay out of the build context"


def test_build_context_installs_the_service_and_the_weights(tmp_path):
    """What the image's `pip install --no-deps /src/clients /src` does, on a copy of exactly the build context that
    .dockerignore lets through: the wheels hold the service (routers included), the wire format and the weights."""
    rules = dockerignore_rules()
    context = tmp_path / "context"
    for root, dirs, files in os.walk(REPO):
        dirs[:] = [d for d in dirs if d not in (".git", ".venv", "runs", ".hypothesis", ".pytest_cache", ".ruff_cache")]
        for name in files:
            rel = (Path(root) / name).relative_to(REPO).as_posix()
            if in_build_context(rel, rules):
                (context / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(REPO / rel, context / rel)
    weights = context / "glfeat" / "weights" / "glfeat.pth"
    if not weights.is_file():  # the trained weights are not shipped yet: a stand-in proves the path is packaged
        weights.parent.mkdir(parents=True, exist_ok=True)
        weights.write_bytes(b"stand-in")
    out = tmp_path / "wheels"
    for project in (context / "clients", context):
        result = subprocess.run(
            [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(project)],
            capture_output=True, text=True, timeout=300, check=False,
        )  # fmt: skip
        assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    (server,) = out.glob("glfeat-*.whl")
    (client,) = out.glob("glfeat_client-*.whl")
    with zipfile.ZipFile(server) as zf:
        names = set(zf.namelist())
    assert "glfeat/weights/glfeat.pth" in names
    assert {"service/__main__.py", "service/app.py", "service/cli.py", "service/metrics.py"} <= names
    routers = {p.relative_to(REPO).as_posix() for p in (REPO / "service" / "routers").glob("*.py")}
    assert routers and routers <= names
    assert not any(n.startswith(("tests/", "docker/", "bench/")) for n in names)
    with zipfile.ZipFile(client) as zf:
        assert "glfeat_client/wire.py" in zf.namelist()


def test_weights_reach_the_image():
    """The weights are package data of glfeat (so `pip install /src` puts them in site-packages), and the build
    fails without them unless REQUIRE_WEIGHTS=0: `glfeat info` loads the shipped weights."""
    import tomllib

    with open(REPO / "pyproject.toml", "rb") as f:
        package_data = tomllib.load(f)["tool"]["setuptools"]["package-data"]["glfeat"]
    assert "weights/*.pth" in package_data
    builder = stages(parse_dockerfile(DOCKERFILE))[0][1]
    args = {a.split("=")[0]: a.split("=", 1)[1] for k, a in builder if k == "ARG" and "=" in a}
    assert args.get("REQUIRE_WEIGHTS") == "1"
    install = next(a for k, a in builder if k == "RUN" and "pip install --no-deps" in a)
    assert '"${REQUIRE_WEIGHTS}" = "1"' in install and "glfeat info" in install
    from glfeat.model import SHIPPED_WEIGHTS

    assert SHIPPED_WEIGHTS["default"] == "glfeat.pth"


# ------------------------------------------------------------------------------------------------------- compose
def load_compose() -> dict:
    return yaml.safe_load(COMPOSE_FILE.read_text())


def compose_config(compose_bin, home: Path, *profiles: str, extra: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    """`docker-compose config` with no engine (a socket that does not exist) and an empty home folder."""
    cmd = [compose_bin, "-f", str(COMPOSE_FILE)]
    for p in profiles:
        cmd += ["--profile", p]
    env = {"PATH": "/usr/bin:/bin", "HOME": str(home), "DOCKER_HOST": "unix:///nonexistent/docker.sock"}
    return subprocess.run([*cmd, "config", *extra], capture_output=True, text=True, timeout=120, env=env, check=False)


def test_compose_config_validates(compose_bin, tmp_path):
    """Docker Compose v2 validates the file against the compose schema and resolves it (no engine needed)."""
    result = compose_config(compose_bin, tmp_path, *PROFILES, extra=("--format", "json"))
    assert result.returncode == 0, result.stderr
    resolved = json.loads(result.stdout)
    services = resolved["services"]
    assert set(services) == {"glfeat", "glfeat-gpu1", "glfeat-cpu", "lb", "prometheus", "grafana"}
    expected = {
        (): {"prometheus", "grafana"},
        ("gpu",): {"glfeat", "prometheus", "grafana"},
        ("multi-gpu",): {"glfeat", "glfeat-gpu1", "lb", "prometheus", "grafana"},
        ("cpu",): {"glfeat-cpu", "prometheus", "grafana"},
    }
    for profiles, names in expected.items():
        listed = compose_config(compose_bin, tmp_path, *profiles, extra=("--services",))
        assert listed.returncode == 0, listed.stderr
        assert set(listed.stdout.split()) == names, profiles
    for name in ("glfeat", "glfeat-gpu1", "glfeat-cpu"):
        build = services[name]["build"]
        assert Path(build["context"]).resolve() == REPO and build["dockerfile"] == "docker/Dockerfile"
    for svc in services.values():
        for volume in svc.get("volumes", []):
            if volume["type"] == "bind":
                assert Path(volume["source"]).exists(), volume["source"]

    # the checker rejects what the schema forbids (a misspelt key in a copy of the file)
    broken = tmp_path / "docker-compose.yml"
    text = COMPOSE_FILE.read_text()
    assert "\n  stop_grace_period: 45s\n" in text
    broken.write_text(text.replace("\n  stop_grace_period: 45s\n", "\n  stop_grace_periods: 45s\n"))
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path), "DOCKER_HOST": "unix:///nonexistent/docker.sock"}
    result = subprocess.run(
        [compose_bin, "-f", str(broken), "--profile", "cpu", "config", "-q"],
        capture_output=True, text=True, timeout=120, env=env, check=False,
    )  # fmt: skip
    assert result.returncode != 0 and "stop_grace_periods" in result.stderr, result.stderr


def _gpu_devices(service: dict) -> list[dict]:
    return [
        d
        for d in service.get("deploy", {}).get("resources", {}).get("reservations", {}).get("devices", [])
        if d.get("driver") == "nvidia" and "gpu" in d.get("capabilities", [])
    ]


def test_compose_replicas_devices_and_monitoring():
    compose = load_compose()
    services = compose["services"]
    gpu = {n: s for n, s in services.items() if _gpu_devices(s)}
    assert set(gpu) == {"glfeat", "glfeat-gpu1"}
    device_ids = [tuple(_gpu_devices(s)[0]["device_ids"]) for s in gpu.values()]
    assert len(set(device_ids)) == len(device_ids), "each GPU replica must reserve its own GPU"
    assert all(len(ids) == 1 for ids in device_ids), "one GPU per replica (one server process per GPU)"
    for name, svc in gpu.items():
        assert svc["environment"]["GLFEAT_DEVICE"] == "cuda", name
    cpu = services["glfeat-cpu"]
    assert cpu["profiles"] == ["cpu"] and not _gpu_devices(cpu)
    assert cpu["environment"]["GLFEAT_DEVICE"] == "cpu"
    assert cpu["build"]["args"]["GLFEAT_DEVICE"] == "cpu" and "cuda" not in cpu["build"]["args"]["BASE_IMAGE"]
    replicas = {"glfeat", "glfeat-gpu1", "glfeat-cpu"}
    for name in replicas:
        svc = services[name]
        assert svc["init"] is True and svc["read_only"] is True and svc["cap_drop"] == ["ALL"], name
        assert "GLFEAT_WEIGHTS" in svc["environment"] and "GLFEAT_HOST" not in svc["environment"]
        grace = int(svc["stop_grace_period"].rstrip("s"))
        timeout = int(re.search(r":-(\d+)", svc["environment"]["GLFEAT_REQUEST_TIMEOUT_S"]).group(1))
        assert grace > timeout + 5, "docker must wait for uvicorn's graceful drain"

    # Prometheus scrapes every replica service by its DNS name, and mounts the folder with the rules.
    prom = yaml.safe_load((DOCKER / "prometheus" / "prometheus.yml").read_text())
    job = next(j for j in prom["scrape_configs"] if j["job_name"] == "glfeat")
    names = {n for sd in job["dns_sd_configs"] for n in sd["names"]}
    assert names == replicas
    assert all(sd["port"] == 8000 for sd in job["dns_sd_configs"])
    assert "./docker/prometheus:/etc/prometheus:ro" in services["prometheus"]["volumes"]
    assert "--config.file=/etc/prometheus/prometheus.yml" in services["prometheus"]["command"]

    # nginx balances exactly the multi-gpu replicas and is started after they are healthy.
    upstream = set(re.findall(r"^\s*server\s+([\w.-]+):8000\b", NGINX_CONF.read_text(), re.M))
    multi = {n for n, s in services.items() if "multi-gpu" in s.get("profiles", []) and n != "lb"}
    assert upstream == multi == {"glfeat", "glfeat-gpu1"}
    assert set(services["lb"]["depends_on"]) == multi
    assert all(d["condition"] == "service_healthy" for d in services["lb"]["depends_on"].values())
    assert "./docker/nginx/nginx.conf:/etc/nginx/nginx.conf:ro" in services["lb"]["volumes"]


def test_nginx_config(nginx_bin, tmp_path):
    """`nginx -t` on the balancer's config, with the compose host names replaced by loopback addresses."""
    text = NGINX_CONF.read_text()
    text = text.replace("server glfeat:8000", "server 127.0.0.1:18000").replace(
        "server glfeat-gpu1:8000", "server 127.0.0.1:18001"
    )
    conf = tmp_path / "nginx.conf"
    conf.write_text(text)
    result = subprocess.run(
        [nginx_bin, "-t", "-p", str(tmp_path), "-c", str(conf), "-g", f"pid {tmp_path}/nginx.pid;"],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "test is successful" in result.stderr
    max_bytes = re.search(r"client_max_body_size (\d+)m;", text).group(1)
    from glfeat_service.settings import MiB, Settings

    assert int(max_bytes) * MiB == Settings.model_fields["max_bytes"].default, "nginx and the service: same limit"


# ------------------------------------------------------------------------------------------------------- Grafana
def test_grafana_provisioning_matches_the_dashboard():
    compose = load_compose()
    grafana = compose["services"]["grafana"]
    mounts = dict(v.rsplit(":", 1)[0].split(":", 1) for v in grafana["volumes"] if v.startswith("./"))
    assert mounts["./docker/grafana/provisioning"] == "/etc/grafana/provisioning"
    datasources = yaml.safe_load((DOCKER / "grafana/provisioning/datasources/prometheus.yml").read_text())
    (source,) = datasources["datasources"]
    assert source["type"] == "prometheus" and source["url"] == "http://prometheus:9090"
    providers = yaml.safe_load((DOCKER / "grafana/provisioning/dashboards/glfeat.yml").read_text())
    (provider,) = providers["providers"]
    assert mounts["./docker/grafana/dashboards"] == provider["options"]["path"]
    assert grafana["environment"]["GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH"].startswith(provider["options"]["path"])

    dashboard = json.loads((DOCKER / "grafana/dashboards/glfeat.json").read_text())
    panels = dashboard["panels"]
    ids = [p["id"] for p in panels]
    assert len(ids) == len(set(ids))
    titles = {p["title"] for p in panels}
    needed = {
        "Request rate by status",
        "Latency p50 / p95 / p99",
        "Images/s per replica",
        "Batch size distribution",
        "Queue depth and images in flight",
        "Inference time per batch p50 / p95 / p99",
        "Errors by endpoint and status",
        "Device memory",
    }
    assert needed <= titles, needed - titles
    for p in panels:
        grid = p["gridPos"]
        assert grid["x"] >= 0 and grid["x"] + grid["w"] <= 24, p["title"]
        if p["type"] == "row":
            continue
        assert p["datasource"]["uid"] == source["uid"], p["title"]
        assert p["targets"] and all(t["expr"] and t["datasource"]["uid"] == source["uid"] for t in p["targets"])
        assert len({t["refId"] for t in p["targets"]}) == len(p["targets"])
    (variable,) = dashboard["templating"]["list"]
    assert variable["datasource"]["uid"] == source["uid"]


# --------------------------------------------------------------------------------------------------- Kubernetes
def load_manifests() -> dict[str, dict]:
    kustomization = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    docs = {}
    for resource in kustomization["resources"]:
        for doc in yaml.safe_load_all((K8S / resource).read_text()):
            assert doc["apiVersion"] and doc["metadata"]["name"], resource
            docs[doc["kind"]] = doc
    return kustomization, docs


def test_kubernetes_manifests():
    kustomization, docs = load_manifests()
    assert set(docs) == {"Namespace", "Deployment", "Service", "PodDisruptionBudget", "Ingress"}
    assert kustomization["namespace"] == docs["Namespace"]["metadata"]["name"]
    deployment = docs["Deployment"]
    assert deployment["apiVersion"] == "apps/v1"
    labels = deployment["spec"]["template"]["metadata"]["labels"]
    selector = deployment["spec"]["selector"]["matchLabels"]
    assert selector.items() <= labels.items()
    assert docs["Service"]["spec"]["selector"].items() <= labels.items()
    assert docs["PodDisruptionBudget"]["spec"]["selector"]["matchLabels"].items() <= labels.items()
    assert deployment["spec"]["replicas"] >= 2

    pod = deployment["spec"]["template"]["spec"]
    (container,) = pod["containers"]
    assert container["image"] in {i["name"] for i in kustomization["images"]}
    ports = {p["name"]: p["containerPort"] for p in container["ports"]}
    assert ports == {"http": 8000}
    assert container["resources"]["limits"]["nvidia.com/gpu"] == 1, "one GPU per pod (one server process per GPU)"
    assert container["startupProbe"]["httpGet"]["path"] == "/readyz"
    assert container["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert container["livenessProbe"]["httpGet"]["path"] == "/healthz"
    env = {e["name"]: e["value"] for e in container["env"]}
    assert env["GLFEAT_DEVICE"] == "cuda"
    assert pod["terminationGracePeriodSeconds"] > float(env["GLFEAT_REQUEST_TIMEOUT_S"]) + 5
    assert pod["securityContext"]["runAsNonRoot"] is True and pod["securityContext"]["runAsUser"] == CONTAINER_UID
    assert container["securityContext"]["readOnlyRootFilesystem"] is True
    assert {m["mountPath"] for m in container["volumeMounts"]} == {"/tmp"}
    annotations = deployment["spec"]["template"]["metadata"]["annotations"]
    assert annotations["prometheus.io/port"] == str(ports["http"]) and annotations["prometheus.io/path"] == "/metrics"

    service_ports = {p["name"]: p for p in docs["Service"]["spec"]["ports"]}
    assert service_ports["http"]["targetPort"] == "http"
    backend = docs["Ingress"]["spec"]["rules"][0]["http"]["paths"][0]["backend"]["service"]
    assert backend["name"] == docs["Service"]["metadata"]["name"] and backend["port"]["name"] in service_ports
    body = docs["Ingress"]["metadata"]["annotations"]["nginx.ingress.kubernetes.io/proxy-body-size"]
    assert body == re.search(r"client_max_body_size (\w+);", NGINX_CONF.read_text()).group(1)


def test_kubernetes_prometheus_config():
    """The cluster's scrape job keeps the glfeat pods' http port, names each replica by its pod, and loads the same
    rules file (promtool cannot check it: Debian's Prometheus is built without Kubernetes discovery)."""
    config = yaml.safe_load((K8S / "prometheus.yml").read_text())
    assert config["rule_files"] == ["rules.yml"]
    (job,) = config["scrape_configs"]
    assert job["job_name"] == "glfeat", "the alert rules and the dashboard select job=glfeat"
    (sd,) = job["kubernetes_sd_configs"]
    _, docs = load_manifests()
    assert sd["role"] == "pod" and sd["namespaces"]["names"] == [docs["Namespace"]["metadata"]["name"]]
    keeps = {tuple(r["source_labels"]): r["regex"] for r in job["relabel_configs"] if r.get("action") == "keep"}
    labels = docs["Deployment"]["spec"]["template"]["metadata"]["labels"]
    name_regex = keeps[("__meta_kubernetes_pod_label_app_kubernetes_io_name",)]
    assert re.fullmatch(name_regex, labels["app.kubernetes.io/name"])
    assert keeps[("__meta_kubernetes_pod_container_port_name",)] == "http"
    targets = {r.get("target_label") for r in job["relabel_configs"]}
    assert {"replica", "__metrics_path__"} <= targets
