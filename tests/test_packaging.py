"""The distributions as a user installs them: the service distribution alone, in a fresh virtual environment, gives a
``glfeat serve`` that starts and answers; the client installs without torch. Slow (pip installs), hence ``slow``."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def _run(*cmd, **kwargs) -> str:
    done = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=900, **kwargs)
    assert done.returncode == 0, f"{cmd}:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return done.stdout


def _venv(path: Path) -> Path:
    _run(sys.executable, "-m", "venv", path)
    return path / "bin"


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    """A copy of the source tree, so that the builds leave nothing in the checkout."""
    out = tmp_path_factory.mktemp("src") / "glfeat"
    shutil.copytree(
        REPO, out, ignore=shutil.ignore_patterns(".git", ".venv", "runs", "build", "*.egg-info", "__pycache__")
    )
    return out


@pytest.fixture(scope="module")
def wheelhouse(tmp_path_factory, source) -> Path:
    """Wheels of the in-tree distributions the service needs (what an index would hold)."""
    out = tmp_path_factory.mktemp("wheels")
    _run(sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", out, source / "contract", source)
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_service_distribution_alone_gives_a_glfeat_serve_that_starts(tmp_path, source, wheelhouse):
    bin_ = _venv(tmp_path / "venv")
    import torch

    # the CPU torch this machine has; the service's own requirement (torch>=2.2) is then satisfied as it is
    _run(bin_ / "pip", "install", "-q", f"torch=={torch.__version__.split('+')[0]}")
    _run(bin_ / "pip", "install", "-q", "--find-links", wheelhouse, source / "service")
    _run(bin_ / "pip", "check")
    assert "glfeat_client" not in _run(bin_ / "python", "-m", "pip", "list", "--format=freeze").replace("-", "_")
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("GLFEAT_")}
    log = tmp_path / "serve.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            [bin_ / "glfeat", "serve", "--host", "127.0.0.1", "--port", str(port)],
            cwd=tmp_path, env=env, stdout=out, stderr=subprocess.STDOUT,
        )  # fmt: skip
    try:
        deadline = time.monotonic() + 180
        status = None
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/readyz", timeout=2) as r:
                    status = r.status
                    break
            except OSError:
                time.sleep(0.5)
        assert status == 200, log.read_text()[-3000:]
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/info", timeout=5) as r:
            served = json.loads(r.read())["model"]["weights"]
        import glfeat

        assert served == glfeat.GLFeat.from_pretrained(device="cpu").weights_name  # the shipped weights, not random
    finally:
        proc.terminate()
        proc.wait(timeout=60)


def test_client_installs_without_torch(tmp_path, source, wheelhouse):
    bin_ = _venv(tmp_path / "venv")
    _run(bin_ / "pip", "install", "-q", "--find-links", wheelhouse, source / "clients")
    _run(bin_ / "pip", "check")
    frozen = _run(bin_ / "python", "-m", "pip", "list", "--format=freeze").lower()
    assert "torch" not in frozen and "glfeat-contract" in frozen.replace("_", "-")
    code = "import sys, glfeat_client, glfeat_client.client, glfeat_client.cli; sys.exit('torch' in sys.modules)"
    _run(bin_ / "python", "-c", code)
    _run(bin_ / "glfeat-client", "--help")
