"""Batch extraction into hloc files: the layout read back with plain h5py, pairs, matches (service and local), and
resumption after a real interruption of the CLI (Ctrl-C and SIGKILL) giving exactly the uninterrupted file."""

from __future__ import annotations

import shutil
import signal
import subprocess
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

import glfeat.match
from glfeat_client import BadRequest, hloc

SMALL = {"max_keypoints": 512}
WAIT_S = 120.0


def read_all(path) -> dict[str, dict[str, np.ndarray]]:
    """Every dataset of an hloc features file, by image name, with plain h5py."""
    out: dict[str, dict[str, np.ndarray]] = {}

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset):
            out.setdefault(obj.parent.name.strip("/"), {})[name.rsplit("/", 1)[1]] = obj[()]

    with h5py.File(path, "r") as f:
        f.visititems(visit)
    return out


@pytest.fixture(scope="module")
def reference_h5(client_module, photo_dir, tmp_path_factory):
    """An uninterrupted run over the photo folder."""
    path = tmp_path_factory.mktemp("ref") / "features.h5"
    report = client_module.extract_many(photo_dir, path, progress=False, **SMALL)
    assert report.complete and len(report.written) == 12
    return path


@pytest.fixture(scope="module")
def client_module(url):
    from glfeat_client import GLFeatClient

    with GLFeatClient(url) as c:
        yield c


def test_folder_to_features_h5_in_hloc_layout(reference_h5, client_module, photo_dir, photos):
    data = read_all(reference_h5)
    names = sorted(p.relative_to(photo_dir).as_posix() for p in photo_dir.rglob("*.jpg"))
    assert sorted(data) == names and any(n.startswith("sub/") for n in names)
    for d in data.values():
        n = d["keypoints"].shape[0]
        assert set(d) == {"keypoints", "descriptors", "scores", "image_size"}
        assert d["keypoints"].shape == (n, 2) and d["keypoints"].dtype == np.float32 and 0 < n <= 512
        assert d["descriptors"].shape == (128, n)  # D x N, as hloc stores them
        assert d["scores"].shape == (n,)
        w, h = d["image_size"]
        assert {int(w), int(h)} == {481, 321}
        assert (d["keypoints"] >= -0.5).all() and (d["keypoints"] <= [w - 0.5, h - 0.5]).all()
    direct = client_module.extract(photo_dir / names[0], **SMALL)
    np.testing.assert_array_equal(data[names[0]]["keypoints"], direct.keypoints)
    np.testing.assert_array_equal(data[names[0]]["descriptors"].T, direct.descriptors)
    assert hloc.list_names(reference_h5) == names
    assert hloc.read_options(reference_h5).max_keypoints == 512
    # a second run finds everything written and sends nothing
    again = client_module.extract_many(photo_dir, reference_h5, progress=False, **SMALL)
    assert again.written == [] and sorted(again.skipped) == names
    with pytest.raises(ValueError, match="options"):
        client_module.extract_many(photo_dir, reference_h5, progress=False, max_keypoints=100)


def test_a_file_from_before_an_option_existed_resumes(client_module, photo_dir, reference_h5, tmp_path):
    """Options added later (here ``scales``) count as unset in a file that predates them; a set one still differs."""
    import json

    path = tmp_path / "old.h5"
    shutil.copy(reference_h5, path)
    with h5py.File(path, "a") as f:
        stored = json.loads(f.attrs[hloc.ATTR_OPTIONS])
        del stored["scales"]
        f.attrs[hloc.ATTR_OPTIONS] = json.dumps(stored, sort_keys=True)
    again = client_module.extract_many(photo_dir, path, progress=False, **SMALL)
    assert again.written == [] and again.skipped
    with pytest.raises(ValueError, match="options"):
        client_module.extract_many(photo_dir, path, progress=False, scales=(1.0, 0.5), **SMALL)


def test_pairs_files(tmp_path):
    names = [f"{i:02d}.jpg" for i in range(6)]
    assert len(hloc.pairs_exhaustive(names)) == 15
    seq = hloc.pairs_sequential(names, window=2)
    assert seq == [("00.jpg", "01.jpg"), ("00.jpg", "02.jpg"), ("01.jpg", "02.jpg"), ("01.jpg", "03.jpg"),
                   ("02.jpg", "03.jpg"), ("02.jpg", "04.jpg"), ("03.jpg", "04.jpg"), ("03.jpg", "05.jpg"),
                   ("04.jpg", "05.jpg")]  # fmt: skip
    path = hloc.write_pairs(tmp_path / "pairs.txt", seq)
    assert path.read_text().splitlines()[0] == "00.jpg 01.jpg"
    assert hloc.read_pairs(path) == seq
    listed = hloc.pairs_from_list([("00.jpg", "01.jpg"), ("01.jpg", "00.jpg"), ("02.jpg", "02.jpg")], names)
    assert listed == [("00.jpg", "01.jpg")]
    with pytest.raises(ValueError, match="without features"):
        hloc.pairs_from_list([("00.jpg", "zz.jpg")], names)


def test_matches_h5_from_the_service_and_locally(reference_h5, client_module, tmp_path):
    names = hloc.list_names(reference_h5)
    pairs = hloc.pairs_sequential(names, window=2)
    service_h5, local_h5 = tmp_path / "service.h5", tmp_path / "local.h5"
    assert hloc.match_pairs(reference_h5, pairs, service_h5, client=client_module, progress=False) == len(pairs)
    assert hloc.match_pairs(reference_h5, pairs, local_h5, progress=False) == len(pairs)
    assert hloc.match_pairs(reference_h5, pairs, local_h5, progress=False) == 0  # resumed: nothing left
    with h5py.File(service_h5, "r") as f:
        a, b = pairs[0]
        group = f[hloc.names_to_pair(a, b)]
        n0 = hloc.read_features(reference_h5, a).keypoints.shape[0]
        assert group["matches0"].shape == (n0,) and group["matching_scores0"].shape == (n0,)
        assert group["matches0"][()].min() >= -1
    agree = total = 0
    for a, b in pairs:
        ms, ss = hloc.read_matches(service_h5, a, b)
        ml, _ = hloc.read_matches(local_h5, a, b)
        fa, fb = hloc.read_features(reference_h5, a), hloc.read_features(reference_h5, b)
        want, _ = glfeat.match.mutual_nn_match(fa.descriptors, fb.descriptors)
        assert len(ms) and (ms[:, 1] < len(fb.keypoints)).all()
        np.testing.assert_allclose(ss, np.sum(fa.descriptors[ms[:, 0]] * fb.descriptors[ms[:, 1]], 1), atol=1e-4)
        agree += len({*map(tuple, ms)} & {*map(tuple, ml)} & {*map(tuple, want)})
        total += max(len(ms), len(ml), len(want))
        rev, _ = hloc.read_matches(local_h5, b, a)
        np.testing.assert_array_equal(rev, ml[:, ::-1])
    assert agree / total > 0.99  # the same rules; float rounding of the similarity may flip near-exact ties


def test_local_mutual_nn_follows_the_library_rules(reference_h5):
    names = hloc.list_names(reference_h5)
    fa, fb = hloc.read_features(reference_h5, names[0]), hloc.read_features(reference_h5, names[1])
    for ratio, floor in ((None, None), (0.9, None), (None, 0.8), (0.95, 0.7)):
        got, _ = hloc.mutual_nn(fa.descriptors, fb.descriptors, ratio, floor)
        want, _ = glfeat.match.mutual_nn_match(fa.descriptors, fb.descriptors, ratio=ratio, min_similarity=floor)
        assert len({*map(tuple, got)} ^ {*map(tuple, want)}) <= 0.01 * len(want) + 1
    empty, es = hloc.mutual_nn(np.zeros((0, 128), np.float32), fb.descriptors)
    assert empty.shape == (0, 2) and es.shape == (0,)


def test_an_image_the_service_rejects_is_reported_and_the_rest_written(client_module, photos, tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for p in photos[:3]:
        shutil.copy(p, folder / p.name)
    (folder / "broken.jpg").write_bytes(photos[0].read_bytes()[:300])  # truncated JPEG
    report = client_module.extract_many(folder, tmp_path / "f.h5", progress=False, **SMALL)
    assert list(report.failed) == ["broken.jpg"] and report.failed["broken.jpg"].startswith("400")
    assert sorted(report.written) == sorted(p.name for p in photos[:3]) and not report.complete
    with pytest.raises(BadRequest):
        client_module.extract_many(folder, tmp_path / "g.h5", progress=False, on_error="raise", **SMALL)


@pytest.fixture(scope="module")
def long_run(client_module, photo_dir, tmp_path_factory) -> tuple[Path, Path, int]:
    """The photo folder four times over (48 images, so that a run is still going well after its third image on a
    fast machine) and an uninterrupted run over it: (folder, features file, images)."""
    folder = tmp_path_factory.mktemp("long")
    for k in range(4):
        shutil.copytree(photo_dir, folder / f"copy{k}")
    path = tmp_path_factory.mktemp("long-ref") / "features.h5"
    report = client_module.extract_many(folder, path, progress=False, **SMALL)
    assert report.complete
    return folder, path, len(report.written)


@pytest.mark.parametrize("how", [signal.SIGINT, signal.SIGKILL], ids=["ctrl-c", "sigkill"])
def test_interrupted_run_resumes_to_the_uninterrupted_result(how, cli, url, long_run, make_proxy, tmp_path):
    """Kill the CLI after it has written a few images (the service behind a proxy that holds every image after the
    third, so that the run is still going however fast the machine): the file stays readable with complete images
    only, and the rerun writes the rest, giving exactly the uninterrupted file."""
    photo_dir, reference_h5, n = long_run
    assert n == 48
    out = tmp_path / "features.h5"
    proxy = make_proxy(url, hold_after=3)
    args = ["extract", photo_dir, "--out", out, "--url", url, "--concurrency", "1", "--max-keypoints", "512", "-v",
            "--no-progress"]  # fmt: skip
    first = [proxy.url if a == url else a for a in args]
    # Ctrl-C as in a terminal, even where the test runner was started with SIGINT ignored (a background job)
    proc = subprocess.Popen([*cli.command, *map(str, first)], stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip
    written = []
    end = time.monotonic() + WAIT_S
    try:
        while len(written) < 3 and time.monotonic() < end:
            line = proc.stderr.readline()
            if not line:
                break  # exited
            if line.startswith("wrote "):
                written.append(line.split(" ", 1)[1].strip())
        assert len(written) == 3, f"the run ended before 3 images were written: {proc.stderr.read()}"
        proc.send_signal(how)
        proxy.release()  # the held request may end: the signal has been sent while it was held
        proc.wait(WAIT_S)
    finally:
        proxy.release()
        if proc.poll() is None:
            proc.kill()
            proc.wait(WAIT_S)
    rest = proc.stderr.read()
    if how == signal.SIGINT:
        assert proc.returncode == 130 and "rerun the same command" in rest
    else:
        assert proc.returncode == -signal.SIGKILL

    partial = read_all(out)
    assert set(written) <= set(partial) and len(partial) < n  # interrupted mid-way, what was reported is there
    assert all(set(d) == {"keypoints", "descriptors", "scores", "image_size"} for d in partial.values())

    again = cli(*args[:-2], "--no-progress")
    assert again.returncode == 0, again.stderr
    assert f"{n - len(partial)} written, {len(partial)} already there" in again.stdout
    got, want = read_all(out), read_all(reference_h5)
    assert sorted(got) == sorted(want)
    for name in want:
        for key in want[name]:
            np.testing.assert_array_equal(got[name][key], want[name][key], err_msg=f"{name}/{key}")
