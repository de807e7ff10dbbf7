"""The HPatches homography benchmark of the paper (Section III-B), as in D2-Net and ALIKE.

Layout (any folder of such sequences; the full HPatches release has 116, the paper uses 108 of them): one folder per
sequence with images ``1..6`` (``.ppm``, ``.png``, ``.jpg``, ...) and text files ``H_1_k`` holding the 3x3 homography
from pixels of image 1 to pixels of image k. Every pair ``(1, k)`` with an ``H_1_k`` file is evaluated. Sequence
names start with a category prefix before the first ``_`` (``i`` illumination, ``v`` viewpoint, ...), and results
are reported overall, per prefix and per sequence.

Pixel convention: pixel centres at integer coordinates, so an image of width W spans x in [-0.5, W - 0.5]; a point
is *visible* in an image when it lies inside that extent. HPatches homographies are used as given.

Metrics of one pair, with threshold ``t`` (``threshold``, 3 px in the paper):

* **NF**: number of keypoints per image (averaged over images).
* **Rep** (repeatability, SuperPoint's definition): keypoints of image 1 warped by H that land inside image k and
  keypoints of image k warped by H^-1 that land inside image 1 are the mutually visible ones (N1 + Nk of them). A
  visible keypoint is repeated when the nearest visible keypoint of the other image is within ``t`` pixels, distances
  measured in image k. ``Rep = (repeated_1 + repeated_k) / (N1 + Nk)`` (0 when nothing is visible).
* **MS** (matching score): a mutual-NN match is *correct* when ``||H x1 - xk|| <= t``. MS is the mean over the two
  images of (correct matches whose keypoint of that image is visible in the other) / (its visible keypoints).
* **MMA@e** (mean matching accuracy): fraction of all mutual-NN matches with reprojection error ``<= e`` pixels,
  for e = 1..10; a pair without matches scores 0. Averaged over pairs.
* **MHA@e** (mean homography accuracy): H is estimated from the mutual-NN matches with
  ``cv2.findHomography(..., cv2.RANSAC, 3.0)`` (OpenCV defaults otherwise, RNG seeded per pair; this is ALIKE's
  protocol; ``homography_method="magsac"`` uses :func:`glfeat.match.verify_geometry` instead). The corner error is
  the mean distance between the four corners of image 1 (``(0, 0), (W-1, 0), (0, H-1), (W-1, H-1)``) mapped by the
  estimated and by the true H. MHA@e is the fraction of pairs with corner error ``<= e``; a failed estimate counts
  as wrong.
"""

from __future__ import annotations

import math
import re
import sys
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..data import select_folders
from ..features import Features
from ..match import verify_geometry
from .baselines import Extractor, extract_timed, normalise_extractors

__all__ = [
    "DEFAULT_THRESHOLDS",
    "HOMOGRAPHY_METHODS",
    "IMAGE_EXTENSIONS",
    "HPatchesSequence",
    "corner_error",
    "estimate_homography",
    "evaluate_hpatches",
    "evaluate_pair",
    "find_sequences",
    "format_hpatches_table",
    "load_sequence",
    "match_errors",
    "matching_score",
    "mma_curve",
    "read_image",
    "repeatability",
    "visible",
    "warp_points",
]

IMAGE_EXTENSIONS = (".ppm", ".png", ".jpg", ".jpeg", ".pgm", ".bmp", ".tif", ".tiff")
DEFAULT_THRESHOLDS = tuple(range(1, 11))
HOMOGRAPHY_METHODS = ("ransac", "magsac")
_H_NAME = re.compile(r"^H_1_(\d+)$")


# ---------------------------------------------------------------------------------------------------- geometry
def warp_points(points: np.ndarray, homography: np.ndarray) -> np.ndarray:
    """Apply a 3x3 homography to (N, 2) pixel points; (N, 2) float64. Points mapped to or behind the line at
    infinity (homogeneous w <= 0) come back as NaN."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    hom = np.concatenate([pts, np.ones((len(pts), 1))], axis=1) @ np.asarray(homography, np.float64).T
    w = hom[:, 2:]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = hom[:, :2] / w
    out[(w[:, 0] <= 1e-12)] = np.nan
    return out


def visible(points: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """(N,) bool: the (N, 2) points lie inside an image of ``(width, height)`` pixels, i.e. in
    [-0.5, W - 0.5] x [-0.5, H - 0.5] (pixel centres at integers). NaN points are not visible."""
    w, h = image_size
    x, y = points[:, 0], points[:, 1]
    with np.errstate(invalid="ignore"):
        return (x >= -0.5) & (x <= w - 0.5) & (y >= -0.5) & (y <= h - 0.5)


def _nearest_distances(a: np.ndarray, b: np.ndarray, chunk: int = 1024) -> tuple[np.ndarray, np.ndarray]:
    """For (Na, 2) and (Nb, 2) points: distance from each a to its nearest b (Na,) and from each b to its nearest
    a (Nb,), exact float64 (chunked to bound memory). Empty sides give +inf."""
    da = np.full(len(a), np.inf)
    db = np.full(len(b), np.inf)
    if len(a) == 0 or len(b) == 0:
        return da, db
    for s in range(0, len(a), chunk):
        block = a[s : s + chunk]
        d2 = (block[:, None, 0] - b[None, :, 0]) ** 2 + (block[:, None, 1] - b[None, :, 1]) ** 2
        da[s : s + chunk] = d2.min(axis=1)
        np.minimum(db, d2.min(axis=0), out=db)
    return np.sqrt(da), np.sqrt(db)


def repeatability(
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    homography: np.ndarray,
    size0: tuple[int, int],
    size1: tuple[int, int],
    threshold: float = 3.0,
) -> dict:
    """Repeatability of keypoints of two images related by ``homography`` (image 0 pixels -> image 1 pixels).

    Args:
        kpts0, kpts1: (N0, 2), (N1, 2) keypoints, ``(x, y)`` pixels.
        size0, size1: ``(width, height)`` of the two images.
        threshold: pixels, measured in image 1.

    Returns:
        ``{"rep", "visible0", "visible1", "repeated0", "repeated1"}`` (see the module docstring).
    """
    w0 = warp_points(kpts0, homography)
    w1 = warp_points(kpts1, np.linalg.inv(homography))
    vis0, vis1 = visible(w0, size1), visible(w1, size0)
    a = w0[vis0]
    b = np.asarray(kpts1, np.float64).reshape(-1, 2)[vis1]
    da, db = _nearest_distances(a, b)
    rep0, rep1 = int((da <= threshold).sum()), int((db <= threshold).sum())
    n0, n1 = int(vis0.sum()), int(vis1.sum())
    rep = (rep0 + rep1) / (n0 + n1) if n0 + n1 else 0.0
    return {"rep": float(rep), "visible0": n0, "visible1": n1, "repeated0": rep0, "repeated1": rep1}


def match_errors(kpts0: np.ndarray, kpts1: np.ndarray, matches: np.ndarray, homography: np.ndarray) -> np.ndarray:
    """Reprojection error (M,) float64 in image-1 pixels of each match: ``||H x0 - x1||`` (NaN -> inf)."""
    matches = np.asarray(matches, np.int64).reshape(-1, 2)
    proj = warp_points(np.asarray(kpts0)[matches[:, 0]], homography)
    err = np.linalg.norm(proj - np.asarray(kpts1, np.float64)[matches[:, 1]], axis=1)
    return np.where(np.isnan(err), np.inf, err)


def mma_curve(errors: np.ndarray, thresholds: Iterable[float] = DEFAULT_THRESHOLDS) -> list[float]:
    """Fraction of matches with error ``<= t`` for each threshold t (pixels); all zeros without matches."""
    errors = np.asarray(errors, np.float64)
    if errors.size == 0:
        return [0.0 for _ in thresholds]
    return [float(np.mean(errors <= t)) for t in thresholds]


def matching_score(
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    matches: np.ndarray,
    homography: np.ndarray,
    size0: tuple[int, int],
    size1: tuple[int, int],
    threshold: float = 3.0,
) -> float:
    """Matching score: mean over both images of correct matches (error <= ``threshold`` px) among that image's
    keypoints visible in the other image, divided by the number of those visible keypoints."""
    matches = np.asarray(matches, np.int64).reshape(-1, 2)
    vis0 = visible(warp_points(kpts0, homography), size1)
    vis1 = visible(warp_points(kpts1, np.linalg.inv(homography)), size0)
    correct = match_errors(kpts0, kpts1, matches, homography) <= threshold
    c0 = int((correct & vis0[matches[:, 0]]).sum()) if len(matches) else 0
    c1 = int((correct & vis1[matches[:, 1]]).sum()) if len(matches) else 0
    return 0.5 * (c0 / max(int(vis0.sum()), 1) + c1 / max(int(vis1.sum()), 1))


def corner_error(estimated: np.ndarray | None, true: np.ndarray, image_size: tuple[int, int]) -> float:
    """Mean distance (pixels of image k) between the four corners of image 1 of ``(width, height)`` mapped by the
    estimated and by the true homography; ``inf`` when there is no estimate."""
    if estimated is None:
        return math.inf
    w, h = image_size
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], np.float64)
    d = np.linalg.norm(warp_points(corners, estimated) - warp_points(corners, true), axis=1)
    err = float(d.mean())
    return err if math.isfinite(err) else math.inf


def estimate_homography(
    kpts0: np.ndarray, kpts1: np.ndarray, matches: np.ndarray, method: str = "ransac", threshold: float = 3.0
) -> np.ndarray | None:
    """A homography (3, 3) float64 from matched keypoints, or None (fewer than 4 matches or no model).

    ``"ransac"``: ``cv2.findHomography(..., cv2.RANSAC, threshold)`` with OpenCV's default iterations and
    confidence, RNG seeded with 0 so results repeat. ``"magsac"``: :func:`glfeat.match.verify_geometry`
    (USAC_MAGSAC, confidence 0.999, 10000 iterations).
    """
    if method not in HOMOGRAPHY_METHODS:
        raise ValueError(f"unknown homography method {method!r}; choose one of {HOMOGRAPHY_METHODS}")
    matches = np.asarray(matches, np.int64).reshape(-1, 2)
    if len(matches) < 4:
        return None
    if method == "magsac":
        return verify_geometry(kpts0, kpts1, matches, "homography", threshold=threshold).matrix
    src = np.asarray(kpts0, np.float64)[matches[:, 0]]
    dst = np.asarray(kpts1, np.float64)[matches[:, 1]]
    cv2.setRNGSeed(0)
    try:
        h, _ = cv2.findHomography(src, dst, cv2.RANSAC, float(threshold))
    except cv2.error:
        return None
    if h is None or h.shape != (3, 3) or not np.isfinite(h).all():
        return None
    return h.astype(np.float64)


def evaluate_pair(
    feats0: Features,
    feats1: Features,
    matches: np.ndarray,
    homography: np.ndarray,
    threshold: float = 3.0,
    thresholds: Sequence[float] = DEFAULT_THRESHOLDS,
    homography_method: str = "ransac",
) -> dict:
    """All per-pair metrics for numpy features of images 1 and k and their mutual-NN ``matches``.

    Returns:
        ``{"keypoints0", "keypoints1", "matches", "rep", "ms", "mma": [...], "corner_error"}`` (``corner_error`` is
        ``inf`` when the homography could not be estimated).
    """
    k0, k1 = feats0.keypoints, feats1.keypoints
    rep = repeatability(k0, k1, homography, feats0.image_size, feats1.image_size, threshold)
    ms = matching_score(k0, k1, matches, homography, feats0.image_size, feats1.image_size, threshold)
    errors = match_errors(k0, k1, matches, homography)
    h_est = estimate_homography(k0, k1, matches, homography_method)
    return {
        "keypoints0": len(feats0),
        "keypoints1": len(feats1),
        "matches": len(matches),
        "rep": rep["rep"],
        "ms": float(ms),
        "mma": mma_curve(errors, thresholds),
        "corner_error": corner_error(h_est, homography, feats0.image_size),
    }


# -------------------------------------------------------------------------------------------------------- data
@dataclass(frozen=True)
class HPatchesSequence:
    """One sequence folder: ``images[i]`` is the path of image i (1-based), ``homographies[k]`` the 3x3 H_1_k."""

    name: str
    path: Path
    images: dict[int, Path]
    homographies: dict[int, np.ndarray]

    @property
    def prefix(self) -> str:
        return self.name.split("_", 1)[0]


def _image_path(folder: Path, index: int) -> Path | None:
    for ext in IMAGE_EXTENSIONS:
        for candidate in (folder / f"{index}{ext}", folder / f"{index}{ext.upper()}"):
            if candidate.is_file():
                return candidate
    return None


def _is_sequence(folder: Path) -> bool:
    return folder.is_dir() and any(_H_NAME.match(p.name) for p in folder.iterdir())


def load_sequence(folder: str | Path) -> HPatchesSequence:
    """Read one sequence folder's homographies and find its images.

    Raises:
        ValueError: no ``H_1_k`` file, a missing image, or a homography that is not a finite invertible 3x3 matrix.
    """
    folder = Path(folder)
    hs = {}
    for p in folder.iterdir():
        m = _H_NAME.match(p.name)
        if m and p.is_file():
            hs[int(m.group(1))] = p
    if not hs:
        raise ValueError(f"{folder} is not an HPatches sequence: it has no H_1_k homography files")
    images = {}
    for idx in [1, *sorted(hs)]:
        path = _image_path(folder, idx)
        if path is None:
            raise ValueError(f"{folder}: image {idx} is missing (looked for {idx}{{{','.join(IMAGE_EXTENSIONS)}}})")
        images[idx] = path
    homographies = {}
    for k in sorted(hs):
        try:
            h = np.loadtxt(hs[k], dtype=np.float64)
        except ValueError as exc:
            raise ValueError(f"{hs[k]}: not a text 3x3 matrix ({exc})") from None
        if h.shape != (3, 3) or not np.isfinite(h).all() or abs(np.linalg.det(h)) < 1e-12:
            raise ValueError(f"{hs[k]}: expected a finite invertible 3x3 matrix, got shape {h.shape}")
        homographies[k] = h
    return HPatchesSequence(folder.name, folder, images, homographies)


def find_sequences(root: str | Path, names: Iterable[str] | None = None) -> list[HPatchesSequence]:
    """All sequences under ``root`` (sorted by name), or ``root`` itself if it is a sequence folder.

    Args:
        names: if given, only these sequence names (each must exist).

    Raises:
        ValueError: ``root`` is not a folder, holds no sequences, or a requested name is absent.
    """
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"HPatches root {root} is not a folder")
    folders = select_folders(
        root, _is_sequence, names, "HPatches sequences", "folders with images 1..6 and H_1_k files"
    )
    return [load_sequence(f) for f in folders]


def read_image(path: str | Path) -> np.ndarray:
    """An image file as (H, W, 3) uint8 RGB (grayscale files are replicated to three channels)."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"cannot read image {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


# ---------------------------------------------------------------------------------------------------- harness
def _mean(values) -> float | None:
    values = list(values)
    return float(np.mean(values)) if values else None


def _summary(pairs: list[dict], keypoint_counts: list[int], thresholds: Sequence[float], threshold: float) -> dict:
    mma = {str(t): _mean(p["mma"][i] for p in pairs) for i, t in enumerate(thresholds)}
    mha = {str(t): _mean(p["corner_error"] <= t for p in pairs) for t in thresholds}
    t_key = _threshold_key(threshold, thresholds)
    return {
        "pairs": len(pairs),
        "images": len(keypoint_counts),
        "NF": _mean(keypoint_counts),
        "Rep": _mean(p["rep"] for p in pairs),
        "MS": _mean(p["ms"] for p in pairs),
        "MMA": mma,
        "MHA": mha,
        "MMA@t": mma[t_key] if t_key is not None else None,
        "MHA@t": mha[t_key] if t_key is not None else None,
        "matches": _mean(p["matches"] for p in pairs),
    }


def _threshold_key(threshold: float, thresholds: Sequence[float]) -> str | None:
    for t in thresholds:
        if math.isclose(float(t), float(threshold)):
            return str(t)
    return None


def evaluate_hpatches(
    root: str | Path,
    extractors: Mapping[str, Extractor | Callable],
    threshold: float = 3.0,
    max_keypoints: int | None = None,
    sequences: Iterable[str] | None = None,
    thresholds: Sequence[float] = DEFAULT_THRESHOLDS,
    homography_method: str = "ransac",
    progress: bool = False,
) -> dict:
    """Run the HPatches benchmark for several methods on the same pairs.

    Args:
        root: a folder of sequences, or one sequence folder.
        extractors: ``{name: Extractor}`` (:func:`glfeat.evaluation.build_extractors`), or plain
            ``image -> Features`` callables (float descriptors, cosine mutual NN).
        threshold: pixel threshold of Rep, MS and the headline MMA@t / MHA@t (it should be one of ``thresholds``).
        max_keypoints: if set, each method's keypoints are cut to the best ``max_keypoints`` by score after
            extraction, so every method gets the same budget.
        sequences: restrict to these sequence names.
        thresholds: pixel thresholds of the MMA and MHA curves.
        homography_method: ``"ransac"`` (ALIKE's protocol) or ``"magsac"``; see :func:`estimate_homography`.
        progress: print one line per sequence to stderr.

    Returns:
        ``{"benchmark": "hpatches", "settings": {...}, "methods": {name: {"overall", "by_prefix", "by_sequence",
        "pairs", "extract_seconds_per_image"}}}``; each summary holds ``pairs, images, NF, Rep, MS, MMA, MHA
        (dicts threshold -> value), MMA@t, MHA@t, matches`` (mean mutual-NN matches per pair). JSON-serialisable
        except that a failed homography's ``corner_error`` is ``inf`` (the CLI writes ``null``).
    """
    if homography_method not in HOMOGRAPHY_METHODS:
        raise ValueError(f"unknown homography method {homography_method!r}; choose one of {HOMOGRAPHY_METHODS}")
    if not float(threshold) > 0:
        raise ValueError(f"threshold must be a positive number of pixels, got {threshold!r}")
    thresholds = tuple(thresholds)
    if not thresholds or any(not float(t) > 0 for t in thresholds):
        raise ValueError(f"thresholds must be positive pixel values, got {thresholds!r}")
    extractors = normalise_extractors(extractors)
    seqs = find_sequences(root, sequences)

    pairs: dict[str, list[dict]] = {m: [] for m in extractors}
    counts: dict[str, dict[str, list[int]]] = {m: {} for m in extractors}
    seconds: dict[str, list[float]] = {m: [] for m in extractors}
    for si, seq in enumerate(seqs):
        images = {i: read_image(p) for i, p in seq.images.items()}
        for name, extractor in extractors.items():
            extracted, took = extract_timed(extractor, images.values(), max_keypoints)
            feats = dict(zip(images, extracted, strict=True))
            seconds[name] += took
            counts[name][seq.name] = [len(f) for f in extracted]
            for k, h in seq.homographies.items():
                matches = extractor.match(feats[1], feats[k])
                record = evaluate_pair(feats[1], feats[k], matches, h, threshold, thresholds, homography_method)
                pairs[name].append({"sequence": seq.name, "pair": [1, k], **record})
        if progress:
            print(f"[hpatches] {si + 1}/{len(seqs)} {seq.name}", file=sys.stderr, flush=True)

    methods = {}
    for name in extractors:
        recs = pairs[name]
        by_seq = {
            s.name: _summary([p for p in recs if p["sequence"] == s.name], counts[name][s.name], thresholds, threshold)
            for s in seqs
        }
        prefixes = sorted({s.prefix for s in seqs})
        by_prefix = {}
        for pre in prefixes:
            names = {s.name for s in seqs if s.prefix == pre}
            kp = [c for s in seqs if s.name in names for c in counts[name][s.name]]
            by_prefix[pre] = _summary([p for p in recs if p["sequence"] in names], kp, thresholds, threshold)
        all_counts = [c for s in seqs for c in counts[name][s.name]]
        methods[name] = {
            "overall": _summary(recs, all_counts, thresholds, threshold),
            "by_prefix": by_prefix,
            "by_sequence": by_seq,
            "pairs": recs,
            "extract_seconds_per_image": _mean(seconds[name]),
        }
    return {
        "benchmark": "hpatches",
        "settings": {
            "root": str(root),
            "sequences": [s.name for s in seqs],
            "threshold": float(threshold),
            "thresholds": list(thresholds),
            "max_keypoints": max_keypoints,
            "homography_method": homography_method,
            "matcher": "mutual nearest neighbour (cosine; Hamming for binary descriptors)",
        },
        "methods": methods,
    }


def format_hpatches_table(results: dict, per_sequence: bool = True) -> str:
    """A plain-text table of :func:`evaluate_hpatches` results: one row per method and scope (overall, each prefix,
    and each sequence when ``per_sequence``)."""
    t = results["settings"]["threshold"]
    tag = f"{t:g}"
    cols = ["method", "scope", "pairs", "NF", "Rep", "MS", f"MMA@{tag}", f"MHA@{tag}", "MMA@1", "MMA@5", "MMA@10"]
    cols += ["MHA@1", "MHA@5", "MHA@10", "matches"]
    rows = []

    def fmt(v, pct=False):
        if v is None:
            return "-"
        return f"{100 * v:.2f}%" if pct else f"{v:.4f}"

    for name, res in results["methods"].items():
        scopes = [("all", res["overall"])] + [(f"{p}_*", s) for p, s in res["by_prefix"].items()]
        if per_sequence:
            scopes += list(res["by_sequence"].items())
        for scope, s in scopes:
            rows.append(
                [
                    name,
                    scope,
                    str(s["pairs"]),
                    f"{s['NF']:.0f}" if s["NF"] is not None else "-",
                    fmt(s["Rep"]),
                    fmt(s["MS"]),
                    fmt(s["MMA@t"], True),
                    fmt(s["MHA@t"], True),
                    fmt(s["MMA"].get("1"), True),
                    fmt(s["MMA"].get("5"), True),
                    fmt(s["MMA"].get("10"), True),
                    fmt(s["MHA"].get("1"), True),
                    fmt(s["MHA"].get("5"), True),
                    fmt(s["MHA"].get("10"), True),
                    f"{s['matches']:.0f}" if s["matches"] is not None else "-",
                ]
            )
    return _table(cols, rows)


def _table(cols: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(c), *(len(r[i]) for r in rows)) if rows else len(c) for i, c in enumerate(cols)]
    line = lambda cells: "  ".join(  # noqa: E731
        c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths, strict=True))
    )
    out = [line(cols), "  ".join("-" * w for w in widths)]
    out += [line(r) for r in rows]
    return "\n".join(out)
