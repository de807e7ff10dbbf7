"""Relative-pose benchmark on posed multi-view scenes (Strecha et al.; layout of ``posed/strecha`` in the data).

Scene layout: ``<scene>/images/NNNN.jpg`` and ``<scene>/gt_dense_cameras/NNNN.jpg.camera`` with 3 lines K, one line
``0 0 0`` (no distortion), 3 lines R (camera-to-world), one line C (camera centre), one line ``w h``. A world point X
projects as ``x ~ K [R^T | -R^T C] X``. K follows GLFeat's pixel convention (pixel centres at integers).

Protocol (SuperGlue / LoFTR):

* **Pairs**: images sorted by name; every pair ``(i, i + d)`` for ``d = 1 .. max_gap`` (default 3: consecutive
  images and gaps of 2 and 3 views).
* **Estimation**: mutual-NN matches; keypoints normalised by ``K^-1`` of their own camera;
  ``cv2.findEssentialMat(..., I, method, prob=0.99999, threshold=t / f_mean)`` with ``t`` = 1 px (``threshold``)
  and ``f_mean`` the mean of the two cameras' fx, fy; method ``cv2.RANSAC`` (default) or ``cv2.USAC_MAGSAC``
  (``estimator="magsac"``). Every returned E candidate goes through ``cv2.recoverPose`` (cheirality) and the one with
  the most points in front of both cameras wins. The RNG is seeded per pair so results repeat.
* **Errors**: rotation error = angle of ``R_est^T R_gt`` (degrees); translation error = angle between the estimated
  and true translation directions, ``min(e, 180 - e)`` (the scale and sign of t are not observable from E);
  pose error = max of the two. A pair with fewer than 5 matches or no estimate has an infinite error.
* **AUC@5/10/20°**: area under the recall-vs-error curve up to each threshold, divided by the threshold (the
  SuperGlue definition, :func:`pose_auc`), over all pairs of a scene and over all pairs of all scenes ("overall").

Ground truth relative pose of (i, j): ``X_j = R_rel X_i + t_rel`` with ``R_rel = R_j^T R_i`` and
``t_rel = R_j^T (C_i - C_j)`` (camera coordinates, R and C as in the files).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..data import select_folders
from .baselines import Extractor, extract_timed, normalise_extractors
from .hpatches import _table, read_image

__all__ = [
    "AUC_THRESHOLDS",
    "ESTIMATORS",
    "Camera",
    "estimate_relative_pose",
    "evaluate_pose",
    "find_scenes",
    "format_pose_table",
    "load_scene",
    "pose_auc",
    "read_camera",
    "relative_pose",
    "rotation_error",
    "translation_error",
]

AUC_THRESHOLDS = (5.0, 10.0, 20.0)
ESTIMATORS = {"ransac": cv2.RANSAC, "magsac": cv2.USAC_MAGSAC}
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".ppm", ".JPG", ".PNG")


@dataclass(frozen=True)
class Camera:
    """A calibrated camera: ``K`` (3, 3) intrinsics in pixels, ``R`` (3, 3) camera-to-world rotation, ``C`` (3,)
    centre in world units, ``size`` ``(width, height)`` pixels."""

    K: np.ndarray
    R: np.ndarray
    C: np.ndarray
    size: tuple[int, int]


def read_camera(path: str | Path) -> Camera:
    """Parse a Strecha ``.camera`` file (K, distortion, R, C, ``w h``; 9 lines of numbers).

    Raises:
        ValueError: wrong layout or non-zero distortion.
    """
    try:
        rows = [list(map(float, line.split())) for line in Path(path).read_text().splitlines() if line.strip()]
    except ValueError as exc:
        raise ValueError(f"{path}: not a camera file of numbers ({exc})") from None
    if len(rows) < 9 or any(len(r) != 3 for r in rows[:8]) or len(rows[8]) != 2:
        raise ValueError(f"{path}: expected 3 lines K, 1 line distortion, 3 lines R, 1 line C, 1 line 'w h'")
    if any(abs(v) > 0 for v in rows[3]):
        raise ValueError(f"{path}: non-zero distortion {rows[3]} is not supported (expected '0 0 0')")
    K, R, C = np.array(rows[0:3]), np.array(rows[4:7]), np.array(rows[7])
    return Camera(K, R, C, (int(rows[8][0]), int(rows[8][1])))


def find_scenes(root: str | Path, names: Iterable[str] | None = None) -> list[Path]:
    """Scene folders (with ``images/`` and ``gt_dense_cameras/``) under ``root``, sorted, or ``root`` itself.

    Raises:
        ValueError: no scenes, or a requested scene is absent (the message lists the available ones).
    """
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"pose root {root} is not a folder")

    def is_scene(p: Path) -> bool:
        return (p / "images").is_dir() and (p / "gt_dense_cameras").is_dir()

    scenes = select_folders(root, is_scene, names, "posed scenes", "folders with images/ and gt_dense_cameras/")
    return scenes


def load_scene(folder: str | Path) -> list[tuple[str, Path, Camera]]:
    """``(image name, image path, camera)`` for every image of a scene that has a camera file, sorted by name."""
    folder = Path(folder)
    out = []
    for img in sorted(p for p in (folder / "images").iterdir() if p.suffix in IMAGE_EXTENSIONS):
        cam = folder / "gt_dense_cameras" / f"{img.name}.camera"
        if cam.is_file():
            out.append((img.name, img, read_camera(cam)))
    if len(out) < 2:
        raise ValueError(f"scene {folder} has fewer than two images with camera files")
    return out


# ------------------------------------------------------------------------------------------------ geometry
def relative_pose(cam0: Camera, cam1: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth pose of camera 1 relative to camera 0: ``(R, t)`` with ``X1 = R X0 + t`` (camera coordinates;
    R (3, 3), t (3,) in world units)."""
    R = cam1.R.T @ cam0.R
    t = cam1.R.T @ (cam0.C - cam1.C)
    return R, t


def rotation_error(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Angle in degrees of the rotation ``R_est^T R_gt``."""
    cos = (np.trace(R_est.T @ R_gt) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def translation_error(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """Angle in degrees between two translation directions, sign-agnostic: ``min(e, 180 - e)``; 90 for a zero
    vector (no direction)."""
    n = np.linalg.norm(t_est) * np.linalg.norm(t_gt)
    if n < 1e-12:
        return 90.0
    e = float(np.degrees(np.arccos(np.clip(np.dot(t_est, t_gt) / n, -1.0, 1.0))))
    return min(e, 180.0 - e)


def pose_auc(errors: Sequence[float], thresholds: Sequence[float] = AUC_THRESHOLDS) -> list[float]:
    """Area under the cumulative error curve up to each threshold, normalised by the threshold (SuperGlue).

    The recall curve is the fraction of pairs with error <= e, a step from (0, 0) through each sorted error with
    linear interpolation (trapezoids), cut at the threshold; an error equal to the threshold counts as recalled
    (SuperGlue's code drops it, which only differs when an error is exactly t). Infinite errors (failures) count as
    pairs that are never recalled. Returns one value in [0, 1] per threshold; 0 for no pairs.
    """
    errors = np.sort(np.asarray(list(errors), dtype=np.float64))
    if errors.size == 0:
        return [0.0 for _ in thresholds]
    recall = (np.arange(len(errors)) + 1) / len(errors)
    errors = np.concatenate([[0.0], errors])
    recall = np.concatenate([[0.0], recall])
    aucs = []
    for t in thresholds:
        last = int(np.searchsorted(errors, t, side="right"))  # errors equal to t count as recalled
        r = np.concatenate([recall[:last], [recall[last - 1]]])
        e = np.concatenate([errors[:last], [t]])
        aucs.append(float(np.trapezoid(r, x=e) / t))
    return aucs


def estimate_relative_pose(
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    threshold: float = 1.0,
    confidence: float = 0.99999,
    estimator: str = "ransac",
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Relative pose from matched pixel keypoints of two calibrated views.

    Args:
        kpts0, kpts1: (M, 2) matched keypoints (row i of each is one match), pixels.
        K0, K1: (3, 3) intrinsics of the two cameras.
        threshold: RANSAC threshold in pixels (divided by the mean focal length for normalised coordinates).
        confidence: RANSAC confidence.
        estimator: ``"ransac"`` or ``"magsac"``.

    Returns:
        ``(R, t, inliers)``: R (3, 3), unit t (3,) with ``X1 = R X0 + t`` up to scale, inliers (M,) bool (the
        cheirality-checked inliers), or ``None`` with fewer than 5 matches or no solution.
    """
    if estimator not in ESTIMATORS:
        raise ValueError(f"unknown estimator {estimator!r}; choose one of {sorted(ESTIMATORS)}")
    kpts0 = np.asarray(kpts0, np.float64).reshape(-1, 2)
    kpts1 = np.asarray(kpts1, np.float64).reshape(-1, 2)
    if len(kpts0) != len(kpts1):
        raise ValueError(f"kpts0 and kpts1 must be matched row by row, got {len(kpts0)} and {len(kpts1)} points")
    if len(kpts0) < 5:
        return None
    n0 = (kpts0 - K0[[0, 1], [2, 2]][None]) / K0[[0, 1], [0, 1]][None]
    n1 = (kpts1 - K1[[0, 1], [2, 2]][None]) / K1[[0, 1], [0, 1]][None]
    norm_thr = threshold / np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]])
    cv2.setRNGSeed(0)
    try:
        E, mask = cv2.findEssentialMat(
            n0, n1, np.eye(3), method=ESTIMATORS[estimator], prob=confidence, threshold=norm_thr
        )
    except cv2.error:
        return None
    if E is None or mask is None or E.shape[0] % 3 or E.shape[1] != 3:
        return None
    best = None
    for cand in np.split(E, E.shape[0] // 3):
        if not np.isfinite(cand).all():
            continue
        try:
            n, R, t, m = cv2.recoverPose(cand, n0, n1, np.eye(3), mask=mask.copy())
        except cv2.error:
            continue
        if best is None or n > best[0]:
            best = (n, R, t.reshape(3), m.reshape(-1).astype(bool))
    if best is None:
        return None
    return best[1], best[2] / max(np.linalg.norm(best[2]), 1e-12), best[3]


# ---------------------------------------------------------------------------------------------------- harness
def _summary(pairs: list[dict], keypoint_counts: list[int], thresholds: Sequence[float]) -> dict:
    errors = [math.inf if p["pose_error"] is None else p["pose_error"] for p in pairs]
    aucs = pose_auc(errors, thresholds)
    finite_r = [p["rotation_error"] for p in pairs if p["rotation_error"] is not None]
    finite_t = [p["translation_error"] for p in pairs if p["translation_error"] is not None]
    return {
        "pairs": len(pairs),
        "images": len(keypoint_counts),
        "AUC": {f"{t:g}": a for t, a in zip(thresholds, aucs, strict=True)},
        "NF": float(np.mean(keypoint_counts)) if keypoint_counts else None,
        "matches": float(np.mean([p["matches"] for p in pairs])) if pairs else None,
        "inliers": float(np.mean([p["inliers"] for p in pairs])) if pairs else None,
        "median_pose_error": float(np.median(errors)) if pairs and np.isfinite(np.median(errors)) else None,
        "median_rotation_error": float(np.median(finite_r)) if finite_r else None,
        "median_translation_error": float(np.median(finite_t)) if finite_t else None,
        "failures": sum(p["pose_error"] is None for p in pairs),
    }


def evaluate_pose(
    root: str | Path,
    scenes: Iterable[str] | None,
    extractors: Mapping[str, Extractor | Callable],
    max_keypoints: int | None = None,
    max_gap: int = 3,
    threshold: float = 1.0,
    confidence: float = 0.99999,
    estimator: str = "ransac",
    thresholds: Sequence[float] = AUC_THRESHOLDS,
    progress: bool = False,
) -> dict:
    """Relative-pose AUC of several methods on the same image pairs of posed scenes.

    Args:
        root: a folder of scenes (``posed/strecha``) or one scene folder.
        scenes: scene names to use; ``None`` for all.
        extractors: ``{name: Extractor or image -> Features callable}``.
        max_keypoints: if set, cut each method's keypoints to the best ``max_keypoints`` by score.
        max_gap: pairs ``(i, i + d)`` for ``d = 1 .. max_gap`` in name order.
        threshold: RANSAC threshold in pixels.
        confidence: RANSAC confidence.
        estimator: ``"ransac"`` (cv2.RANSAC) or ``"magsac"`` (cv2.USAC_MAGSAC).
        thresholds: AUC thresholds in degrees.
        progress: print one line per scene to stderr.

    Returns:
        ``{"benchmark": "pose", "settings", "methods": {name: {"overall", "by_scene", "pairs",
        "extract_seconds_per_image"}}}``; summaries hold ``AUC`` (threshold -> value in [0, 1]), ``pairs``, ``NF``,
        ``matches``, ``inliers``, median errors (degrees) and ``failures``. Per pair errors are ``None`` on failure.
    """
    if isinstance(max_gap, bool) or not isinstance(max_gap, int) or max_gap < 1:
        raise ValueError(f"max_gap must be a positive int, got {max_gap!r}")
    if not float(threshold) > 0:
        raise ValueError(f"threshold must be a positive number of pixels, got {threshold!r}")
    if estimator not in ESTIMATORS:
        raise ValueError(f"unknown estimator {estimator!r}; choose one of {sorted(ESTIMATORS)}")
    extractors = normalise_extractors(extractors)
    scene_dirs = find_scenes(root, scenes)

    pairs: dict[str, list[dict]] = {m: [] for m in extractors}
    counts: dict[str, dict[str, list[int]]] = {m: {} for m in extractors}
    seconds: dict[str, list[float]] = {m: [] for m in extractors}
    for si, scene_dir in enumerate(scene_dirs):
        views = load_scene(scene_dir)
        images = [read_image(path) for _, path, _ in views]
        for name, extractor in extractors.items():
            feats, took = extract_timed(extractor, images, max_keypoints)
            seconds[name] += took
            counts[name][scene_dir.name] = [len(f) for f in feats]
            for i in range(len(views)):
                for j in range(i + 1, min(i + max_gap, len(views) - 1) + 1):
                    (n0, _, c0), (n1, _, c1) = views[i], views[j]
                    matches = extractor.match(feats[i], feats[j])
                    k0 = feats[i].keypoints[matches[:, 0]]
                    k1 = feats[j].keypoints[matches[:, 1]]
                    est = estimate_relative_pose(k0, k1, c0.K, c1.K, threshold, confidence, estimator)
                    R_gt, t_gt = relative_pose(c0, c1)
                    rec = {"scene": scene_dir.name, "pair": [n0, n1], "matches": len(matches), "inliers": 0}
                    if est is None:
                        rec.update(rotation_error=None, translation_error=None, pose_error=None)
                    else:
                        R, t, inl = est
                        er, et = rotation_error(R, R_gt), translation_error(t, t_gt)
                        rec.update(
                            inliers=int(inl.sum()), rotation_error=er, translation_error=et, pose_error=max(er, et)
                        )
                    pairs[name].append(rec)
        if progress:
            print(f"[pose] {si + 1}/{len(scene_dirs)} {scene_dir.name}", file=sys.stderr, flush=True)

    methods = {}
    for name in extractors:
        recs = pairs[name]
        by_scene = {
            s.name: _summary([p for p in recs if p["scene"] == s.name], counts[name][s.name], thresholds)
            for s in scene_dirs
        }
        all_counts = [c for s in scene_dirs for c in counts[name][s.name]]
        methods[name] = {
            "overall": _summary(recs, all_counts, thresholds),
            "by_scene": by_scene,
            "pairs": recs,
            "extract_seconds_per_image": float(np.mean(seconds[name])) if seconds[name] else None,
        }
    return {
        "benchmark": "pose",
        "settings": {
            "root": str(root),
            "scenes": [s.name for s in scene_dirs],
            "max_gap": max_gap,
            "threshold_px": float(threshold),
            "confidence": confidence,
            "estimator": estimator,
            "auc_thresholds_deg": list(thresholds),
            "max_keypoints": max_keypoints,
            "matcher": "mutual nearest neighbour (cosine; Hamming for binary descriptors)",
        },
        "methods": methods,
    }


def format_pose_table(results: dict) -> str:
    """A plain-text table of :func:`evaluate_pose` results: one row per method and scope (all, each scene)."""
    ths = [f"{t:g}" for t in results["settings"]["auc_thresholds_deg"]]
    cols = ["method", "scope", "pairs", *[f"AUC@{t}" for t in ths], "med.err", "NF", "matches", "inliers", "fail"]
    rows = []
    for name, res in results["methods"].items():
        for scope, s in [("all", res["overall"]), *res["by_scene"].items()]:
            med = s["median_pose_error"]
            rows.append(
                [
                    name,
                    scope,
                    str(s["pairs"]),
                    *[f"{100 * s['AUC'][t]:.2f}%" for t in ths],
                    "-" if med is None else f"{med:.2f}",
                    "-" if s["NF"] is None else f"{s['NF']:.0f}",
                    "-" if s["matches"] is None else f"{s['matches']:.0f}",
                    "-" if s["inliers"] is None else f"{s['inliers']:.0f}",
                    str(s["failures"]),
                ]
            )
    return _table(cols, rows)
