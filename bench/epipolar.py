"""How well keypoints are placed: the epipolar (Sampson) error of matches against the laser-scan cameras of a Strecha
scene, GLFeat against OpenCV SIFT, in one run.

Every pair of images ``(i, j)`` of the scene is matched: GLFeat at the library defaults with the SfM matcher of
``glfeat-client sfm`` (mutual nearest neighbours, two-way ratio ``glfeat_client.sfm.SFM_RATIO``), SIFT (OpenCV,
``--max-keypoints``) with Lowe's ratio test at 0.8. Each match's Sampson error (pixels; the first-order distance of
the pair of points to the ground-truth epipolar geometry) is computed from the ground-truth fundamental matrix; the
matches under ``--inlier-px`` count as correct. Reported per image distance ``j - i`` (the further apart, the wider
the baseline): correct matches per pair and their median error; and GLFeat's median error by quintile of the
matches' descriptor similarity.

    .venv/bin/python bench/epipolar.py                            # fountain-P11
    .venv/bin/python bench/epipolar.py --scene Herz-Jesus-P8 --json epipolar.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from shared_paths import add_path_flags  # noqa: E402

import glfeat  # noqa: E402
from glfeat.evaluation.pose import load_scene  # noqa: E402
from glfeat.match import mutual_nn_match  # noqa: E402
from glfeat.training.rewards import fundamental_from_cameras  # noqa: E402
from glfeat_client.sfm import SFM_RATIO  # noqa: E402

SIFT_RATIO = 0.8


def sampson_error(f: np.ndarray, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    """First-order geometric error (pixels) of point pairs ``x0`` (N, 2) -> ``x1`` (N, 2) for ``x1^T F x0 = 0``."""
    h0 = np.c_[x0, np.ones(len(x0))]
    h1 = np.c_[x1, np.ones(len(x1))]
    fx0, ftx1 = h0 @ f.T, h1 @ f
    num = np.sum(h1 * fx0, axis=1) ** 2
    return np.sqrt(num / (fx0[:, 0] ** 2 + fx0[:, 1] ** 2 + ftx1[:, 0] ** 2 + ftx1[:, 1] ** 2))


def glfeat_matches(model: glfeat.GLFeat, images: list[np.ndarray], max_keypoints: int):
    feats = [model.extract(img, max_keypoints=max_keypoints) for img in images]
    points = [np.asarray(f.keypoints, np.float64) for f in feats]

    def match(i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        m, sim = mutual_nn_match(feats[i].descriptors, feats[j].descriptors, ratio=SFM_RATIO)
        return np.asarray(m).reshape(-1, 2), np.asarray(sim)

    return points, match


def sift_matches(images: list[np.ndarray], max_keypoints: int):
    sift = cv2.SIFT_create(max_keypoints)
    found = [sift.detectAndCompute(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), None) for img in images]
    points = [np.array([k.pt for k in kps], np.float64).reshape(-1, 2) for kps, _ in found]
    matcher = cv2.BFMatcher(cv2.NORM_L2)

    def match(i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        pairs = matcher.knnMatch(found[i][1], found[j][1], k=2)
        kept = [(a.queryIdx, a.trainIdx) for a, *b in pairs if b and a.distance < SIFT_RATIO * b[0].distance]
        return np.array(kept, np.int64).reshape(-1, 2), np.ones(len(kept))

    return points, match


def errors_by_distance(cameras, points, match, inlier_px: float) -> tuple[dict, list]:
    """``{j - i: [correct matches per pair, median error]}`` and every correct match's ``(similarity, error)``."""
    per_distance: dict[int, list[np.ndarray]] = {}
    scored = []
    n = len(cameras)
    for i in range(n):
        for j in range(i + 1, n):
            m, sim = match(i, j)
            f = fundamental_from_cameras(cameras[i], cameras[j])
            err = sampson_error(f, points[i][m[:, 0]], points[j][m[:, 1]])
            ok = err < inlier_px
            per_distance.setdefault(j - i, []).append(err[ok])
            scored += list(zip(sim[ok].tolist(), err[ok].tolist(), strict=True))
    table = {
        d: [sum(map(len, errs)) / len(errs), float(np.median(np.concatenate(errs)))]
        for d, errs in sorted(per_distance.items())
        if sum(map(len, errs))
    }
    return table, scored


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", default="fountain-P11", help="a scene of DATA/posed/strecha")
    parser.add_argument("--max-keypoints", type=int, default=5000, help="per image, both methods")
    parser.add_argument("--inlier-px", type=float, default=2.0, help="Sampson error of a correct match")
    parser.add_argument("--json", type=Path, help="write the results here")
    add_path_flags(parser)
    args = parser.parse_args(argv)

    views = load_scene(args.data / "posed" / "strecha" / args.scene)
    cameras = [cam for _, _, cam in views]
    images = [cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB) for _, path, _ in views]
    model = glfeat.GLFeat.from_pretrained()
    gl, gl_scored = errors_by_distance(cameras, *glfeat_matches(model, images, args.max_keypoints), args.inlier_px)
    si, _ = errors_by_distance(cameras, *sift_matches(images, args.max_keypoints), args.inlier_px)

    print(f"{args.scene}, {args.max_keypoints} keypoints, correct: Sampson error < {args.inlier_px} px\n")
    print("| image distance | GLFeat: correct matches per pair | GLFeat: median error (px) | SIFT: correct matches "
          "per pair | SIFT: median error (px) | GLFeat / SIFT error |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for d, (count, med) in gl.items():
        s_count, s_med = si.get(d, [0, float("nan")])
        print(f"| {d} | {count:.0f} | {med:.3f} | {s_count:.0f} | {s_med:.3f} | {med / s_med:.2f}× |")
    sims, errs = np.array(gl_scored).T
    edges = np.quantile(sims, np.linspace(0, 1, 6))
    quintiles = []
    for k, (lo, hi) in enumerate(itertools.pairwise(edges)):
        inside = (sims >= lo) & ((sims < hi) if k < 4 else (sims <= hi))
        quintiles.append({"similarity": [float(lo), float(hi)], "median_error": float(np.median(errs[inside]))})
    print("\n| GLFeat descriptor similarity | median error (px) |\n|---|---|")
    for q in quintiles:
        print(f"| {q['similarity'][0]:.3f}–{q['similarity'][1]:.3f} | {q['median_error']:.3f} |")
    if args.json:
        out = {"scene": args.scene, "glfeat": gl, "sift": si, "glfeat_by_similarity": quintiles}
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
