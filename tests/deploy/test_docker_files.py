"""The deployment files without a Docker engine: real checkers where a registry has one (hadolint for the Dockerfile,
Docker Compose v2's ``config`` for the compose file, ``nginx -t`` for the balancer), and structural checks in Python
of what the checkers do not know about (non-root user, health check on /readyz, dependency layer first, the four
distributions of the tree installed, each declaring what it imports, weights in the image, the replicas that
Prometheus scrapes and nginx balances, the Kubernetes manifests), and the API keys of every deployment: the image
refuses to serve without them, the compose replicas and the pods read them from a secret, Prometheus scrapes with a
bearer token file, nothing turns the keys off, and no token is committed.
"""

from __future__ import annotations

import ast
import configparser
import importlib.util
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tomllib
import zipfile
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
DOCKER = REPO / "docker"
yaml = pytest.importorskip("yaml", reason="PyYAML is needed to read the compose, Prometheus and Kubernetes files")
auth = pytest.importorskip("glfeat_service.auth", reason="the service's API keys (glfeat_service.auth)")
keyfile = pytest.importorskip("glfeat_service.keys", reason="the service's API keys file (glfeat_service.keys)")

DOCKERFILE = DOCKER / "Dockerfile"
COMPOSE_FILE = REPO / "docker-compose.yml"
NGINX_CONF = DOCKER / "nginx" / "nginx.conf"
K8S = DOCKER / "k8s"
PROFILES = ("gpu", "multi-gpu", "cpu")
CONTAINER_UID = 10001
REPLICAS = ("glfeat", "glfeat-gpu1", "glfeat-cpu")
#: The compose secrets: the keys file for the replicas, the token of the key "prometheus" for Prometheus.
KEYS_SECRET, TOKEN_SECRET = "glfeat_api_keys", "glfeat_prometheus_token"
#: Where the compose secrets' files are by default, relative to the compose file (none of them is committed).
SECRET_FILES = {KEYS_SECRET: "secrets/api-keys", TOKEN_SECRET: "secrets/prometheus-token"}
#: The settings that open the service up; no shipped deployment file may set them.
OPENING_SETTINGS = ("ALLOW_UNAUTHENTICATED", "METRICS_PUBLIC")
#: `glfeat ...` with this interpreter (the tree's installed distributions), wherever the console script is.
GLFEAT_CLI = [sys.executable, "-c", "import sys; from glfeat.cli import main; sys.exit(main())"]


@dataclass(frozen=True)
class Distribution:
    """One of the tree's four distributions: its name, project folder (with pyproject.toml and README.md) and the
    import package inside it."""

    name: str
    project: str
    package: str

    @property
    def package_dir(self) -> str:
        return self.package if self.project == "." else f"{self.project}/{self.package}"

    @property
    def pyproject(self) -> str:
        return "pyproject.toml" if self.project == "." else f"{self.project}/pyproject.toml"

    @property
    def readme(self) -> str:
        return "README.md" if self.project == "." else f"{self.project}/README.md"

    def metadata(self) -> dict:
        return tomllib.loads((REPO / self.pyproject).read_text())["project"]


DISTRIBUTIONS = (
    Distribution("glfeat-contract", "contract", "glfeat_contract"),
    Distribution("glfeat", ".", "glfeat"),
    Distribution("glfeat-service", "service", "glfeat_service"),
    Distribution("glfeat-client", "clients", "glfeat_client"),
)
OWN_PACKAGES = {d.package for d in DISTRIBUTIONS}
SOURCE_DIRS = tuple(d.package_dir for d in DISTRIBUTIONS)
PYPROJECTS = tuple(d.pyproject for d in DISTRIBUTIONS)
#: Import names whose distribution is named otherwise; any other import name maps to itself, normalised.
IMPORT_TO_DISTRIBUTION = {
    "cv2": "opencv-python-headless",
    "PIL": "pillow",
    "yaml": "pyyaml",
    "sklearn": "scikit-learn",
    "skimage": "scikit-image",
    "multipart": "python-multipart",
    "python_multipart": "python-multipart",
    **{d.package: d.name for d in DISTRIBUTIONS},
}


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
    # `python -m glfeat_service` runs the service package's __main__.py, the one in this tree
    spec = importlib.util.find_spec("glfeat_service.__main__")
    assert spec and Path(spec.origin) == REPO / "service" / "glfeat_service" / "__main__.py", spec

    env = " ".join(a for k, a in runtime if k == "ENV")
    assert "GLFEAT_HOST=0.0.0.0" in env and "GLFEAT_PORT=8000" in env
    assert [a for k, a in runtime if k == "EXPOSE"] == ["8000"]


def dockerfile_env() -> dict[str, str]:
    """The GLFEAT_* variables that the runtime stage's ENV instructions set."""
    env = {}
    for keyword, args in stages(parse_dockerfile(DOCKERFILE))[-1][1]:
        if keyword == "ENV":
            env.update(word.split("=", 1) for word in shlex.split(args) if "=" in word)
    return {k: v for k, v in env.items() if k.startswith("GLFEAT_")}


def test_image_refuses_to_serve_without_api_keys(free_port):
    """The image binds 0.0.0.0 and sets nothing that opens access, so without a keys file the service exits at once,
    before loading the model, saying how to make one. Run for real with the image's GLFEAT_* variables."""
    for keyword, args in parse_dockerfile(DOCKERFILE):
        for setting in OPENING_SETTINGS:
            assert setting not in args.upper().replace("-", "_"), f"{keyword} {args}"
    env = dockerfile_env()
    assert env["GLFEAT_HOST"] == "0.0.0.0" and "GLFEAT_API_KEYS_FILE" not in env, env
    env.update(GLFEAT_PORT=str(free_port()), GLFEAT_DEVICE="cpu")
    base = {k: v for k, v in os.environ.items() if not k.startswith("GLFEAT_")}
    result = subprocess.run([sys.executable, "-m", "glfeat_service"], env={**base, **env}, cwd=REPO,
                            capture_output=True, text=True, timeout=120, check=False)  # fmt: skip
    assert result.returncode == 2, result.stdout[-2000:] + result.stderr[-2000:]
    assert "GLFEAT_API_KEYS_FILE" in result.stderr and "glfeat keys add" in result.stderr, result.stderr[-2000:]
    for path in ("/readyz", "/healthz"):  # what the HEALTHCHECK and the Kubernetes probes ask: no key needed
        assert not auth.needs_key(path, auth.Settings(api_keys_file="/run/secrets/glfeat_api_keys")), path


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


def builder_steps() -> list[tuple[str, str]]:
    return stages(parse_dockerfile(DOCKERFILE))[0][1]


def install_step() -> str:
    """The builder's RUN that installs the source distributions."""
    return next(a for k, a in builder_steps() if k == "RUN" and "pip install --no-deps" in a)


def load_deps():
    sys.path.insert(0, str(DOCKER))
    try:
        import deps
    finally:
        sys.path.remove(str(DOCKER))
    return deps


def test_dependency_layer_comes_before_the_source():
    steps = [(k, a) for k, a in builder_steps() if k in ("COPY", "RUN")]

    def first(pred):
        return next(i for i, (k, a) in enumerate(steps) if pred(k, a))

    torch_step = first(lambda k, a: k == "RUN" and "torch==" in a)
    deps_step = first(lambda k, a: k == "RUN" and "pip install -r" in a)
    source_step = first(lambda k, a: k == "COPY" and any(s.rstrip("/") in SOURCE_DIRS for s in copy_sources(a)))
    install = first(lambda k, a: k == "RUN" and "pip install --no-deps" in a)
    assert torch_step < deps_step < source_step < install
    # only the dependency script and the four pyproject files reach the dependency layer: no code, no README
    before_deps = [s for k, a in steps[:deps_step] if k == "COPY" for s in copy_sources(a)]
    assert sorted(before_deps) == sorted(["docker/deps.py", *PYPROJECTS]), before_deps


def test_image_copies_and_installs_the_four_distributions():
    """Each distribution lands in /src with the tree's layout (pyproject.toml, README.md for its metadata, its
    package) and the one `pip install --no-deps` installs all four; the smoke check imports every package."""
    copied = set()
    for keyword, args in builder_steps():
        if keyword != "COPY" or "--from=" in args:
            continue
        words = [w for w in shlex.split(args) if not w.startswith("--")]
        sources, dest = words[:-1], words[-1]
        for source in sources:
            path = source.rstrip("/")
            into_folder = dest.endswith("/") and not (REPO / path).is_dir()
            image_path = dest + Path(path).name if into_folder else dest
            assert image_path.rstrip("/") == f"/src/{path}", f"COPY {source} {dest}: not the tree's layout under /src"
            copied.add(path)
    words = shlex.split(install_step().split("&&")[0])
    installed = words[words.index("--no-deps") + 1 :]
    assert installed == ["/src" if d.project == "." else f"/src/{d.project}" for d in DISTRIBUTIONS], installed
    for dist in DISTRIBUTIONS:
        assert dist.metadata()["name"] == dist.name
        assert {dist.pyproject, dist.readme, dist.package_dir} <= copied, dist.name
        assert dist.metadata()["readme"] == "README.md"
    smoke = next(s.strip() for s in install_step().split("&&") if s.strip().startswith("python -c"))
    imported = {n.split(".")[0] for node in ast.walk(ast.parse(shlex.split(smoke)[2])) if isinstance(node, ast.Import)
                for n in (a.name for a in node.names)}  # fmt: skip
    assert imported == OWN_PACKAGES, imported


def test_build_checks_pass_on_this_tree():
    """The checks the image build runs after `pip install` and `pip check` (imports, the `glfeat serve` entry point,
    `glfeat info` loading the shipped weights) pass here, with the tree's installed distributions."""
    checks = [s.strip() for s in install_step().split("&&")][2:]
    assert checks and any(c.startswith("glfeat info") for c in checks), checks
    glfeat_cli = "import sys; from glfeat.cli import main; sys.exit(main())"
    for check in checks:
        argv = shlex.split(check.removesuffix("> /dev/null"))
        if argv[0] == "python":
            argv = [sys.executable, *argv[1:]]
        else:
            assert argv[0] == "glfeat", check
            argv = [sys.executable, "-c", glfeat_cli, *argv[1:]]
        result = subprocess.run(argv, capture_output=True, text=True, timeout=300, cwd=DOCKER, check=False)
        assert result.returncode == 0, f"{check}: {result.stdout[-2000:]}{result.stderr[-2000:]}"
        if check.startswith("glfeat serve"):
            assert result.stdout.startswith("usage: glfeat serve"), result.stdout[:200]
        if check.startswith("glfeat info"):
            assert json.loads(result.stdout)["parameters"] > 0


def test_deps_script_lists_the_runtime_requirements():
    deps = load_deps()
    reqs = deps.requirements([str(REPO / p) for p in PYPROJECTS])
    names = {deps.requirement_name(r) for r in reqs}
    in_tree = {d.name for d in DISTRIBUTIONS}
    assert in_tree == deps.IN_TREE
    assert not names & ({"torch"} | in_tree), "torch and the in-tree distributions are installed on their own"
    for dist in DISTRIBUTIONS:  # every other requirement of each distribution, as written
        wanted = [r for r in dist.metadata()["dependencies"] if deps.requirement_name(r) not in {"torch"} | in_tree]
        assert set(wanted) <= set(reqs), (dist.name, sorted(set(wanted) - set(reqs)))
    assert {"fastapi", "uvicorn", "numpy", "msgpack", "prometheus-client", "pydantic-settings"} <= names
    assert {"httpx", "h5py", "pillow", "opencv-python-headless"} <= names
    assert not {"pytest", "ruff", "pycolmap"} & names, "test and optional extras stay out of the image"
    # the in-tree names are dropped even when their own pyproject is not among the files
    alone = {deps.requirement_name(r) for r in deps.requirements([str(REPO / "service" / "pyproject.toml")])}
    assert not alone & in_tree and "fastapi" in alone

    # the script as the Dockerfile runs it: on the four pyproject files, one requirement a line
    command = next(a for k, a in builder_steps() if k == "RUN" and "docker/deps.py" in a)
    words = shlex.split(command.split("&&")[0].split(">")[0])
    paths = [w.removeprefix("/src/") for w in words[words.index("/src/docker/deps.py") + 1 :]]
    assert sorted(paths) == sorted(PYPROJECTS), paths
    result = subprocess.run(
        [sys.executable, str(DOCKER / "deps.py"), *paths], capture_output=True, text=True, timeout=60, cwd=REPO,
        check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines() == deps.requirements([str(REPO / p) for p in paths])


def _imports(path: Path) -> list[tuple[str, bool]]:
    """(top-level module, imported inside a function) for the absolute imports of a file."""
    found = []

    def visit(node: ast.AST, in_function: bool) -> None:
        if isinstance(node, ast.Import):
            found.extend((alias.name.split(".")[0], in_function) for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.module.split(".")[0], in_function))
        inner = in_function or isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda)
        for child in ast.iter_child_nodes(node):
            visit(child, inner)

    visit(ast.parse(path.read_text(), str(path)), False)
    return found


def distribution_of(module: str) -> str:
    return re.sub(r"[-_.]+", "-", IMPORT_TO_DISTRIBUTION.get(module, module)).lower()


@pytest.mark.parametrize("dist", DISTRIBUTIONS, ids=lambda d: d.name)
def test_each_distribution_declares_its_imports(dist):
    """Every import of a package that is neither the standard library nor the package itself is a requirement of
    its own distribution's pyproject (another in-tree distribution included), so that installing that distribution
    alone installs what it imports. A requirement of an optional extra is allowed only where imported inside a
    function: the package must import without the extra."""
    deps = load_deps()
    meta = dist.metadata()
    declared = {deps.requirement_name(r) for r in meta.get("dependencies", [])}
    optional = {deps.requirement_name(r) for extra in meta.get("optional-dependencies", {}).values() for r in extra}
    files = sorted(p for p in (REPO / dist.package_dir).rglob("*.py") if "__pycache__" not in p.parts)
    assert files, dist.package_dir
    undeclared, seen = {}, set()
    for path in files:
        for module, lazy in _imports(path):
            if module in sys.stdlib_module_names or module == dist.package or module == "__future__":
                continue
            name = distribution_of(module)
            seen.add(name)
            if name in declared or (name in optional and lazy):
                continue
            where = "inside a function, from an extra" if name in optional else "not a requirement"
            undeclared.setdefault(module, f"{path.relative_to(REPO)} ({name}: {where})")
    assert not undeclared, f"{dist.name} ({dist.pyproject}) imports what it does not require: {undeclared}"
    assert seen, f"no third-party imports found in {dist.package_dir}"
    if dist.name in ("glfeat-contract", "glfeat-client"):  # the torch-free distributions
        assert not {"torch", "glfeat", "glfeat-service"} & declared, declared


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
                files = [p for p in (REPO / probe).rglob("*.py") if "__pycache__" not in p.parts]
                assert files, f"no Python files under {probe}"
                for file in files:
                    rel = file.relative_to(REPO).as_posix()
                    assert in_build_context(rel, rules), f"{rel} (COPY {source}) is excluded by .dockerignore"
            else:
                assert in_build_context(probe, rules), f"{probe} (COPY {source}) is excluded by .dockerignore"
    for dist in DISTRIBUTIONS:
        for path in (dist.pyproject, dist.readme):
            assert in_build_context(path, rules), f"{path} ({dist.name}) must be in the build context"
    assert in_build_context("glfeat/weights/glfeat.pth", rules), "the shipped weights must reach the image"
    assert in_build_context("glfeat/weights/LICENSE-ALIKE-N", rules)
    excluded_paths = [
        ".venv/bin/python",
        ".git/HEAD",
        "tests/test_network.py",
        "glfeat/__pycache__/model.cpython-311.pyc",
        "service/glfeat_service/__pycache__/app.cpython-311.pyc",
        "contract/glfeat_contract.egg-info/PKG-INFO",
        "service/glfeat_service.egg-info/PKG-INFO",
        "clients/glfeat_client.egg-info/PKG-INFO",
        "runs/x/ckpt.pth",
        "data.h5",
        "docs/deployment.md",
        "bench/sfm.py",
        "Makefile",
    ]
    for excluded in excluded_paths:
        assert not in_build_context(excluded, rules), f"{excluded} must stay out of the build context"


def _wheel_files(wheel: Path) -> tuple[set[str], str, str]:
    """(file names, dist-info folder, METADATA text) of a wheel."""
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
        (dist_info,) = {n.split("/")[0] for n in names if n.split("/")[0].endswith(".dist-info")}
        return names, dist_info, zf.read(f"{dist_info}/METADATA").decode()


def test_build_context_installs_the_four_distributions_and_the_weights(tmp_path):
    """What the image's `pip install --no-deps /src/contract /src /src/service /src/clients` installs, built as wheels
    from a copy of exactly the build context that .dockerignore lets through: each wheel holds its own package and
    nothing else, glfeat the shipped weights, glfeat-service its routers and the `glfeat serve` entry point."""
    rules = dockerignore_rules()
    context = tmp_path / "context"
    for root, dirs, files in os.walk(REPO):
        dirs[:] = [d for d in dirs if d not in (".git", ".venv", "runs", ".hypothesis", ".pytest_cache", ".ruff_cache")]
        for name in files:
            rel = (Path(root) / name).relative_to(REPO).as_posix()
            if in_build_context(rel, rules):
                (context / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(REPO / rel, context / rel)
    assert (context / "glfeat" / "weights" / "glfeat.pth").is_file()
    out = tmp_path / "wheels"
    projects = [str(context / d.project) for d in DISTRIBUTIONS]
    # the build backend of this environment (the files a wheel holds are the projects' own configuration)
    result = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out), *projects],
        capture_output=True, text=True, timeout=600, check=False,
    )  # fmt: skip
    assert "Warning" not in result.stderr, result.stderr[-3000:]  # e.g. a deprecated pyproject field
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    wheels = {}
    for dist in DISTRIBUTIONS:
        (wheel,) = out.glob(f"{dist.name.replace('-', '_')}-*.whl")
        wheels[dist.name] = _wheel_files(wheel)
        names, dist_info, _ = wheels[dist.name]
        foreign = {n for n in names if n.split("/")[0] not in (dist.package, dist_info)}
        assert not foreign, f"{dist.name}: files outside its package {dist.package}: {sorted(foreign)[:5]}"
        sources = {
            p.relative_to(REPO / dist.project).as_posix()
            for p in (REPO / dist.package_dir).rglob("*.py")
            if "__pycache__" not in p.parts
        }
        assert sources <= names, f"{dist.name}: missing {sorted(sources - names)}"

    names, _, _ = wheels["glfeat"]
    assert "glfeat/weights/glfeat.pth" in names
    (server,) = out.glob("glfeat-*.whl")
    with zipfile.ZipFile(server) as zf:
        assert zf.read("glfeat/weights/glfeat.pth") == (REPO / "glfeat" / "weights" / "glfeat.pth").read_bytes()

    names, dist_info, metadata = wheels["glfeat-service"]
    assert {"glfeat_service/__main__.py", "glfeat_service/app.py", "glfeat_service/cli.py"} <= names
    assert {"glfeat_service/routers/extract.py", "glfeat_service/routers/health.py"} <= names
    (service_wheel,) = out.glob("glfeat_service-*.whl")
    with zipfile.ZipFile(service_wheel) as zf:
        entry_points = configparser.ConfigParser()
        entry_points.read_string(zf.read(f"{dist_info}/entry_points.txt").decode())
    assert entry_points["glfeat.commands"]["serve"] == "glfeat_service.cli:main"
    assert entry_points["console_scripts"]["glfeat-serve"] == "glfeat_service.cli:main"
    requires = set(re.findall(r"^Requires-Dist: ([\w.-]+)", metadata, re.M))
    assert {"glfeat", "glfeat-contract", "torch", "fastapi"} <= requires

    for torch_free in ("glfeat-contract", "glfeat-client"):
        _, _, metadata = wheels[torch_free]
        requires = {r.lower() for r in re.findall(r"^Requires-Dist: ([\w.-]+)(?!.*extra ==)", metadata, re.M)}
        assert not {"torch", "glfeat", "glfeat-service"} & requires, (torch_free, requires)
    assert {"glfeat_contract/wire.py", "glfeat_contract/options.py"} <= wheels["glfeat-contract"][0]


def test_weights_reach_the_image():
    """The weights are in the tree and package data of glfeat (so `pip install /src` puts them in site-packages),
    and the build always runs `glfeat info`, which loads them."""
    with open(REPO / "pyproject.toml", "rb") as f:
        package_data = tomllib.load(f)["tool"]["setuptools"]["package-data"]["glfeat"]
    assert "weights/*.pth" in package_data
    from glfeat.model import SHIPPED_WEIGHTS

    assert (REPO / "glfeat" / "weights" / SHIPPED_WEIGHTS["default"]).is_file()
    steps = [s.strip() for s in install_step().split("&&")]
    assert any(s.startswith("glfeat info") for s in steps), "the build must load the shipped weights"
    assert not any(s.startswith("if ") for s in steps), "no build variant skips the weights check"


# ------------------------------------------------------------------------------------------------------- compose
def load_compose() -> dict:
    return yaml.safe_load(COMPOSE_FILE.read_text())


def compose_config(
    compose_bin, home: Path, *profiles: str, extra: tuple[str, ...] = (), env: dict[str, str] | None = None
) -> subprocess.CompletedProcess:
    """`docker-compose config` with no engine (a socket that does not exist), an empty home folder and ``env``."""
    cmd = [compose_bin, "-f", str(COMPOSE_FILE)]
    for p in profiles:
        cmd += ["--profile", p]
    env = {"PATH": "/usr/bin:/bin", "HOME": str(home), "DOCKER_HOST": "unix:///nonexistent/docker.sock", **(env or {})}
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
    # the secrets' files: by default in secrets/ beside the compose file (made by the user, never committed)
    assert {name: Path(s["file"]) for name, s in resolved["secrets"].items()} == {
        name: REPO / path for name, path in SECRET_FILES.items()
    }
    for name in REPLICAS:
        assert [s["source"] for s in services[name]["secrets"]] == [KEYS_SECRET], name
    assert [s["source"] for s in services["prometheus"]["secrets"]] == [TOKEN_SECRET]
    assert not {"lb", "grafana"} & {n for n, s in services.items() if s.get("secrets")}, "only who needs them"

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
        ready_503 = float(re.search(r":-([\d.]+)", svc["environment"]["GLFEAT_SHUTDOWN_GRACE_S"]).group(1))
        assert grace > ready_503 + timeout + 5, "docker must wait for the 503 period and uvicorn's graceful drain"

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


def _secret_target(ref: dict | str) -> tuple[str, str]:
    """(secret name, path in the container) of a service's secret reference (short or long syntax)."""
    if isinstance(ref, str):
        return ref, f"/run/secrets/{ref}"
    target = ref.get("target", ref["source"])
    return ref["source"], target if target.startswith("/") else f"/run/secrets/{target}"


def _default(value: str) -> str:
    """The default of a compose ``${VAR:-default}`` value."""
    match = re.fullmatch(r"\$\{\w+:-([^}]*)\}", value)
    assert match, f"{value!r} is not ${{VAR:-default}}"
    return match.group(1)


def test_compose_api_keys_logs_and_scrape_token():
    """The replicas read the keys file from the secret glfeat_api_keys (GLFEAT_API_KEYS_FILE = where it is mounted)
    and log JSON; Prometheus sends the token of the secret glfeat_prometheus_token as its bearer credentials; the
    health checks ask /readyz, which needs no key; nothing opens access."""
    compose = load_compose()
    services = compose["services"]
    secrets = compose["secrets"]
    assert set(secrets) == {KEYS_SECRET, TOKEN_SECRET}
    for name, path in SECRET_FILES.items():
        assert _default(secrets[name]["file"]) == f"./{path}", name
    assert re.search(r"\bGLFEAT_API_KEYS_FILE_HOST\b", secrets[KEYS_SECRET]["file"])
    assert re.search(r"\bGLFEAT_PROMETHEUS_TOKEN_FILE_HOST\b", secrets[TOKEN_SECRET]["file"])

    for name in REPLICAS:
        svc = services[name]
        mounted = dict(_secret_target(ref) for ref in svc["secrets"])
        assert set(mounted) == {KEYS_SECRET}, f"{name}: the keys file, not Prometheus's token"
        env = svc["environment"]
        assert env["GLFEAT_API_KEYS_FILE"] == mounted[KEYS_SECRET], name
        assert _default(env["GLFEAT_LOG_FORMAT"]) == "json", name
        assert _default(env["GLFEAT_RATE_LIMIT"]) == "" and _default(env["GLFEAT_CORS_ORIGINS"]) == ""
        # the image's HEALTHCHECK (GET /readyz on the loopback) is the replicas' health check
        health = svc.get("healthcheck")
        assert health is None or health["test"][-1] == "glfeat-healthcheck", name
        assert mounted[KEYS_SECRET].startswith("/run/secrets/"), name
    for name, svc in services.items():
        for setting in OPENING_SETTINGS:
            assert f"GLFEAT_{setting}" not in svc.get("environment", {}), f"{name} sets GLFEAT_{setting}"
    text = COMPOSE_FILE.read_text()
    for setting in OPENING_SETTINGS:
        assert setting not in text.upper(), setting

    prom_mounts = dict(_secret_target(ref) for ref in services["prometheus"]["secrets"])
    assert set(prom_mounts) == {TOKEN_SECRET}
    prom = yaml.safe_load((DOCKER / "prometheus" / "prometheus.yml").read_text())
    jobs = {j["job_name"]: j for j in prom["scrape_configs"]}
    assert jobs["glfeat"]["authorization"] == {"type": "Bearer", "credentials_file": prom_mounts[TOKEN_SECRET]}
    assert not {"bearer_token", "basic_auth"} & set(jobs["glfeat"]), "the token only from the file"
    assert "authorization" not in jobs["prometheus"], "Prometheus's own metrics need no GLFeat key"


def header_commands(path: Path, first: str) -> list[str]:
    """The shell lines of a file's comment that run ``glfeat keys``: the one starting with ``first`` and those
    after it, up to the first line that is not a command (``#   `` and a command name)."""
    lines = [line[4:] for line in path.read_text().splitlines() if line.startswith("#   ")]
    start = next(i for i, line in enumerate(lines) if line.startswith(first))
    commands = []
    for line in lines[start:]:
        if not re.match(r"(mkdir|chmod|glfeat keys) ", line):
            break
        commands.append(line)
    return commands


def run_pasted(commands: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """Run commands as pasted into bash, with `glfeat` the tree's command line."""
    bin_dir = cwd / ".bin"
    bin_dir.mkdir()
    shim = bin_dir / "glfeat"
    shim.write_text(f'#!/bin/sh\nexec {shlex.join(GLFEAT_CLI)} "$@"\n')
    shim.chmod(0o755)
    env = {**os.environ, "PATH": f"{bin_dir}:/usr/bin:/bin"}
    env.pop("GLFEAT_API_KEYS_FILE", None)
    script = "set -euo pipefail\numask 077\n"  # a careful user's umask: the chmod must make the files readable
    script += "\n".join(commands) + "\n"
    return subprocess.run(["bash", "-c", script], cwd=cwd, env=env, capture_output=True, text=True, timeout=120,
                          check=False)  # fmt: skip


def test_compose_header_makes_the_secret_files(compose_bin, tmp_path):
    """The commands of the compose file's header, pasted into a shell in an empty folder, make the two secret files
    where the compose file looks by default: a keys file with the key "prometheus" whose token is the token file's
    content, readable by the containers' users, in a folder only the owner can enter; compose resolves them."""
    commands = header_commands(COMPOSE_FILE, "mkdir")
    assert any(c.startswith("glfeat keys add prometheus ") for c in commands), commands
    result = run_pasted(commands, tmp_path)
    assert result.returncode == 0, result.stderr
    keys_file, token_file = (tmp_path / SECRET_FILES[s] for s in (KEYS_SECRET, TOKEN_SECRET))
    keys = {k.key_id: k.digest for k in keyfile.read_keys(keys_file)}
    assert "prometheus" in keys and len(keys) >= 2, "Prometheus's key and at least one client key"
    token = token_file.read_text()
    assert token.strip() and token.count("\n") == 1, "the token alone on one line"
    assert keys["prometheus"] == keyfile.hash_token(token.strip())
    assert token.strip() not in keys_file.read_text(), "the keys file holds hashes only"
    for path in (keys_file, token_file):
        assert (path.stat().st_mode & 0o777) == 0o644, f"{path.name}: readable by uid 10001 and nobody"
    assert (keys_file.parent.stat().st_mode & 0o777) == 0o700
    assert result.stdout.strip() and result.stdout.strip() != token.strip(), "the client's token is shown once"

    env = {"GLFEAT_API_KEYS_FILE_HOST": str(keys_file), "GLFEAT_PROMETHEUS_TOKEN_FILE_HOST": str(token_file)}
    resolved = compose_config(compose_bin, tmp_path, "cpu", extra=("--format", "json"), env=env)
    assert resolved.returncode == 0, resolved.stderr
    files = {name: s["file"] for name, s in json.loads(resolved.stdout)["secrets"].items()}
    assert files == {KEYS_SECRET: str(keys_file), TOKEN_SECRET: str(token_file)}


def test_nginx_passes_keys_and_request_ids():
    """The balancer sends the client's Authorization to the replica (never drops or replaces it) and one request id:
    the client's X-Request-ID, else its own $request_id, which it also logs."""
    text = NGINX_CONF.read_text()
    location = text[text.index("location / {") :]
    location = location[: location.index("}")]
    assert "proxy_set_header Authorization $http_authorization;" in location
    assert re.search(r"proxy_set_header X-Request-ID \$(\w+);", location)
    variable = re.search(r"proxy_set_header X-Request-ID \$(\w+);", location).group(1)
    mapping = re.search(r"map \$http_x_request_id \$" + variable + r" \{([^}]*)\}", text)
    assert mapping and re.search(r"default \$http_x_request_id;", mapping.group(1))
    assert re.search(r'"" \$request_id;', mapping.group(1)), "nginx's own id when the client sends none"
    assert f"${variable}" in re.search(r"log_format \w+ ([^;]*);", text, re.S).group(1), "the id in the access log"
    assert "proxy_pass_request_headers off" not in text and "proxy_hide_header X-Request-ID" not in text
    assert not re.search(r"proxy_set_header Authorization\s+\"\"", text)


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
    ready_503 = float(env["GLFEAT_SHUTDOWN_GRACE_S"])
    assert pod["terminationGracePeriodSeconds"] > ready_503 + float(env["GLFEAT_REQUEST_TIMEOUT_S"]) + 5
    probe = container["readinessProbe"]
    assert probe["periodSeconds"] * probe["failureThreshold"] + probe["timeoutSeconds"] < ready_503, "sees the 503"
    assert "lifecycle" not in container, "no preStop sleep: the server's own grace period covers it"
    assert pod["securityContext"]["runAsNonRoot"] is True and pod["securityContext"]["runAsUser"] == CONTAINER_UID
    assert container["securityContext"]["readOnlyRootFilesystem"] is True
    assert {m["mountPath"] for m in container["volumeMounts"]} == {"/tmp", "/etc/glfeat/keys"}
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


def test_kubernetes_api_keys():
    """The pods read the keys file from the Secret glfeat-api-keys, mounted read-only as a folder (no subPath, so an
    updated Secret reaches them), readable by the server's group only; GLFEAT_API_KEYS_FILE names the file in it;
    the probes ask paths that need no key; the Secret is not applied with the manifests (secret.yaml, a placeholder
    with no key, shows its shape), and kustomization.yaml says how to create it."""
    kustomization, docs = load_manifests()
    assert "secret.yaml" not in kustomization["resources"], "re-applying must never replace the real keys"
    assert not kustomization.get("secretGenerator"), kustomization.get("secretGenerator")
    (placeholder,) = yaml.safe_load_all((K8S / "secret.yaml").read_text())
    assert placeholder["kind"] == "Secret" and placeholder["apiVersion"] == "v1"
    name = placeholder["metadata"]["name"]
    (data_key,) = placeholder["stringData"]
    assert keyfile.parse_keys(placeholder["stringData"][data_key], "secret.yaml") == [], "a placeholder: no key"

    pod = docs["Deployment"]["spec"]["template"]["spec"]
    (container,) = pod["containers"]
    volumes = {v["name"]: v for v in pod["volumes"]}
    (volume,) = [v for v in volumes.values() if "secret" in v]
    assert volume["secret"]["secretName"] == name and not volume["secret"].get("optional")
    mode = volume["secret"]["defaultMode"]
    assert mode & 0o040 and not mode & 0o007, f"{mode:o}: group-readable, not world-readable"
    assert pod["securityContext"]["fsGroup"] == pod["securityContext"]["runAsGroup"] == CONTAINER_UID
    (mount,) = [m for m in container["volumeMounts"] if m["name"] == volume["name"]]
    assert mount["readOnly"] is True and "subPath" not in mount
    env = {e["name"]: e["value"] for e in container["env"]}
    assert env["GLFEAT_API_KEYS_FILE"] == f"{mount['mountPath']}/{data_key}"
    assert env["GLFEAT_LOG_FORMAT"] == "json"
    assert not {f"GLFEAT_{s}" for s in OPENING_SETTINGS} & set(env), env
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        path = container[probe]["httpGet"]["path"]
        assert not auth.needs_key(path, auth.Settings(api_keys_file=env["GLFEAT_API_KEYS_FILE"])), (probe, path)

    namespace = docs["Namespace"]["metadata"]["name"]
    text = (K8S / "kustomization.yaml").read_text()
    create = f"kubectl create secret generic {name} -n {namespace} --from-file={data_key}="
    assert create in text and create in (K8S / "secret.yaml").read_text(), create
    assert "glfeat keys add prometheus --file" in text
    for path in K8S.iterdir():
        for setting in OPENING_SETTINGS:
            assert setting not in path.read_text().upper(), (path.name, setting)


def test_kubernetes_prometheus_scrapes_with_a_token_file():
    config = yaml.safe_load((K8S / "prometheus.yml").read_text())
    (job,) = config["scrape_configs"]
    authorization = job["authorization"]
    assert authorization["type"] == "Bearer" and authorization["credentials_file"].startswith("/")
    assert not {"bearer_token", "basic_auth"} & set(job) and "credentials" not in authorization
    secret_dir, token_key = authorization["credentials_file"].rsplit("/", 1)
    secret_name = secret_dir.rsplit("/", 1)[1]
    create = f"kubectl create secret generic {secret_name} "
    text = (K8S / "prometheus.yml").read_text()
    assert create in text and f"--from-file={token_key}=" in text, "how to make the token's Secret"


# ------------------------------------------------------------------------------------------------------ tokens
#: What `glfeat keys add` prints: secrets.token_urlsafe(32), 43 characters of the URL-safe alphabet.
TOKEN_LIKE = re.compile(r"(?<![A-Za-z0-9_-])[A-Za-z0-9_-]{32,}(?![A-Za-z0-9_-])")


def looks_like_a_token(word: str) -> bool:
    """Not a hexadecimal hash (hashes of tokens may be committed), and random-looking: many distinct characters (a
    43-character token has about 31, identifiers and metric names under 20), or digits and both cases."""
    if re.fullmatch(r"[0-9a-fA-F]+", word):
        return False
    mixed = all(re.search(c, word) for c in ("[0-9]", "[a-z]", "[A-Z]"))
    return len(set(word)) >= 21 or mixed


def deployment_files() -> list[Path]:
    files = [COMPOSE_FILE, REPO / ".dockerignore", *(p for p in DOCKER.rglob("*") if p.is_file())]
    return [p for p in files if "__pycache__" not in p.parts]


def test_no_token_is_committed(tmp_path):
    """No deployment file holds a token (hashes are fine), an inline bearer token or inline credentials; no secret
    file is tracked by git or reaches the image's build context; the check itself spots a real token."""
    for path in deployment_files():
        text = path.read_text(errors="replace")
        tokens = [w for w in TOKEN_LIKE.findall(text) if looks_like_a_token(w)]
        assert not tokens, f"{path.relative_to(REPO)}: {tokens}"
        bearer = re.findall(r"Bearer[ \t]+([^\s<>\"'`$]+)", text)
        assert all(b.startswith("error=") for b in bearer), f"{path.relative_to(REPO)}: Bearer {bearer}"
        if path.suffix in (".yml", ".yaml"):
            for doc in yaml.safe_load_all(text):
                assert not _inline_credentials(doc), f"{path.relative_to(REPO)}: {_inline_credentials(doc)}"
    # the check recognises what `glfeat keys add` prints
    result = subprocess.run([*GLFEAT_CLI, "keys", "add", "probe", "--file", str(tmp_path / "keys")],
                            capture_output=True, text=True, timeout=60, check=False)  # fmt: skip
    assert result.returncode == 0, result.stderr
    (token,) = TOKEN_LIKE.findall(result.stdout)
    assert token == result.stdout.strip() and looks_like_a_token(token), token
    (line,) = (tmp_path / "keys").read_text().splitlines()
    assert not [w for w in TOKEN_LIKE.findall(line) if looks_like_a_token(w)], "a keys file line is no token"

    rules = dockerignore_rules()
    for path in SECRET_FILES.values():
        assert not in_build_context(path, rules), f"{path} must stay out of the build context"
    git = shutil.which("git")
    if git and (REPO / ".git").exists():
        tracked = subprocess.run([git, "-C", str(REPO), "ls-files", "secrets", *SECRET_FILES.values()],
                                 capture_output=True, text=True, timeout=60, check=False)  # fmt: skip
        assert tracked.returncode == 0 and tracked.stdout == "", tracked.stdout


def _inline_credentials(doc) -> list[str]:
    """Keys of a YAML document that would carry a secret inline (Prometheus's bearer_token or credentials)."""
    found = []
    if isinstance(doc, dict):
        for key, value in doc.items():
            if key in ("bearer_token", "credentials", "password") and isinstance(value, str) and value:
                found.append(key)
            found += _inline_credentials(value)
    elif isinstance(doc, list):
        for item in doc:
            found += _inline_credentials(item)
    return found
