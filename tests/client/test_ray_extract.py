"""Batch extraction on Ray Data (``glfeat_client.ray_extract``), on a real local Ray cluster (two CPUs) and real
photographs, downscaled to keep it quick.

The merged ``features.h5`` is compared dataset by dataset, bytes, dtypes and attributes included, with the file the
product's other path writes for the same images and options: in-process mode (float32, one torch thread per actor)
with the library's own ``GLFeat.extract`` written by ``FeaturesWriter`` (the writer of ``extract_many``), service
mode with ``extract_many`` against the same server. Failures are real: a worker process killed with SIGKILL in the
middle of the job, and a ``glfeat-client extract --engine ray`` driver killed with SIGKILL and run again.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import h5py
import httpx
import numpy as np
import pytest
import torch

import glfeat
from glfeat.config import ExtractConfig
from glfeat_client import ExtractOptions, GLFeatClient, wire
from glfeat_client.hloc import FeaturesWriter, list_names
from glfeat_client.ray_extract import (
    InProcess,
    Service,
    ShardMerger,
    ShardSet,
    default_shard_dir,
    extract_with_ray,
    merge_shards,
)

ROOT = Path(__file__).resolve().parents[2]
WAIT_S = 120.0
OPTIONS = ExtractOptions(max_keypoints=512)
FLOAT32 = InProcess(precision="float32")
#: Ray Data's context warns of its own deprecated fields whenever it is copied to a worker
pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning:ray.data.context")
#: a shard file's name: <host>-<pid>-<token>-<batch>.h5
SHARD_NAME = re.compile(r"^.+-(?P<pid>\d+)-[0-9a-f]{8}-\d{6}\.h5$")


# ------------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def ray_cluster():
    """A fresh local Ray cluster of this process (never one already running), two CPUs."""
    ray = pytest.importorskip("ray", reason='the Ray engine needs pip install "glfeat-client[ray]"')
    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level="WARNING")
    ray.data.DataContext.get_current().enable_progress_bars = False
    yield ray
    ray.shutdown()


def image_folder(data: Path, folder: Path, count: int, scale: float) -> Path:
    """``count`` real photographs downscaled by ``scale`` into ``folder`` (JPEG), a quarter of them in ``sub/``."""
    photos = sorted((data / "photos" / "bsds500" / "val").glob("*.jpg"))[:count]
    (folder / "sub").mkdir(parents=True, exist_ok=True)
    for i, path in enumerate(photos):
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if scale != 1:
            image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(folder / ("sub" if i % 4 == 3 else "") / path.name), image, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return folder


@pytest.fixture(scope="module")
def small_dir(data, tmp_path_factory) -> Path:
    """Four photos at 1/3 size (160 x 107)."""
    return image_folder(data, tmp_path_factory.mktemp("small"), 4, 1 / 3)


@pytest.fixture(scope="module")
def job_dir(data, tmp_path_factory) -> Path:
    """Sixteen photos at full size (481 x 321): long enough a job to kill something in its middle."""
    return image_folder(data, tmp_path_factory.mktemp("job"), 16, 1)


def names_in(folder: Path) -> list[str]:
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*.jpg"))


def library_reference(folder: Path, out: Path, options: ExtractOptions) -> Path:
    """What the library gives for each image (``GLFeat.extract``, float32, one thread), in an hloc file written by
    the writer of ``extract_many``."""
    model = glfeat.GLFeat.from_pretrained(device="cpu")
    config = ExtractConfig.from_options(options, precision="float32")
    model_info = {"name": "glfeat", "weights": model.weights_name, "version": glfeat.__version__}
    dtype = np.float16 if options.descriptor_dtype == "float16" else np.float32
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the actors run
    try:
        with FeaturesWriter(out, options=options) as writer:
            for name in names_in(folder):
                rgb = cv2.cvtColor(cv2.imread(str(folder / name), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
                f = model.extract(rgb, config=config).numpy()
                desc = f.descriptors.astype(dtype)
                writer.write(name, wire.ExtractResult(f.keypoints, f.scores, desc, f.image_size, model_info))
    finally:
        torch.set_num_threads(threads)
    return out


@pytest.fixture(scope="module")
def job_reference(job_dir, tmp_path_factory) -> Path:
    return library_reference(job_dir, tmp_path_factory.mktemp("ref") / "features.h5", OPTIONS)


def contents(path: Path) -> dict:
    """Everything in an h5 file: root attributes, and per object its attributes and, for a dataset, dtype, shape
    and bytes."""
    items = {}

    def visit(name, obj):
        entry = {"attrs": dict(obj.attrs)}
        if isinstance(obj, h5py.Dataset):
            entry.update(dtype=obj.dtype.str, shape=obj.shape, data=obj[()].tobytes())
        items[name] = entry

    with h5py.File(path, "r") as f:
        f.visititems(visit)
        return {"attrs": dict(f.attrs), "items": items}


def assert_same_file(got: Path, want: Path) -> None:
    a, b = contents(got), contents(want)
    assert a["attrs"] == b["attrs"]
    assert sorted(a["items"]) == sorted(b["items"])
    for name, entry in b["items"].items():
        assert a["items"][name] == entry, name


def shard_names(folder: Path) -> dict[Path, list[str]]:
    return {path: list_names(path) for path in ShardSet(folder).files()}


def images_processed(url: str) -> float:
    """The server's own count of images run through the network (``glfeat_images_total``)."""
    text = httpx.get(url + "/metrics", timeout=10).text
    return float(re.search(r"^glfeat_images_total (\S+)$", text, re.M).group(1))


# ----------------------------------------------------------------------------------------- without a cluster
def features(seed: int, n: int = 7) -> wire.ExtractResult:
    rng = np.random.default_rng(seed)
    desc = rng.standard_normal((n, 128)).astype(np.float32)
    return wire.ExtractResult(
        keypoints=rng.uniform(0, 100, (n, 2)).astype(np.float32),
        scores=rng.uniform(0, 1, n).astype(np.float32),
        descriptors=desc / np.linalg.norm(desc, axis=1, keepdims=True),
        image_size=(100, 80),
        model={"name": "glfeat", "weights": "test", "version": "0"},
    )


def test_shards_merge_into_the_file_of_one_writer_and_a_killed_workers_temporary_never_counts(tmp_path):
    shards = ShardSet(tmp_path / "f.h5.shards")
    items = {f"im{i}.jpg": features(i) for i in range(4)}
    items["sub/im4.jpg"] = features(4)
    shards.write("w-1-00000000-000000", [(n, items[n]) for n in ("im0.jpg", "sub/im4.jpg")], OPTIONS)
    # the same batch again (a worker killed after its rename, its batch rerun): stored once
    shards.write("w-2-00000000-000000", [(n, items[n]) for n in ("im1.jpg", "sub/im4.jpg")], OPTIONS)
    # a worker killed while writing: a temporary, half there
    partial = shards.folder / ".w-3-00000000-000000.h5.tmp"
    with FeaturesWriter(partial, options=OPTIONS) as writer:
        writer.write("im3.jpg", items["im3.jpg"])
    partial.write_bytes(partial.read_bytes()[:-100])
    assert default_shard_dir(tmp_path / "f.h5") == shards.folder
    with pytest.raises(ValueError, match="options"):
        merge_shards(shards.folder, tmp_path / "other.h5", OPTIONS.replace(max_keypoints=100))
    assert not (tmp_path / "other.h5").exists()

    with FeaturesWriter(tmp_path / "f.h5", options=OPTIONS) as writer:
        writer.write("im2.jpg", items["im2.jpg"])  # merged by an earlier run
        merger = ShardMerger(writer, keep_shards=True)
        assert merger.merge_all(shards) == ["im0.jpg", "sub/im4.jpg", "im1.jpg"]
        assert merger.merge_all(shards) == []  # merging again adds nothing
    with FeaturesWriter(tmp_path / "direct.h5", options=OPTIONS) as writer:
        for name in ("im2.jpg", "im0.jpg", "sub/im4.jpg", "im1.jpg"):
            writer.write(name, items[name])
    assert_same_file(tmp_path / "f.h5", tmp_path / "direct.h5")

    assert merge_shards(shards.folder, tmp_path / "f.h5") == []  # options from the shards; all there
    assert ShardSet(shards.folder).files() == [] and partial.exists()  # merged shards deleted, temporaries kept
    shards.remove_temporary()
    assert not any(shards.folder.iterdir())


def test_the_client_imports_the_ray_engine_without_ray_or_torch():
    code = (
        "import sys, glfeat_client.ray_extract, glfeat_client.cli\n"
        "bad = sorted({'ray', 'torch', 'glfeat'} & set(sys.modules))\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, timeout=60)


def test_modes_refuse_what_they_cannot_do():
    with pytest.raises(ValueError, match="downscale_upload"):
        InProcess().check(ExtractOptions(resize=640, downscale_upload=True))
    with pytest.raises(ValueError, match="at least one server"):
        Service([])
    assert Service("http://a:8000,http://b:8000").urls == ("http://a:8000", "http://b:8000")
    assert "secret" not in repr(Service(["http://a:8000"], api_key="secret"))
    assert InProcess().default_actors({"CPU": 8.0}) == 8
    assert InProcess().default_actors({"CPU": 8.0, "GPU": 2.0}) == 2
    assert InProcess(gpus=0.5).default_actors({"CPU": 8.0, "GPU": 2.0}) == 4


# --------------------------------------------------------------------------------------------- on a cluster
def test_in_process_gives_the_librarys_features_bit_for_bit(ray_cluster, small_dir, tmp_path):
    """Four small images, one CPU actor, two shards merged: the library's file, byte for byte."""
    out = tmp_path / "features.h5"
    report = extract_with_ray(small_dir, out, OPTIONS, mode=FLOAT32, actors=1, shard_size=2, progress=False)
    assert sorted(report.written) == names_in(small_dir) and report.complete
    assert_same_file(out, library_reference(small_dir, tmp_path / "ref.h5", OPTIONS))
    assert not default_shard_dir(out).exists()
    again = extract_with_ray(small_dir, out, OPTIONS, mode=FLOAT32, actors=1, shard_size=2, progress=False)
    assert again.written == [] and sorted(again.skipped) == names_in(small_dir)


@pytest.mark.slow
def test_service_mode_equals_extract_many_and_sends_each_image_once(ray_cluster, url, photo_dir, tmp_path):
    options = ExtractOptions(max_keypoints=1024, descriptor_dtype="float16")
    with GLFeatClient(url) as client:
        client.extract_many(photo_dir, tmp_path / "ref.h5", options, progress=False)
    before = images_processed(url)
    out = tmp_path / "features.h5"
    report = extract_with_ray(photo_dir, out, options, mode=Service([url]), actors=2, shard_size=3, progress=False)
    assert images_processed(url) - before == 12 == len(report.written)
    assert_same_file(out, tmp_path / "ref.h5")


@pytest.mark.slow
def test_a_worker_killed_mid_job_loses_and_duplicates_nothing(ray_cluster, job_dir, job_reference, tmp_path):
    out = tmp_path / "features.h5"
    folder = default_shard_dir(out)
    killed: list[tuple[int, int]] = []  # (pid, shards complete then)

    def kill_the_first_writer() -> None:
        end = time.monotonic() + WAIT_S
        while time.monotonic() < end and not killed:
            files = ShardSet(folder).files()
            if files:
                pid = int(SHARD_NAME.match(files[0].name)["pid"])
                os.kill(pid, signal.SIGKILL)  # a worker of this test's own cluster
                killed.append((pid, len(files)))
            time.sleep(0.005)

    killer = threading.Thread(target=kill_the_first_writer, daemon=True)
    killer.start()
    report = extract_with_ray(job_dir, out, OPTIONS, mode=FLOAT32, actors=2, shard_size=2, progress=False,
                              keep_shards=True)  # fmt: skip
    killer.join(WAIT_S)
    assert killed and killed[0][1] < 8, "the worker was killed before the job's end"
    names = names_in(job_dir)
    assert sorted(report.written) == names and report.complete
    assert_same_file(out, job_reference)
    shards = shard_names(folder)
    assert sorted(set().union(*shards.values())) == names  # each image in some shard...
    pids = {int(SHARD_NAME.match(p.name)["pid"]) for p in shards}
    assert len(pids) >= 2 and killed[0][0] in pids  # ...written before and after the kill


@pytest.mark.slow
def test_a_rerun_after_a_killed_driver_does_only_the_rest(ray_cluster, job_dir, job_reference, tmp_path, cli):
    out = tmp_path / "features.h5"
    folder = default_shard_dir(out)
    address = ray_cluster.get_runtime_context().gcs_address
    with open(tmp_path / "driver.log", "wb") as log:
        driver = subprocess.Popen(
            [*cli.command, "extract", job_dir, "--out", out, "--engine", "ray", "--ray-address", address,
             "--ray-actors", "1", "--ray-shard-size", "2", "--ray-keep-shards", "--precision", "float32",
             "--max-keypoints", "512", "--no-progress"],
            cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
    end = time.monotonic() + WAIT_S
    while not ShardSet(folder).files() and driver.poll() is None and time.monotonic() < end:
        time.sleep(0.005)
    driver.kill()
    driver.wait(WAIT_S)
    files = ShardSet(folder).files()
    assert files, (tmp_path / "driver.log").read_text()[-3000:]
    worker = int(SHARD_NAME.match(files[0].name)["pid"])
    while _alive(worker) and time.monotonic() < end:  # Ray ends the actors of a driver that died
        time.sleep(0.1)
    assert not _alive(worker)
    before = shard_names(folder)
    done = set().union(*before.values())  # the shards are kept: what was merged into `out` is in them too
    names = names_in(job_dir)
    assert 0 < len(done) < len(names)

    report = extract_with_ray(job_dir, out, OPTIONS, mode=FLOAT32, actors=1, shard_size=2, progress=False,
                              keep_shards=True)  # fmt: skip
    assert sorted(report.skipped) == sorted(done)
    assert sorted(report.written) == sorted(set(names) - done)
    new = {p: n for p, n in shard_names(folder).items() if p not in before}
    assert sorted(n for ns in new.values() for n in ns) == sorted(set(names) - done)  # the work done: the rest, once
    assert_same_file(out, job_reference)


@pytest.mark.slow
def test_a_ray_dataset_of_encoded_images_skips_what_is_done(ray_cluster, small_dir, tmp_path):
    names = names_in(small_dir)
    out = tmp_path / "features.h5"
    extract_with_ray([small_dir / n for n in names[:2]], out, OPTIONS, mode=FLOAT32, actors=1, root=small_dir,
                     progress=False)  # fmt: skip
    dataset = ray_cluster.data.read_binary_files([str(small_dir / n) for n in names], include_paths=True)
    report = extract_with_ray(dataset, out, OPTIONS, mode=FLOAT32, actors=1, root=small_dir, progress=False)
    assert sorted(report.skipped) == names[:2] and sorted(report.written) == names[2:]
    assert_same_file(out, library_reference(small_dir, tmp_path / "ref.h5", OPTIONS))


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True
