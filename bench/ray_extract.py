"""Images/s of the Ray engine (``glfeat_client.ray_extract``) against ``extract_many``, in one run on this machine.

Takes ``--images`` Strecha photographs (1024 x 683; the list repeats when more are asked for, under new names),
extracts them with ``--resize`` and ``--max-keypoints``, the shipped weights and ``--precision`` (float32 unless told;
the service's too), and prints one row per way:

* ``extract_many``: ``GLFeatClient.extract_many`` against a local service (``python -m glfeat_service`` on
  127.0.0.1, its default settings but the precision; on the GPU with ``--gpus-per-actor``, else the CPU), started
  and warmed up before the clock starts;
* ``ray in-process xN``: ``extract_with_ray`` with N actors that each load the model: CPU actors with one torch
  thread each, or with ``--gpus-per-actor`` (1, or 0.5 for two actors per GPU) GPU actors;
* ``ray service xN``: ``extract_with_ray`` with N actors holding clients of the same local service.

``images/s`` is the end-to-end rate (a Ray run includes starting its actors and loading the model); ``steady`` is
the rate once every actor has written its first shard (the later shards' images over the time from then to the last
shard), the figure that sizing uses. Ratios are against ``extract_many``. ``merge/s`` is the rate of
``merge_shards`` over the run's shards, timed again on its own. Bounded: ``--images`` per way, a local Ray cluster of
``--cpus`` CPUs, nothing but loopback.

    .venv/bin/python bench/ray_extract.py
    .venv/bin/python bench/ray_extract.py --images 24 --resize 1600 --shard-size 4 --json ray.json
    .venv/bin/python bench/ray_extract.py --gpus-per-actor 0.5 --actors 1 2 --precision float16 --no-service-mode
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from local_service import local_service  # noqa: E402
from shared_paths import add_path_flags  # noqa: E402

from glfeat_client import ExtractOptions, GLFeatClient  # noqa: E402
from glfeat_client.ray_extract import (  # noqa: E402
    InProcess,
    Service,
    ShardSet,
    default_shard_dir,
    extract_with_ray,
    merge_shards,
)


def image_folder(data: Path, count: int, folder: Path) -> Path:
    """``count`` Strecha images (repeated under new names when the scenes hold fewer) linked into ``folder``."""
    photos = sorted((data / "posed" / "strecha").glob("*/images/*.jpg"))
    if not photos:
        raise SystemExit(f"no Strecha images under {data / 'posed' / 'strecha'} (set --data or GLFEAT_DATA)")
    for i in range(count):
        source = photos[i % len(photos)]
        os.symlink(source, folder / f"{i:05d}-{source.parent.parent.name}-{source.name}")
    return folder


def steady_rate(shard_dir: Path, shard_size: int, actors: int) -> float | None:
    """Images/s once every actor has written its first shard: the shards after the ``actors``-th over the time from
    it to the last (None without such shards)."""
    times = sorted(p.stat().st_mtime for p in ShardSet(shard_dir).files())
    if len(times) <= actors or times[-1] <= times[actors - 1]:
        return None
    return (len(times) - actors) * shard_size / (times[-1] - times[actors - 1])


def timed_ray(images: Path, work: Path, label: str, options: ExtractOptions, mode, actors: int, shard_size: int):
    out = work / f"{label.replace(' ', '-')}.h5"
    start = time.perf_counter()
    report = extract_with_ray(images, out, options, mode=mode, actors=actors, shard_size=shard_size,
                              progress=False, keep_shards=True)  # fmt: skip
    seconds = time.perf_counter() - start
    assert report.complete and not report.skipped, report
    steady = steady_rate(default_shard_dir(out), shard_size, actors)
    start = time.perf_counter()
    merged = merge_shards(default_shard_dir(out), work / "merged.h5", options)
    merge_rate = len(merged) / (time.perf_counter() - start)
    (work / "merged.h5").unlink()
    return {"way": label, "images": len(report.written), "seconds": seconds, "steady": steady, "merge": merge_rate}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--images", type=int, default=16, help="images per way (default 16)")
    ap.add_argument("--resize", type=int, default=1024, help="long edge before the network (default 1024)")
    ap.add_argument("--max-keypoints", type=int, default=5000, help="(default 5000, the product default)")
    ap.add_argument("--shard-size", type=int, default=4, help="images per shard (default 4)")
    ap.add_argument("--actors", type=int, nargs="+", default=[1, 2], help="actor counts to run (default 1 2)")
    ap.add_argument("--cpus", type=int, default=os.cpu_count() or 2, help="CPUs of the local Ray cluster")
    ap.add_argument("--gpus-per-actor", type=float, default=0.0, help="in-process GPU actors (default 0: CPU)")
    ap.add_argument("--precision", default="float32", help="compute precision, service included (default float32)")
    ap.add_argument("--no-service-mode", dest="service_mode", action="store_false", help="skip the service mode")
    ap.add_argument("--json", type=Path, help="also write the rows here")
    add_path_flags(ap)
    args = ap.parse_args()

    import ray

    options = ExtractOptions(resize=args.resize, max_keypoints=args.max_keypoints)
    rows = []
    with tempfile.TemporaryDirectory(prefix="glfeat-ray-bench-") as tmp:
        work = Path(tmp)
        (work / "images").mkdir()
        images = image_folder(args.data, args.images, work / "images")
        device = "cuda" if args.gpus_per_actor > 0 else "cpu"
        env = {"GLFEAT_LOG_LEVEL": "warning", "GLFEAT_DEVICE": device, "GLFEAT_PRECISION": args.precision}
        with local_service(env=env) as service:
            with GLFeatClient(service.url) as client:
                start = time.perf_counter()
                report = client.extract_many(images, work / "extract_many.h5", options, progress=False)
                seconds = time.perf_counter() - start
            assert report.complete, report
            rows.append({"way": "extract_many", "images": len(report.written), "seconds": seconds})
            ray.init(address="local", num_cpus=args.cpus, include_dashboard=False, logging_level="WARNING")
            logging.getLogger("ray.data").setLevel(logging.WARNING)  # one line per dataset run otherwise
            try:
                for n in args.actors:
                    mode = InProcess(precision=args.precision, gpus=args.gpus_per_actor, cpus=1)
                    rows.append(timed_ray(images, work, f"ray in-process x{n}", options, mode, n, args.shard_size))
                if args.service_mode:
                    for n in args.actors:
                        mode = Service([service.url])
                        rows.append(timed_ray(images, work, f"ray service x{n}", options, mode, n, args.shard_size))
            finally:
                ray.shutdown()
    base = rows[0]["images"] / rows[0]["seconds"]
    print(f"{args.images} images, resize {args.resize}, max_keypoints {args.max_keypoints}, "
          f"shard size {args.shard_size}, {args.cpus} CPUs, {os.cpu_count()} cores")  # fmt: skip
    print(f"{'way':<22} {'seconds':>8} {'images/s':>9} {'steady':>8} {'ratio':>6} {'merge/s':>8}")
    for row in rows:
        rate = row["images"] / row["seconds"]
        row.update(images_per_s=rate, ratio=rate / base)
        steady = f"{row['steady']:.3f}" if row.get("steady") else "-"
        merge = f"{row['merge']:.1f}" if row.get("merge") else "-"
        print(f"{row['way']:<22} {row['seconds']:>8.1f} {rate:>9.3f} {steady:>8} {rate / base:>6.2f} {merge:>8}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
