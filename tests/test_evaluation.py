"""Benchmark metrics on hand-computed cases, the harnesses on synthetic and real data, and the command line."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import glfeat
from glfeat.evaluation import (
    METHODS,
    build_extractor,
    build_extractors,
    corner_error,
    estimate_relative_pose,
    evaluate_hpatches,
    evaluate_pair,
    evaluate_pose,
    format_hpatches_table,
    format_pose_table,
    match_errors,
    matching_score,
    mma_curve,
    pose_auc,
    read_camera,
    relative_pose,
    repeatability,
    rotation_error,
    translation_error,
)
from glfeat.evaluation.pose import Camera
from glfeat.features import Features
from tests.data_paths import alike_n_path, data_root

torch.set_num_threads(1)
cv2.setNumThreads(1)

HOMOGRAPHY = data_root() / "homography"
STRECHA = data_root() / "posed" / "strecha"
ALIKE_N = alike_n_path()
PROJECT = Path(__file__).resolve().parents[1]


def need(path: Path, what: str) -> None:
    if not path.exists():
        pytest.skip(f"{what} not found at {path} (set GLFEAT_DATA / GLFEAT_SHARED_WEIGHTS)")


def feats(kpts, size=(100, 100)):
    kpts = np.asarray(kpts, np.float32).reshape(-1, 2)
    return Features(kpts, np.ones(len(kpts), np.float32), np.eye(len(kpts), 8, dtype=np.float32), size)


def translation(dx, dy):
    return np.array([[1.0, 0, dx], [0, 1, dy], [0, 0, 1]])


GRID = np.array([[x, y] for x in range(10, 100, 20) for y in range(10, 100, 20)], np.float64)  # 25 points


# ------------------------------------------------------------------------------------------ homography metrics
def test_identity_homography_gives_perfect_scores():
    f = feats(GRID)
    matches = np.stack([np.arange(25)] * 2, axis=1)
    rec = evaluate_pair(f, f, matches, np.eye(3), threshold=3)
    assert rec["rep"] == 1.0 and rec["ms"] == 1.0
    assert rec["mma"] == [1.0] * 10
    assert rec["corner_error"] == pytest.approx(0.0, abs=1e-9)


def test_repeatability_hand_computed_with_visibility():
    # image 0 -> image 1 is a shift of +10 px in x (both 100 x 100).
    k0 = np.array([[1.0, 50], [50, 50], [99, 50]])  # warps to 11, 60, 109 (the last leaves image 1)
    k1 = np.array([[11.0, 50], [60.5, 50], [5, 50], [80, 20]])  # back-warps to 1, 50.5, -5 (outside), 70 (inside)
    r = repeatability(k0, k1, translation(10, 0), (100, 100), (100, 100), threshold=1.0)
    assert (r["visible0"], r["visible1"]) == (2, 3)
    assert (r["repeated0"], r["repeated1"]) == (2, 2)  # (80, 20) has no partner
    assert r["rep"] == pytest.approx(4 / 5)
    tight = repeatability(k0, k1, translation(10, 0), (100, 100), (100, 100), threshold=0.25)
    assert tight["rep"] == pytest.approx(2 / 5)  # the 0.5 px offset pair is no longer repeated
    # image 1 only 70 px wide: (60.5, 50) is still inside, but (80, 20) and the warp of (99, 50) are not;
    # visibility of image-0 points is tested against image 1's size and vice versa
    narrow = repeatability(k0, k1, translation(10, 0), (100, 100), (70, 100), threshold=1.0)
    assert (narrow["visible0"], narrow["visible1"]) == (2, 3)
    k0b = np.array([[1.0, 50], [50, 50], [65, 50]])  # the last warps to 75: outside a 70 px wide image 1
    narrow = repeatability(k0b, k1[:3], translation(10, 0), (100, 100), (70, 100), threshold=1.0)
    assert (narrow["visible0"], narrow["visible1"], narrow["rep"]) == (2, 2, 1.0)


def test_shifted_keypoints_give_known_mma_and_ms():
    # matched keypoints are displaced by 0.5 px (first 10), 2.5 px (next 10) and 6 px (last 5) in image 1
    k0 = GRID
    shift = np.r_[np.full(10, 0.5), np.full(10, 2.5), np.full(5, 6.0)]
    k1 = k0 + np.c_[shift, np.zeros(25)]
    matches = np.stack([np.arange(25)] * 2, axis=1)
    errors = match_errors(k0, k1, matches, np.eye(3))
    np.testing.assert_allclose(errors, shift)
    curve = mma_curve(errors, range(1, 11))
    np.testing.assert_allclose(curve, [10 / 25, 10 / 25, 20 / 25, 20 / 25, 20 / 25, 1, 1, 1, 1, 1])
    assert matching_score(k0, k1, matches, np.eye(3), (100, 100), (100, 100), threshold=3) == pytest.approx(20 / 25)
    # half the matches wrong (rolled) -> only the first 10 x 0.5 px ones remain correct at 1 px
    wrong = np.stack([np.arange(25), np.roll(np.arange(25), 1)], axis=1)
    wrong[:10] = matches[:10]
    assert matching_score(k0, k1, wrong, np.eye(3), (100, 100), (100, 100), threshold=1) == pytest.approx(10 / 25)
    assert mma_curve(np.zeros(0), [1, 3]) == [0.0, 0.0]


def test_matching_score_counts_only_shared_view():
    k0 = np.array([[10.0, 10], [50, 50], [95, 50]])  # (95, 50) + 10 leaves image 1
    k1 = k0 + np.array([10.0, 0])
    matches = np.array([[0, 0], [1, 1]])
    ms = matching_score(k0, k1, matches, translation(10, 0), (100, 100), (100, 100), threshold=1)
    # image 0: 2 correct / 2 visible; image 1: k1 back-warps to 10, 50, 95 -> all 3 visible: 2 / 3
    assert ms == pytest.approx(0.5 * (1 + 2 / 3))


def test_corner_error():
    size = (640, 480)
    assert corner_error(translation(3, 4), np.eye(3), size) == pytest.approx(5.0)
    assert corner_error(None, np.eye(3), size) == math.inf
    # a scale of 2 about the origin moves the corners (0,0), (639,0), (0,479), (639,479) by 0, 639, 479, |(639,479)|
    scale = np.diag([2.0, 2.0, 1.0])
    expected = (0 + 639 + 479 + math.hypot(639, 479)) / 4
    assert corner_error(scale, np.eye(3), size) == pytest.approx(expected)
    # symmetric in the sense that the estimate is compared in image k's pixels
    assert corner_error(np.eye(3), translation(-3, -4), size) == pytest.approx(5.0)


# -------------------------------------------------------------------------------------------- pose metrics
def test_pose_auc_known_values():
    assert pose_auc([2.0, 4.0], [5, 10]) == pytest.approx([3 / 5, 8 / 10])
    assert pose_auc([2.0, 4.0, math.inf], [5]) == pytest.approx([2 / 5])  # a failure is never recalled
    assert pose_auc([0.0, 0.0], [5, 10, 20]) == pytest.approx([1.0, 1.0, 1.0])
    assert pose_auc([30.0, 50.0], [5, 10, 20]) == pytest.approx([0.0, 0.0, 0.0])
    assert pose_auc([], [5]) == [0.0]
    # one error exactly at the threshold: recall ramps 0 -> 1 over [0, t] => AUC 1/2
    assert pose_auc([10.0], [10]) == pytest.approx([0.5])


def rot(axis, deg):
    v = np.zeros(3)
    v["xyz".index(axis)] = np.radians(deg)
    return cv2.Rodrigues(v)[0]


def test_rotation_and_translation_errors():
    assert rotation_error(rot("z", 10), np.eye(3)) == pytest.approx(10.0)
    assert rotation_error(rot("x", 3) @ rot("y", 4), rot("x", 3) @ rot("y", 4)) == pytest.approx(0.0, abs=1e-5)
    assert translation_error(np.array([1.0, 0, 0]), np.array([-2.0, 0, 0])) == pytest.approx(0.0)  # sign-agnostic
    assert translation_error(np.array([1.0, 0, 0]), np.array([0, 3.0, 0])) == pytest.approx(90.0)
    assert translation_error(np.array([1.0, 1.0, 0]), np.array([1.0, 0, 0])) == pytest.approx(45.0)


def synthetic_cameras():
    K = np.array([[900.0, 0, 511.5], [0, 900, 341.5], [0, 0, 1]])
    cam0 = Camera(K, rot("y", 5) @ rot("x", -2), np.array([0.2, -0.1, 0.0]), (1024, 684))
    cam1 = Camera(K * [[1.02], [1.02], [1]], rot("y", -10) @ rot("z", 3), np.array([2.5, 0.1, 0.5]), (1024, 684))
    return cam0, cam1


def project(cam: Camera, X):
    xc = (X - cam.C) @ cam.R  # = R^T (X - C) row by row
    x = xc @ cam.K.T
    return x[:, :2] / x[:, 2:], xc


@pytest.mark.parametrize("estimator", ["ransac", "magsac"])
def test_relative_pose_convention_and_recovery(estimator):
    rng = np.random.default_rng(0)
    cam0, cam1 = synthetic_cameras()
    X = np.c_[rng.uniform(-3, 3, 500), rng.uniform(-2, 2, 500), rng.uniform(6, 12, 500)]
    x0, xc0 = project(cam0, X)
    x1, xc1 = project(cam1, X)
    R_gt, t_gt = relative_pose(cam0, cam1)
    np.testing.assert_allclose(xc0 @ R_gt.T + t_gt, xc1, atol=1e-9)  # X1 = R X0 + t

    outliers = rng.uniform(0, 1000, size=(100, 2))  # 20 % outliers
    exact = x1.copy()
    exact[:100] = outliers
    R, t, inliers = estimate_relative_pose(x0, exact, cam0.K, cam1.K, threshold=1.0, estimator=estimator)
    assert rotation_error(R, R_gt) < 0.01 and translation_error(t, t_gt) < 0.01
    assert inliers[100:].all() and not inliers[:100].any()
    assert np.linalg.norm(t) == pytest.approx(1.0)

    noisy = x1 + rng.normal(scale=0.3, size=x1.shape)
    noisy[:100] = outliers
    R, t, inliers = estimate_relative_pose(x0, noisy, cam0.K, cam1.K, threshold=1.0, estimator=estimator)
    assert rotation_error(R, R_gt) < 1.0 and translation_error(t, t_gt) < 1.0
    assert inliers[100:].mean() > 0.9 and not inliers[:100].any()
    assert estimate_relative_pose(x0[:4], x1[:4], cam0.K, cam1.K) is None


def test_read_camera(tmp_path):
    text = "900 0 511.5\n0 901 341.5\n0 0 1\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n1 2 3\n1024 683\n"
    (tmp_path / "a.camera").write_text(text)
    cam = read_camera(tmp_path / "a.camera")
    assert cam.K[1, 1] == 901 and cam.size == (1024, 683)
    np.testing.assert_array_equal(cam.C, [1, 2, 3])
    (tmp_path / "b.camera").write_text(text.replace("0 0 0\n", "0.1 0 0\n"))
    with pytest.raises(ValueError, match="distortion"):
        read_camera(tmp_path / "b.camera")


# ------------------------------------------------------------------------------------------------ harnesses
def make_sequence(folder: Path, seed: int = 0, bad: bool = False) -> None:
    """A synthetic HPatches-style sequence: a textured image and five known homographic warps of it."""
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.integers(0, 256, (240, 320), dtype=np.uint8), (0, 0), 2.0)
    base = cv2.normalize(base, None, 0, 255, cv2.NORM_MINMAX)
    folder.mkdir(parents=True)
    cv2.imwrite(str(folder / "1.png"), base)
    for k in range(2, 7):
        a = 0.03 * (k - 1)
        h = np.array([[1 + a, 0.02 * k, 5.0 * k], [-0.01 * k, 1 - a / 2, 3.0], [1e-5 * k, 0, 1]])
        cv2.imwrite(str(folder / f"{k}.png"), cv2.warpPerspective(base, h, (320, 240)))
        np.savetxt(folder / f"H_1_{k}", h)
    if bad:
        (folder / "6.png").unlink()


def test_hpatches_harness_on_synthetic_sequences(tmp_path):
    make_sequence(tmp_path / "s_one", seed=1)
    make_sequence(tmp_path / "t_two", seed=2)
    (tmp_path / "not_a_sequence").mkdir()
    extractors = build_extractors(["sift", "orb"], max_keypoints=800)
    res = evaluate_hpatches(tmp_path, extractors, threshold=3, max_keypoints=800)
    assert res["settings"]["sequences"] == ["s_one", "t_two"]
    for name in ("sift", "orb"):
        m = res["methods"][name]
        assert set(m["by_prefix"]) == {"s", "t"} and set(m["by_sequence"]) == {"s_one", "t_two"}
        assert m["overall"]["pairs"] == 10 and m["overall"]["images"] == 12
        assert len(m["pairs"]) == 10 and m["pairs"][0]["pair"] == [1, 2]
        assert 0 < m["overall"]["NF"] <= 800
        # exact synthetic warps: most matches are right and homographies are found
        assert m["overall"]["MMA"]["3"] > 0.6, name
        assert m["overall"]["MHA"]["3"] >= 0.8, name
        assert m["overall"]["Rep"] > 0.4, name
        assert m["overall"]["MMA@t"] == m["overall"]["MMA"]["3"]
        mma = [m["overall"]["MMA"][str(t)] for t in range(1, 11)]
        assert mma == sorted(mma)  # a curve over thresholds never decreases
    table = format_hpatches_table(res)
    assert "MMA@3" in table and "s_one" in table and "orb" in table
    # the harness also accepts a single sequence folder and plain callables
    single = evaluate_hpatches(tmp_path / "s_one", {"plain": extractors["sift"].fn})
    assert single["methods"]["plain"]["overall"]["pairs"] == 5


def test_hpatches_harness_rejects_bad_input(tmp_path):
    make_sequence(tmp_path / "x_broken", bad=True)
    sift = {"sift": build_extractor("sift", max_keypoints=100)}
    with pytest.raises(ValueError, match="image 6 is missing"):
        evaluate_hpatches(tmp_path, sift)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no HPatches sequences"):
        evaluate_hpatches(tmp_path / "empty", sift)
    with pytest.raises(ValueError, match="not a folder"):
        evaluate_hpatches(tmp_path / "missing", sift)
    with pytest.raises(ValueError, match="available"):
        evaluate_hpatches(tmp_path, sift, sequences=["v_nothere"])
    with pytest.raises(ValueError, match="choose from"):
        build_extractor("surf")
    with pytest.raises(ValueError, match="homography method"):
        evaluate_hpatches(tmp_path, sift, homography_method="lmeds")


def test_method_registry():
    assert {"glfeat", "alike-n", "sift", "rootsift", "orb"} <= set(METHODS)
    image = cv2.cvtColor(cv2.GaussianBlur(np.random.default_rng(3).integers(0, 256, (200, 260, 3), np.uint8),
                                          (0, 0), 1.5), cv2.COLOR_BGR2RGB)  # fmt: skip
    for name in ("sift", "rootsift", "orb"):
        ex = build_extractor(name, max_keypoints=300)
        f = ex(image)
        assert 0 < len(f) <= 300 and f.keypoints.dtype == np.float32 and f.image_size == (260, 200)
        assert (np.diff(f.scores) <= 0).all()  # best first
        if name == "orb":
            assert ex.descriptor_kind == "binary" and f.descriptors.dtype == np.uint8
        else:
            np.testing.assert_allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, atol=1e-5)
        half = build_extractor(name, max_keypoints=300, resize=130)(image)
        assert half.keypoints[:, 0].max() > 150  # still in original pixels


def test_multi_scale_methods_extract_at_their_presets_scales():
    need(ALIKE_N, "ALIKE-N weights")
    image = cv2.GaussianBlur(np.random.default_rng(4).integers(0, 256, (160, 224, 3), np.uint8), (0, 0), 1.5)
    model = glfeat.GLFeat.from_pretrained(ALIKE_N, device="cpu")
    for name, preset in (("alike-n-ms5", "glfeat-ms5-n5000"),):
        got = build_extractor(name, max_keypoints=400, device="cpu", alike_weights=ALIKE_N)(image)
        want = model.extract(image, max_keypoints=400, scales=glfeat.preset(preset).scales).numpy()
        np.testing.assert_allclose(got.keypoints, want.keypoints, atol=1e-5)
        np.testing.assert_allclose(got.descriptors, want.descriptors, atol=1e-5)
    assert {"glfeat-ms3", "glfeat-ms5", "glfeat-ms7", "alike-n-ms7"} <= set(METHODS)


def test_hpatches_real_sequence_sift_and_alike_n():
    need(HOMOGRAPHY / "b_bikes", "HPatches-layout data")
    need(ALIKE_N, "ALIKE-N weights")
    extractors = build_extractors(["sift", "alike-n"], max_keypoints=1000, device="cpu", alike_weights=ALIKE_N)
    res = evaluate_hpatches(HOMOGRAPHY, extractors, threshold=3, sequences=["b_bikes"])
    for name in ("sift", "alike-n"):
        o = res["methods"][name]["overall"]
        assert o["pairs"] == 5 and 100 < o["NF"] <= 1000
        assert 0.2 < o["Rep"] <= 1 and 0.1 < o["MS"] <= 1
        assert o["MMA"]["3"] > 0.4 and o["MHA"]["5"] >= 0.6, (name, o)
        first = res["methods"][name]["pairs"][0]
        assert first["pair"] == [1, 2] and first["mma"][2] > 0.6  # the mildest blur


def test_pose_real_scene_sift():
    need(STRECHA / "Herz-Jesus-P8", "Strecha scenes")
    res = evaluate_pose(STRECHA, ["Herz-Jesus-P8"], {"sift": build_extractor("sift", max_keypoints=1000)}, max_gap=1)
    o = res["methods"]["sift"]["overall"]
    assert o["pairs"] == 7 and o["failures"] == 0
    assert o["AUC"]["20"] > 0.6 and o["median_pose_error"] < 5
    assert [p["pair"] for p in res["methods"]["sift"]["pairs"]][:2] == [
        ["0000.jpg", "0001.jpg"],
        ["0001.jpg", "0002.jpg"],
    ]
    assert "AUC@10" in format_pose_table(res)


# ---------------------------------------------------------------------------------------------- command line
def run_cli(*args, env=None):
    return subprocess.run(
        [sys.executable, "-m", "glfeat.evaluation", *args],
        capture_output=True,
        text=True,
        cwd=PROJECT,
        timeout=300,
        env=env,
    )


def test_cli_hpatches_writes_json(tmp_path):
    make_sequence(tmp_path / "data" / "v_synth", seed=4)
    out = tmp_path / "res.json"
    proc = run_cli(
        "hpatches", "--root", str(tmp_path / "data"), "--methods", "sift,orb", "--max-keypoints", "300",
        "--threads", "1", "--json", str(out), "--quiet",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "MMA@3" in proc.stdout and "v_synth" in proc.stdout
    res = json.loads(out.read_text())  # strict JSON: no Infinity / NaN
    assert set(res["methods"]) == {"sift", "orb"}
    assert res["settings"]["max_keypoints"] == 300 and res["settings"]["threshold"] == 3.0
    assert res["methods"]["sift"]["overall"]["pairs"] == 5


def test_cli_pose_writes_json(tmp_path):
    need(STRECHA / "Herz-Jesus-P8", "Strecha scenes")
    out = tmp_path / "pose.json"
    proc = run_cli(
        "pose", "--root", str(STRECHA), "--scenes", "Herz-Jesus-P8", "--methods", "orb", "--max-keypoints", "500",
        "--max-gap", "1", "--threads", "1", "--json", str(out), "--quiet",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    res = json.loads(out.read_text())
    assert res["methods"]["orb"]["overall"]["pairs"] == 7
    assert set(res["methods"]["orb"]["overall"]["AUC"]) == {"5", "10", "20"}


def test_cli_rejects_unknown_method_and_missing_root(tmp_path):
    proc = run_cli("hpatches", "--methods", "sift,surf", "--root", str(tmp_path))
    assert proc.returncode == 2 and "surf" in proc.stderr and "rootsift" in proc.stderr
    proc = run_cli("hpatches", "--methods", "sift", "--root", str(tmp_path / "nowhere"), "--quiet")
    assert proc.returncode == 2 and "not a folder" in proc.stderr


def test_cli_names_the_flag_and_variable_of_a_missing_path(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("GLFEAT_DATA", "GLFEAT_SHARED_WEIGHTS")}
    proc = run_cli("pose", "--methods", "sift", "--quiet", env=env)
    assert proc.returncode == 2 and "--data" in proc.stderr and "$GLFEAT_DATA" in proc.stderr
    make_sequence(tmp_path / "data" / "v_synth", seed=6)
    proc = run_cli("hpatches", "--root", str(tmp_path / "data"), "--methods", "sift,alike-n", "--quiet", env=env)
    assert proc.returncode == 2 and "--shared-weights" in proc.stderr and "$GLFEAT_SHARED_WEIGHTS" in proc.stderr
    with pytest.raises(glfeat.WeightsNotFoundError, match="alike_weights"):
        build_extractor("alike-n")


def test_cli_glfeat_with_checkpoint_weights(tmp_path):
    need(ALIKE_N, "ALIKE-N weights")
    from glfeat import GLFeat

    ckpt = tmp_path / "ckpt.pth"
    model = GLFeat.from_pretrained(ALIKE_N, device="cpu")
    torch.save(model.checkpoint("alike-as-glfeat"), ckpt)
    make_sequence(tmp_path / "data" / "v_synth", seed=5)
    out = tmp_path / "res.json"
    proc = run_cli(
        "hpatches", "--root", str(tmp_path / "data"), "--methods", "glfeat,alike-n", "--weights", str(ckpt),
        "--shared-weights", str(ALIKE_N.parents[1]), "--max-keypoints", "300", "--device", "cpu", "--threads", "1",
        "--json", str(out), "--quiet",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    res = json.loads(out.read_text())["methods"]
    # the same network under two names gives the same numbers, and it works on exact warps
    assert res["glfeat"]["overall"] == res["alike-n"]["overall"]
    assert res["glfeat"]["overall"]["MMA"]["3"] > 0.5
    proc = run_cli("hpatches", "--root", str(tmp_path / "data"), "--methods", "glfeat", "--weights", "nope.pth")
    assert proc.returncode == 2 and "--weights" in proc.stderr
