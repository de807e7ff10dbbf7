"""A real ``python -m glfeat_service`` on a free loopback port for the bench scripts: started, waited for until
``/readyz`` answers 200, stopped with SIGTERM (then SIGKILL) when the block ends; its log kept for reading."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import httpx

ROOT = Path(__file__).resolve().parents[1]
#: random weights on the CPU, quiet: for benches about the service's behaviour, not its features
BEHAVIOUR_ENV = {"GLFEAT_ALLOW_RANDOM_WEIGHTS": "1", "GLFEAT_DEVICE": "cpu", "GLFEAT_LOG_LEVEL": "warning"}


def with_children(pid: int) -> list[int]:
    """``pid`` and its child processes (the service's inference processes), from Linux ``/proc``."""
    pids = [pid]
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            with contextlib.suppress(FileNotFoundError, ProcessLookupError, ValueError):
                if int(Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    pids.append(int(entry))
    return pids


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class LocalService:
    proc: subprocess.Popen
    port: int
    log_file: IO[str]

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def log(self) -> str:
        self.log_file.seek(0)
        return self.log_file.read()


@contextlib.contextmanager
def local_service(
    *flags: str, env: dict | None = None, ready_timeout: float = 300.0, cwd: Path = ROOT
) -> Iterator[LocalService]:
    """The service with ``flags`` and ``env`` (on top of the environment), run in ``cwd`` (whose ``glfeat`` package
    it imports), ready; ``SystemExit`` with its log when it exits or is not ready within ``ready_timeout`` seconds."""
    port = free_port()
    log_file = tempfile.TemporaryFile("w+")  # noqa: SIM115 (read while and after the server runs)
    cmd = [sys.executable, "-m", "glfeat_service", "--host", "127.0.0.1", "--port", str(port), *flags]
    proc = subprocess.Popen(cmd, cwd=cwd, env={**os.environ, **(env or {})}, stdout=log_file, stderr=subprocess.STDOUT)
    service = LocalService(proc, port, log_file)
    try:
        end = time.monotonic() + ready_timeout
        while proc.poll() is None:
            try:
                if httpx.get(service.url + "/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > end:
                raise SystemExit(f"server not ready in {ready_timeout:g} s:\n{service.log()[-3000:]}")
            time.sleep(0.2)
        else:
            raise SystemExit(f"server exited with {proc.returncode}:\n{service.log()[-3000:]}")
        yield service
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
