"""Service figures, each ratio against a baseline measured in the same run on the same machine.

1. in-process ``GLFeat.extract_batch`` throughput on decoded 640x480 images (the baseline), with
   ``batch_size=max_batch_size`` and with ``batch_size=1``;
2. HTTP throughput of ``python -m glfeat_service`` (a real uvicorn process on loopback) with 16 concurrent clients
   sending 640x480 JPEGs, batching on, each window after ``--warmup`` s of unmeasured load; ratio to 1.;
3. the same load with ``--max-batch-size 1`` (batching off); ratio of 2. to 3.;
4. p50/p95/p99 latency at 1, 4 and 16 concurrent clients (batching on);
5. response bytes per image: msgpack float32, msgpack float16 descriptors, JSON;
6. CPU seconds of the server (its process and its inference processes; its inference workers apart) and of the load
   generator during 2., per image and in cores, beside the in-process CPU per image of 1. with workers, and the cores
   the whole machine left idle (idle, I/O wait and steal);
7. the ratio of the best HTTP rate to the best in-process rate (modes of 1. and 8.) of each round and their median
   (the machine's speed drifts between rounds; within a round the windows are seconds apart);
8. in-process from the same JPEG bytes the clients send: one worker per core decoding and extracting one image at a
   time (what a program holding the files does without the service), one of the in-process modes of 7.

    .venv/bin/python bench/serve_throughput.py                     # ALIKE-N of --shared-weights if present
    .venv/bin/python bench/serve_throughput.py --duration 10 --device cuda --data DIR --shared-weights DIR

Only loopback traffic; every loop is bounded by ``--duration`` seconds and ``--max-requests``.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from pathlib import Path

import cv2
import httpx
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import http_load  # noqa: E402
from local_service import local_service, with_children  # noqa: E402
from shared_paths import add_path_flags  # noqa: E402

import glfeat  # noqa: E402
from glfeat.data import alike_n_checkpoint  # noqa: E402
from glfeat.in_process import decode  # noqa: E402
from glfeat.threads import torch_threads  # noqa: E402


def load_images(data: Path, count: int, size=(640, 480)) -> list[np.ndarray]:
    """``count`` real photos (resized to ``size``) from ``photos/`` of the data root ``data``, else textured
    synthetic images."""
    files = sorted((data / "photos").rglob("*.jpg"))[:count]
    images = []
    for f in files:
        bgr = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if bgr is not None:
            images.append(cv2.cvtColor(cv2.resize(bgr, size, interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB))
    rng = np.random.default_rng(0)
    while len(images) < count:  # no data folder: smooth noise with structure
        noise = rng.integers(0, 256, (size[1] // 8, size[0] // 8, 3), dtype=np.uint8)
        images.append(cv2.resize(noise, size, interpolation=cv2.INTER_CUBIC))
    return images


def jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf.tobytes()


def percentiles(values: list[float]) -> dict[str, float]:
    a = np.asarray(values) * 1e3
    return {f"p{q}": float(np.percentile(a, q)) for q in (50, 95, 99)} if len(a) else {}


# ------------------------------------------------------------------------------------------------ in-process
def in_process(
    model,
    images,
    batch_size: int,
    duration: float,
    max_images: int,
    workers: int = 1,
    threads: int | None = None,
    network_batch: int | None = None,
) -> tuple[int, float, float]:
    """Images done, seconds and CPU seconds of this process taken by back-to-back ``extract_batch`` calls for about
    ``duration`` s, with
    ``workers`` threads sharing each batch and ``threads`` torch threads (process-wide, restored after)."""

    with torch_threads(threads or torch.get_num_threads()):
        done, start, cpu = 0, time.perf_counter(), time.process_time()
        while time.perf_counter() - start < duration and done < max_images:
            chunk = [images[(done + i) % len(images)] for i in range(batch_size)]
            model.extract_batch(chunk, batch_size=network_batch or batch_size, workers=workers)
            done += batch_size
        return done, time.perf_counter() - start, time.process_time() - cpu


def in_process_from_jpeg(model, bodies: list[bytes], duration: float, max_images: int, workers: int):
    """Images done and seconds of ``workers`` threads each decoding a JPEG of ``bodies`` and extracting its features
    (``glfeat.in_process.decode`` then ``extract``, one torch thread per worker), for about ``duration`` s: what a
    program holding the same files as the HTTP clients does without the service."""
    threads = model.cpu_threads
    model.cpu_threads = 1  # each worker one torch thread, as the service's inference workers
    counter = itertools.count()

    def worker() -> int:
        done = 0
        while time.perf_counter() < stop_at:
            n = next(counter)
            if n >= max_images:
                break
            model.extract(decode(bodies[n % len(bodies)]))
            done += 1
        return done

    try:
        with torch_threads(1):
            start = time.perf_counter()
            stop_at = start + duration
            with ThreadPoolExecutor(workers) as pool:
                done = sum(pool.map(lambda _: worker(), range(workers)))
            return done, time.perf_counter() - start
    finally:
        model.cpu_threads = threads


# ---------------------------------------------------------------------------------------------------- server
def process_cpu_seconds(pid: int | str) -> float:
    """User + system CPU seconds of process ``pid`` (or ``"pid/task/tid"``: one thread) so far (Linux ``/proc``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def thread_cpu_seconds(pid: int) -> dict[str, float]:
    """User + system CPU seconds so far of each thread of process ``pid`` and of its child processes (the inference
    processes), keyed ``"pid/task/tid"`` (Linux ``/proc``)."""
    out = {}
    for p in with_children(pid):
        with contextlib.suppress(FileNotFoundError):
            for tid in os.listdir(f"/proc/{p}/task"):
                with contextlib.suppress(FileNotFoundError):  # a thread that ended meanwhile
                    out[f"{p}/task/{tid}"] = process_cpu_seconds(f"{p}/task/{tid}")
    return out


def machine_idle_seconds() -> float:
    """Idle + I/O-wait + steal CPU seconds of the whole machine so far, all cores together (Linux ``/proc/stat``):
    time that no process of this machine ran."""
    fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    idle, iowait, steal = fields[3], fields[4], fields[7]
    return (idle + iowait + steal) / os.sysconf("SC_CLK_TCK")


@contextlib.contextmanager
def cpu_seconds(server_pid: int, busiest: int = 2):
    """CPU seconds of the server (its process and its inference processes) and of the machine left idle over the
    block, and the block's wall time; ``server_busiest``: the CPU seconds of the server's ``busiest`` threads (its
    inference workers under load)."""
    out: dict[str, float] = {}
    threads = thread_cpu_seconds(server_pid)
    idle, wall = machine_idle_seconds(), time.perf_counter()
    yield out
    used = sorted((t - threads.get(tid, 0.0) for tid, t in thread_cpu_seconds(server_pid).items()), reverse=True)
    out["idle"] = machine_idle_seconds() - idle
    out["wall"] = time.perf_counter() - wall
    out["server"] = sum(used)
    out["server_busiest"] = sum(used[:busiest])


def Server(weights: str | None, device: str, threads: int | None, ready_timeout: float = 180.0, **flags):
    """``python -m glfeat_service`` on a free loopback port (:func:`local_service.local_service`) with ``flags`` as
    its command-line options, until the block ends (``SystemExit`` when not ready within ``ready_timeout`` s)."""
    args = ["--device", device, "--log-level", "warning"]
    args += ["--weights", weights] if weights else ["--allow-random-weights"]
    if threads:
        args += ["--torch-threads", str(threads)]
    for k, v in flags.items():
        args += [f"--{k.replace('_', '-')}", str(v)]
    return local_service(*args, ready_timeout=ready_timeout)


class LoadGenerator:
    """:func:`http_load.load` in ``processes`` processes at once (started once, reused for every window), the
    clients and the request cap shared out between them: one Python process parsing 2.6 MB responses for 16 client
    threads holds its GIL long enough to leave the server idle between requests."""

    def __init__(self, processes: int) -> None:
        self.processes = processes
        self.pool = ProcessPoolExecutor(processes, mp_context=multiprocessing.get_context("spawn"))
        list(self.pool.map(http_load.ready, range(processes)))  # the processes exist and have imported http_load

    def load(self, url: str, bodies: list[bytes], clients: int, duration: float, max_requests: int, query: str = ""):
        """Like :func:`http_load.load`, over all processes: latencies, errors, elapsed (s) and CPU seconds."""
        share = [clients // self.processes + (i < clients % self.processes) for i in range(self.processes)]
        jobs = [
            self.pool.submit(http_load.load, url, bodies, n, duration, max(1, max_requests * n // clients), query, i)
            for i, n in enumerate(share)
            if n
        ]
        runs = [job.result() for job in jobs]
        return {
            "latencies": [t for r in runs for t in r["latencies"]],
            "errors": [e for r in runs for e in r["errors"]],
            "elapsed": max(r["elapsed"] for r in runs),
            "cpu_s": sum(r["cpu_s"] for r in runs),
        }

    def close(self) -> None:
        self.pool.shutdown()


def summary(runs: list[dict], clients: int) -> dict:
    """Throughput and latency percentiles over several windows of :func:`load`."""
    latencies = [t for r in runs for t in r["latencies"]]
    elapsed = sum(r["elapsed"] for r in runs)
    return {"clients": clients, "images": len(latencies), "seconds": elapsed, "images_per_s": len(latencies) / elapsed,
            "errors": sum(len(r["errors"]) for r in runs), **percentiles(latencies)}  # fmt: skip


def batch_histogram(url: str) -> float:
    text = httpx.get(url + "/metrics").text
    values = {}
    for line in text.splitlines():
        if line.startswith(("glfeat_batch_size_sum", "glfeat_batch_size_count")):
            name, value = line.rsplit(" ", 1)
            values[name] = float(value)
    return values.get("glfeat_batch_size_sum", 0.0) / max(values.get("glfeat_batch_size_count", 1.0), 1.0)


def payload_bytes(url: str, body: bytes) -> dict[str, int]:
    headers = {"content-type": "image/jpeg"}
    out = {}
    for name, query, accept in (
        ("msgpack_float32", "", "application/msgpack"),
        ("msgpack_float16", "?descriptor_dtype=float16", "application/msgpack"),
        ("json_float32", "", "application/json"),
    ):
        r = httpx.post(url + "/extract" + query, content=body, headers={**headers, "accept": accept}, timeout=120)
        r.raise_for_status()
        out[name] = len(r.content)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", default=None, help="checkpoint path (default: ALIKE-N from the shared weights)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=None, help="torch threads, in-process and in the server")
    ap.add_argument("--images", type=int, default=32, help="distinct 640x480 images")
    ap.add_argument("--clients", type=int, default=16)
    ap.add_argument("--max-batch-size", type=int, default=8)
    ap.add_argument("--max-delay-ms", type=float, default=None, help="the servers' (default: the service's own)")
    ap.add_argument("--client-processes", type=int, default=4, help="load generator processes sharing the clients")
    ap.add_argument("--duration", type=float, default=30.0, help="seconds per throughput measurement, all rounds")
    ap.add_argument("--rounds", type=int, default=3, help="alternating windows per measurement")
    ap.add_argument(
        "--warmup", type=float, default=2.0, help="seconds of unmeasured load on a server before each of its windows"
    )
    ap.add_argument("--max-requests", type=int, default=5000, help="cap per phase")
    ap.add_argument("--max-keypoints", type=int, default=5000)
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    add_path_flags(ap)
    args = ap.parse_args(argv)

    weights = args.weights
    if weights is None:
        alike = alike_n_checkpoint(args.shared_weights)
        weights = str(alike) if alike.is_file() else None
    if args.threads:
        torch.set_num_threads(args.threads)
    model = glfeat.GLFeat.from_pretrained(weights, device=args.device) if weights else glfeat.GLFeat().to(args.device)
    images = load_images(args.data, args.images)
    bodies = [jpeg(im) for im in images]
    query = f"?max_keypoints={args.max_keypoints}"
    figures: dict = {
        "weights": model.weights_name,
        "device": args.device,
        "cpu_count": os.cpu_count(),
        "load_average_start": os.getloadavg()[0],
        "jpeg_bytes_mean": float(np.mean([len(b) for b in bodies])),
    }

    print(f"# weights {model.weights_name}, device {args.device}, {len(images)} images 640x480", flush=True)
    # Both servers stay up; the three throughput measurements alternate in short windows, round after round, so
    # that load from elsewhere on the machine hits all three alike.
    common = {} if args.max_delay_ms is None else {"max_delay_ms": args.max_delay_ms}
    window = args.duration / args.rounds
    loader = LoadGenerator(args.client_processes)
    with (
        contextlib.closing(loader),
        Server(weights, args.device, args.threads, max_batch_size=args.max_batch_size, **common) as on_server,
        Server(weights, args.device, args.threads, max_batch_size=1, **common) as off_server,
    ):
        model.extract_batch(images[: args.max_batch_size], batch_size=args.max_batch_size)  # warm-up
        base_done = base_s = single_done = single_s = par_done = par_s = par_cpu = jpeg_done = jpeg_s = 0.0
        cpu_on: dict[str, float] = {}
        on_runs, off_runs = [], []
        round_ratios: list[float] = []  # best HTTP / best in-process of each round: drift between rounds cancels
        cores = torch.get_num_threads()
        for r in range(args.rounds):
            done, seconds, _ = in_process(model, images, args.max_batch_size, window, args.max_requests)
            base_done, base_s = base_done + done, base_s + seconds
            # the server's CPU default: one image per network call, one worker per core, one torch thread each
            donep, secondsp, cpup = in_process(
                model, images, args.max_batch_size, window, args.max_requests, cores, 1, 1
            )
            par_done, par_s, par_cpu = par_done + donep, par_s + secondsp, par_cpu + cpup
            done1, seconds1, _ = in_process(model, images, 1, window, args.max_requests)
            single_done, single_s = single_done + done1, single_s + seconds1
            donej, secondsj = in_process_from_jpeg(model, bodies, window, args.max_requests, cores)
            jpeg_done, jpeg_s = jpeg_done + donej, jpeg_s + secondsj
            # a server left idle through the other windows answers slower at first; the in-process windows run back
            # to back and need none
            loader.load(on_server.url, bodies, args.clients, args.warmup, args.max_requests, query)
            with cpu_seconds(on_server.proc.pid, busiest=cores) as cpu:
                on_runs.append(loader.load(on_server.url, bodies, args.clients, window, args.max_requests, query))
            cpu = {**cpu, "load_generator": on_runs[-1]["cpu_s"], "load_wall": on_runs[-1]["elapsed"]}
            cpu_on = {k: cpu_on.get(k, 0.0) + v for k, v in cpu.items()}
            loader.load(off_server.url, bodies, args.clients, args.warmup, args.max_requests, query)
            off_runs.append(loader.load(off_server.url, bodies, args.clients, window, args.max_requests, query))
            rate_on = len(on_runs[-1]["latencies"]) / on_runs[-1]["elapsed"]
            rate_off = len(off_runs[-1]["latencies"]) / off_runs[-1]["elapsed"]
            best = max(done / seconds, donep / secondsp, done1 / seconds1, donej / secondsj)
            round_ratios.append(max(rate_on, rate_off) / best)
            print(f"round {r + 1}/{args.rounds}: in-process {done / seconds:.2f} ({cores} workers "
                  f"{donep / secondsp:.2f}, one by one {done1 / seconds1:.2f}, from JPEG {donej / secondsj:.2f}), "
                  f"HTTP batching on {rate_on:.2f}, off {rate_off:.2f} images/s", flush=True)  # fmt: skip
        base, single, par = base_done / base_s, single_done / single_s, par_done / par_s
        figures["in_process_from_jpeg_workers_images_per_s"] = jpeg_done / jpeg_s
        figures["in_process_one_by_one_images_per_s"] = single
        figures["in_process_extract_batch_workers_images_per_s"] = par
        figures["in_process_workers"] = cores
        figures["in_process_extract_batch_workers_ms_cpu_per_image"] = par_cpu / par_done * 1e3
        on, off = summary(on_runs, args.clients), summary(off_runs, args.clients)
        figures["in_process_extract_batch_images_per_s"] = base
        figures["http_batching_on"] = {**on, "mean_batch_size": batch_histogram(on_server.url)}
        figures["http_batching_off"] = off
        served = sum(len(run["latencies"]) for run in on_runs)
        # server CPU seconds per served image: its CPU over the measured walls, scaled to the load's wall
        ms_per_image = cpu_on["load_wall"] / cpu_on["wall"] / served * 1e3
        figures["http_batching_on_cpu"] = {
            "cores_server": cpu_on["server"] / cpu_on["wall"],
            "cores_load_generator": cpu_on["load_generator"] / cpu_on["load_wall"],
            "cores_idle_machine": cpu_on["idle"] / cpu_on["wall"],
            "ms_per_image_server": cpu_on["server"] * ms_per_image,
            # the inference workers (one thread per core, the busiest) and everything else: decoding, HTTP, encoding
            "ms_per_image_server_inference_threads": cpu_on["server_busiest"] * ms_per_image,
            "ms_per_image_server_other_threads": (cpu_on["server"] - cpu_on["server_busiest"]) * ms_per_image,
            "ms_per_image_load_generator": cpu_on["load_generator"] / served * 1e3,
        }
        print(f"in-process extract_batch(batch_size={args.max_batch_size}): {base:.2f} images/s")
        print(f"in-process extract_batch({args.max_batch_size} images, 1 per call, {cores} workers x 1 thread): "
              f"{par:.2f} images/s")  # fmt: skip
        print(f"in-process extract_batch(batch_size=1): {single:.2f} images/s")
        print(f"in-process from the same JPEGs ({cores} workers x (decode + extract), 1 thread each): "
              f"{figures['in_process_from_jpeg_workers_images_per_s']:.2f} images/s")  # fmt: skip
        print(f"HTTP {args.clients} clients, batching on : {json.dumps(figures['http_batching_on'])}")
        print(f"HTTP {args.clients} clients, batching off: {json.dumps(off)}", flush=True)
        print(f"HTTP {args.clients} clients, batching on, CPU: {json.dumps(figures['http_batching_on_cpu'])}")
        c, own = figures["http_batching_on_cpu"], figures["in_process_extract_batch_workers_ms_cpu_per_image"]
        print(
            f"CPU per image: in-process {cores} workers {own:.1f} ms; server {c['ms_per_image_server']:.1f} ms = "
            f"inference workers {c['ms_per_image_server_inference_threads']:.1f} + other threads "
            f"{c['ms_per_image_server_other_threads']:.1f}"
        )
        figures["latency"] = {str(args.clients): on}
        for clients in (1, 4):
            res = summary([loader.load(on_server.url, bodies, clients, window, args.max_requests, query)], clients)
            figures["latency"][str(clients)] = res
            print(f"latency {clients:>2} clients: {json.dumps(res)}", flush=True)
        figures["payload_bytes_per_image"] = payload_bytes(on_server.url, bodies[0])
    del model

    modes = {
        "extract_batch": base,
        "one_by_one": single,
        "extract_batch_workers": par,
        "from_jpeg_workers": figures["in_process_from_jpeg_workers_images_per_s"],
    }
    figures["best_in_process_mode"] = max(modes, key=modes.get)
    figures["ratio_http_vs_in_process"] = on["images_per_s"] / base
    figures["ratio_http_vs_best_in_process"] = max(on["images_per_s"], off["images_per_s"]) / max(modes.values())
    figures["ratio_http_vs_best_in_process_per_round"] = round_ratios
    figures["ratio_http_vs_best_in_process_median_round"] = float(np.median(round_ratios))
    figures["ratio_batching_on_vs_off"] = on["images_per_s"] / max(off["images_per_s"], 1e-9)
    figures["load_average_end"] = os.getloadavg()[0]
    print()
    print(f"HTTP / in-process extract_batch : {figures['ratio_http_vs_in_process']:.2f}")
    print(f"best HTTP / best in-process     : {figures['ratio_http_vs_best_in_process']:.2f}  (any in-process mode; "
          f"the best: {figures['best_in_process_mode']})")  # fmt: skip
    rounds, median = " ".join(f"{r:.2f}" for r in round_ratios), figures["ratio_http_vs_best_in_process_median_round"]
    print(f"  per round                     : {rounds}  (median {median:.2f})")
    print(f"batching on / max_batch_size=1  : {figures['ratio_batching_on_vs_off']:.2f}")
    print("latency ms (batching on):")
    for clients in ("1", "4", str(args.clients)):
        r = figures["latency"][clients]
        line = f"p50 {r['p50']:.1f}  p95 {r['p95']:.1f}  p99 {r['p99']:.1f}  ({r['images_per_s']:.2f} images/s)"
        print(f"  {clients:>2} clients: {line}")
    print("response bytes per image:", json.dumps(figures["payload_bytes_per_image"]))
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
