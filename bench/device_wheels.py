"""Wheels of what the GPU check needs beyond a device image that has torch, numpy, OpenCV, Pillow, h11, httpx,
msgpack and prometheus-client but not the service's web stack: saved to ``.whl/`` (ignored by git) for CPython 3.12
on manylinux x86-64, at the versions installed in this environment (the ones the tests ran with).

    .venv/bin/python bench/device_wheels.py            # here, where PyPI is reachable
    sh bench/gpu_check_device.sh                       # there: installs .whl/*.whl to /tmp/site, runs the check
"""

from __future__ import annotations

import argparse
import importlib.metadata
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: the service's requirements (and theirs) that a torch image does not bring
PACKAGES = (
    "fastapi", "starlette", "uvicorn", "click", "anyio", "annotated-doc", "opentelemetry-api", "pydantic",
    "pydantic-core", "pydantic-settings", "python-dotenv", "annotated-types", "typing-inspection",
    "typing-extensions", "python-multipart", "limits", "deprecated", "asgi-correlation-id", "fastapi-offline",
)  # fmt: skip
PLATFORMS = ("manylinux_2_28_x86_64", "manylinux_2_27_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64",
             "manylinux1_x86_64", "manylinux_2_24_x86_64", "manylinux_2_34_x86_64")  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dest", type=Path, default=ROOT / ".whl")
    ap.add_argument("--python-version", default="3.12", help="of the interpreter there (default 3.12)")
    args = ap.parse_args()
    pins = [f"{name}=={importlib.metadata.version(name)}" for name in PACKAGES]
    platforms = [f"--platform={p}" for p in PLATFORMS]
    cmd = [sys.executable, "-m", "pip", "download", "-q", "--no-deps", "--only-binary=:all:", "--python-version",
           args.python_version, "--implementation", "cp", *platforms, "-d", str(args.dest), *pins]  # fmt: skip
    result = subprocess.run(cmd, check=False)
    if result.returncode == 0:
        print(f"{len(pins)} wheels in {args.dest}: {' '.join(pins)}")
    return result.returncode


if __name__ == "__main__":
    sys.exit(main())
