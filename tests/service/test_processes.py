"""Inference processes (:mod:`glfeat_service.processes`), the CPU default: the same features and errors as the
in-thread path, a killed process replaced without losing the next image, and nothing left behind at shutdown."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from glfeat_contract import wire
from glfeat_service import Settings

from ..data_paths import data_root
from .conftest import WAIT_S, ServiceProcess, encode, free_port, make_image, metric_value, seeded_model, serve

JPEG = {"content-type": "image/jpeg"}
PNG = {"content-type": "image/png"}


def photo() -> bytes:
    """A real photo of the data folder as a JPEG (a synthetic textured one without it)."""
    files = sorted((data_root() / "photos").rglob("*.jpg"))
    if files:
        return Path(files[0]).read_bytes()
    return encode(make_image(640, 480), ".jpg")


def features(response) -> wire.ExtractResult:
    assert response.status_code == 200, response.text
    return wire.decode_extract(response.content, response.headers["content-type"])


def stat(pid: int) -> list[str]:
    """The fields of ``/proc/PID/stat`` after the command name: state, parent, ..., utime at 11, nice at 16."""
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()


def cpu_seconds(pid: int) -> float:
    fields = stat(pid)
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def alive(pid: int) -> bool:
    """Running, not a zombie."""
    try:
        return stat(pid)[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


@pytest.fixture(scope="module")
def client():
    settings = Settings(max_delay_ms=1.0, inference_processes=True, request_timeout_s=120.0)
    with serve(settings, raise_server_exceptions=False) as c:
        yield c


def test_the_cpu_default_runs_each_inference_worker_in_a_process(client):
    runtime = client.app.state.runtime
    assert Settings().inference_processes
    assert client.get("/info").json()["batching"]["inference_processes"] == len(runtime.processes) >= 1
    assert all(alive(p.pid) and p.pid != os.getpid() for p in runtime.processes)


def test_features_equal_the_in_thread_path(client):
    body = photo()
    query = "/extract?max_keypoints=2000"
    got = features(client.post(query, content=body, headers=JPEG))
    with serve(Settings(max_delay_ms=1.0, inference_processes=False)) as threads:
        assert threads.get("/info").json()["batching"]["inference_processes"] == 0
        want = features(threads.post(query, content=body, headers=JPEG))
    assert len(got.keypoints) > 500 and got.image_size == want.image_size
    # the same code, model and torch threads on the same pixels: the same bits
    np.testing.assert_array_equal(got.keypoints, want.keypoints)
    np.testing.assert_array_equal(got.scores, want.scores)
    np.testing.assert_array_equal(got.descriptors, want.descriptors)


def test_an_image_the_decoder_refuses_keeps_its_status_and_message(client):
    broken = encode(make_image(320, 240))[:64]  # the header (IHDR) is whole, the pixel data is missing
    got = client.post("/extract", content=broken, headers=PNG)
    with serve(Settings(max_delay_ms=1.0, inference_processes=False)) as threads:
        want = threads.post("/extract", content=broken, headers=PNG)
    assert got.status_code == want.status_code == 400
    body = {k: v for k, v in got.json().items() if k != "request_id"}
    assert body == {k: v for k, v in want.json().items() if k != "request_id"}
    assert "image data (corrupt or truncated)" in body["detail"]
    assert features(client.post("/extract", content=encode(make_image(96, 64)), headers=PNG)).image_size == (96, 64)


def test_a_process_killed_between_images_is_replaced_before_the_next(client):
    process = client.app.state.runtime.processes[0]
    old, started = process.pid, process.started
    os.kill(old, signal.SIGKILL)
    deadline = time.monotonic() + WAIT_S
    while alive(old) and time.monotonic() < deadline:
        time.sleep(0.01)
    bodies = [encode(make_image(160, 120, seed=i)) for i in range(4)]
    for body in bodies:  # every image answered: the one that found the process dead went to its replacement
        assert features(client.post("/extract", content=body, headers=PNG)).keypoints.shape[0] > 0
    assert process.started == started + 1 and process.pid != old and alive(process.pid)
    restarts = metric_value(client.get("/metrics").text, "glfeat_inference_process_restarts")
    assert restarts == sum(p.started - 1 for p in client.app.state.runtime.processes) >= 1


def kill_while_running(process, sent: int) -> int:
    """SIGKILL ``process`` once its image number ``sent + 1`` is being decoded or extracted; returns the pid."""
    deadline = time.monotonic() + WAIT_S
    while process.sent <= sent and time.monotonic() < deadline:
        time.sleep(0.005)
    pid, before = process.pid, cpu_seconds(process.pid)
    while cpu_seconds(pid) < before + 0.3 and time.monotonic() < deadline:
        time.sleep(0.005)
    os.kill(pid, signal.SIGKILL)
    return pid


def post_in_thread(client, body: bytes) -> tuple[threading.Thread, dict]:
    result: dict = {}
    request = threading.Thread(target=lambda: result.update(r=client.post("/extract", content=body, headers=JPEG)))
    request.start()
    return request, result


#: seconds of work on one thread
BIG = encode(make_image(3000, 2400), ".jpg")


def test_the_image_of_a_process_killed_while_running_it_goes_to_the_replacement(client):
    process = client.app.state.runtime.processes[0]
    request, result = post_in_thread(client, BIG)
    old = kill_while_running(process, process.sent)
    request.join(WAIT_S)
    assert features(result["r"]).image_size == (3000, 2400)
    assert process.pid != old and alive(process.pid)


def test_an_image_during_which_two_processes_die_fails_alone(client):
    process = client.app.state.runtime.processes[0]
    sent = process.sent
    request, result = post_in_thread(client, BIG)
    kill_while_running(process, sent)
    last = kill_while_running(process, sent + 1)  # the replacement, running the same image
    request.join(WAIT_S)
    r = result["r"]
    assert r.status_code == 500 and r.json()["detail"] == "internal server error"
    assert process.pid != last and alive(process.pid)
    assert features(client.post("/extract", content=encode(make_image(160, 120)), headers=PNG)).image_size == (160, 120)


def niceness(pid: int) -> int:
    return int(stat(pid)[16])


def test_the_processes_run_at_the_inference_threads_priority_replacements_too(client):
    process = client.app.state.runtime.processes[0]
    server = os.getpriority(os.PRIO_PROCESS, os.getpid())
    assert niceness(process.pid) == min(server + 10, 19)  # worker_nice's default
    old = process.pid
    os.kill(old, signal.SIGKILL)  # replaced from the (lowered) inference thread
    assert features(client.post("/extract", content=encode(make_image(96, 64)), headers=PNG)).image_size == (96, 64)
    assert process.pid != old and niceness(process.pid) == min(server + 10, 19)


def test_interrupts_reach_the_server_not_the_processes(client):
    """Ctrl-C signals the whole process group; the server drains and closes its processes itself."""
    process = client.app.state.runtime.processes[0]
    pid = process.pid
    os.kill(pid, signal.SIGINT)
    os.kill(pid, signal.SIGTERM)
    assert features(client.post("/extract", content=encode(make_image(160, 120)), headers=PNG)).keypoints.shape[0]
    assert process.pid == pid and alive(pid)


def memory_files() -> int:
    """Open descriptors of this process on the processes' shared blocks."""
    fds = Path("/proc/self/fd")
    return sum("memfd:glfeat-features" in os.path.realpath(fds / fd) for fd in os.listdir(fds))


def test_shutdown_leaves_no_process_and_no_shared_memory():
    before = memory_files()
    with serve(Settings(max_delay_ms=1.0, inference_processes=True)) as c:
        pids = [p.pid for p in c.app.state.runtime.processes]
        assert pids and all(alive(pid) for pid in pids)
        assert memory_files() > before
        assert c.post("/extract", content=encode(make_image(160, 120)), headers=PNG).status_code == 200
    assert not any(alive(pid) for pid in pids)
    assert memory_files() == before


def test_a_process_that_cannot_start_leaves_the_service_not_ready():
    model = seeded_model()
    checkpoint = model.checkpoint("broken")
    checkpoint["state_dict"] = dict(list(checkpoint["state_dict"].items())[1:])  # a tensor short: strict load fails
    model.checkpoint = lambda name: checkpoint
    with serve(Settings(max_delay_ms=1.0, inference_processes=True), model=model, ready=False) as c:
        deadline = time.monotonic() + WAIT_S
        while c.app.state.runtime.state.startswith(("starting", "warming")) and time.monotonic() < deadline:
            time.sleep(0.02)
        r = c.get("/readyz")
        assert r.status_code == 503 and "failed" in r.json()["status"]
        assert c.post("/extract", content=encode(make_image(96, 64)), headers=PNG).status_code == 503


def test_settings_other_than_the_cpu_default_run_in_threads():
    with serve(Settings(max_delay_ms=1.0, inference_processes=True, network_batch_size=2)) as c:
        assert c.app.state.runtime.processes == []
        assert c.get("/info").json()["batching"]["inference_processes"] == 0
        assert c.post("/extract", content=encode(make_image(160, 120)), headers=PNG).status_code == 200


def children(pid: int) -> list[int]:
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            with contextlib.suppress(FileNotFoundError, ProcessLookupError):
                if int(stat(int(entry))[1]) == pid:
                    out.append(int(entry))
    return out


def inference_children(pid: int) -> list[int]:
    """The inference processes of server ``pid`` (its spawned children but multiprocessing's resource tracker)."""
    found = []
    for c in children(pid):
        cmdline = Path(f"/proc/{c}/cmdline").read_text(errors="replace")
        if "spawn_main" in cmdline and "resource_tracker" not in cmdline:
            found.append(c)
    return found


def test_the_processes_exit_when_the_server_is_killed(tmp_path):
    server = ServiceProcess(tmp_path, "--allow-random-weights", "--device", "cpu", "--inference-workers", "2")
    try:
        server.wait_ready()
        assert httpx.get(server.url + "/info").json()["batching"]["inference_processes"] == 2
        workers = inference_children(server.proc.pid)
        assert len(workers) == 2
        server.proc.kill()  # no shutdown: the processes see their pipes close
        server.proc.wait(WAIT_S)
        deadline = time.monotonic() + WAIT_S
        while any(alive(c) for c in workers) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert not any(alive(c) for c in workers)
    finally:
        server.proc.kill()
        server.proc.wait(WAIT_S)


def test_a_script_without_a_main_guard_gets_a_service_that_says_it_is_not_ready(tmp_path):
    """Spawned processes import the parent's main script: without ``if __name__ == "__main__":`` they cannot
    start. The service then answers, and says so on ``/readyz``, instead of hanging or multiplying."""
    port = free_port()
    script = tmp_path / "serve.py"
    script.write_text(
        "import sys\nfrom glfeat_service.cli import main\n"
        f"sys.exit(main(['--host', '127.0.0.1', '--port', '{port}', '--allow-random-weights', '--device', 'cpu']))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    log = (tmp_path / "log").open("wb")
    proc = subprocess.Popen([sys.executable, str(script)], env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        status, deadline = None, time.monotonic() + 2 * WAIT_S
        while time.monotonic() < deadline and not (status or "").startswith("failed"):
            assert proc.poll() is None, (tmp_path / "log").read_text()[-2000:]
            with contextlib.suppress(httpx.TransportError):
                status = httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2.0).json()["status"]
            time.sleep(0.1)
        assert status.startswith("failed"), status
        assert len(inference_children(proc.pid)) <= 2  # the ones that could not start, nothing more
    finally:
        proc.kill()
        proc.wait(WAIT_S)
        log.close()
