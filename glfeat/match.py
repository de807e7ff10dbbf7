"""Matching of local features and robust two-view geometry.

* :func:`mutual_nn_match`: mutual nearest neighbours of unit float descriptors by cosine similarity (one matrix
  product), with optional Lowe ratio test and similarity floor. numpy in -> numpy out, torch in -> torch out (same
  device).
* :func:`mutual_nn_match_hamming`: the same for packed binary descriptors (ORB, uint8 bytes) by Hamming distance.
* :func:`verify_geometry`: a homography or fundamental matrix from matched keypoints with OpenCV's USAC MAGSAC++,
  returning the inlier mask.

Keypoints follow GLFeat's convention: ``(x, y)`` pixels, pixel centres at integer coordinates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch

__all__ = [
    "GEOMETRY_MODELS",
    "GeometryResult",
    "mutual_nn_match",
    "mutual_nn_match_hamming",
    "verify_geometry",
]

#: Models accepted by :func:`verify_geometry` and the minimal number of matches each needs.
GEOMETRY_MODELS: dict[str, int] = {"homography": 4, "fundamental": 8}


# ----------------------------------------------------------------------------------------------- descriptor matching
def _as_tensor_pair(desc0, desc1, what: str) -> tuple[torch.Tensor, torch.Tensor, bool]:
    """Both inputs as 2-D torch tensors (zero-copy for numpy) and whether the caller gave numpy."""
    is_np0, is_np1 = isinstance(desc0, np.ndarray), isinstance(desc1, np.ndarray)
    is_t0, is_t1 = isinstance(desc0, torch.Tensor), isinstance(desc1, torch.Tensor)
    if not ((is_np0 and is_np1) or (is_t0 and is_t1)):
        raise TypeError(
            f"{what} must be two numpy arrays or two torch tensors, got {type(desc0).__name__} and "
            f"{type(desc1).__name__}"
        )
    if is_np0:
        t0, t1 = torch.from_numpy(np.ascontiguousarray(desc0)), torch.from_numpy(np.ascontiguousarray(desc1))
    else:
        t0, t1 = desc0.detach(), desc1.detach()
        if t0.device != t1.device:
            raise ValueError(f"{what} are on different devices: {t0.device} and {t1.device}")
    if t0.ndim != 2 or t1.ndim != 2:
        raise ValueError(f"{what} must be 2-D (N, D) arrays, got shapes {tuple(t0.shape)} and {tuple(t1.shape)}")
    if t0.shape[1] != t1.shape[1]:
        raise ValueError(f"{what} have different dimensions: {t0.shape[1]} and {t1.shape[1]}")
    return t0, t1, is_np0


def _check_ratio(ratio: float | None) -> None:
    if ratio is not None and (isinstance(ratio, bool) or not 0.0 < float(ratio) <= 1.0):
        raise ValueError(f"ratio must be None or a number in (0, 1], got {ratio!r}")


def _mutual(score: torch.Tensor, ratio: float | None, dist_fn) -> tuple[torch.Tensor, torch.Tensor]:
    """Mutual nearest neighbours of a (N0, N1) score matrix (higher is better) with the two-way ratio test;
    overwrites some entries of ``score`` when ``ratio`` is set.

    ``dist_fn`` maps scores to the distances the ratio test compares. Ties go to the lower index, as ``argmax``.
    """
    n0, n1 = score.shape
    best01, nn01 = score.max(dim=1)  # for every i its best j
    # "i is the best of column nn01[i]" via the column maxima (amax over dim 0 is far faster than argmax on CPU)
    col_max = score.amax(dim=0)
    ids0 = torch.arange(n0, device=score.device)
    keep = best01 == col_max[nn01]
    cand = ids0[keep]
    # exact ties within a column: keep only the lowest i per j, as argmax would
    first = torch.full((n1,), n0, dtype=torch.int64, device=score.device)
    first.scatter_reduce_(0, nn01[cand], cand, reduce="amin")
    keep[cand] = first[nn01[cand]] == cand
    if ratio is not None:
        # Lowe's test in both directions: best < ratio * second best, among the candidates of image 1 for i and
        # among the candidates of image 0 for j. With a single candidate there is no second best: it passes. The
        # second best is the maximum once the best entry is set aside (-inf): two fast reductions instead of a
        # top-2 (the column one strided), the same values, exact ties included. ``score`` is the caller's scratch.
        if n1 > 1:
            score[ids0, nn01] = -math.inf
            keep &= dist_fn(best01) < ratio * dist_fn(score.amax(dim=1))
            score[ids0, nn01] = best01
        if n0 > 1:
            cand = ids0[keep]  # one per column: the mutual match of that column
            score[cand, nn01[cand]] = -math.inf
            second = score.amax(dim=0)[nn01[cand]]
            keep[cand] = dist_fn(best01[cand]) < ratio * dist_fn(second)
    return torch.stack([ids0[keep], nn01[keep]], dim=1), best01[keep]


def mutual_nn_match(desc0, desc1, ratio: float | None = None, min_similarity: float | None = None):
    """Mutual nearest-neighbour matches of unit-norm float descriptors by cosine similarity.

    The similarity matrix is one matrix product ``desc0 @ desc1.T`` (float32); for unit vectors the Euclidean
    distance is ``sqrt(2 - 2 * similarity)``, so nearest by similarity is nearest by distance. ``(i, j)`` is a match
    when j is the most similar descriptor to i (the lowest j among exact ties) and i attains the maximum of column j
    (among several such i with an exact tie, the lowest).

    Args:
        desc0: (N0, D) float descriptors of image 0, unit L2 norm (numpy array or torch tensor).
        desc1: (N1, D) float descriptors of image 1, same kind (and device) as ``desc0``.
        ratio: if set, Lowe's ratio test on Euclidean distances, applied in **both directions**: a mutual match
            ``(i, j)`` is kept only if ``d(i, j) < ratio * d(i, j2)`` where ``j2`` is the second-nearest
            descriptor of image 1 to ``i``, and ``d(i, j) < ratio * d(i2, j)`` where ``i2`` is the second-nearest
            descriptor of image 0 to ``j``. A side with a single descriptor has no second best and passes. Must
            lie in (0, 1]; ``1.0`` only removes exact ties.
        min_similarity: if set, drop matches whose cosine similarity is below it (in [-1, 1]).

    Returns:
        ``(matches, scores)``: matches (M, 2) int64 index pairs ``(i, j)`` in increasing ``i``, and scores (M,)
        float32 cosine similarities. numpy arrays for numpy input, torch tensors on the inputs' device for torch
        input. Zero descriptors on either side give typed empty results.

    Raises:
        TypeError: inputs are not two numpy arrays / two tensors, or not floating point (binary descriptors:
            use :func:`mutual_nn_match_hamming`).
        ValueError: not 2-D, different descriptor dimensions, devices, or an invalid ``ratio`` / ``min_similarity``.
    """
    t0, t1, as_numpy = _as_tensor_pair(desc0, desc1, "descriptors")
    if not (t0.dtype.is_floating_point and t1.dtype.is_floating_point):
        raise TypeError(
            f"mutual_nn_match needs floating-point descriptors, got {t0.dtype} and {t1.dtype}; "
            "for packed binary descriptors (uint8) use mutual_nn_match_hamming"
        )
    _check_ratio(ratio)
    if min_similarity is not None and not -1.0 <= float(min_similarity) <= 1.0:
        raise ValueError(f"min_similarity must be None or a number in [-1, 1], got {min_similarity!r}")

    if t0.shape[0] == 0 or t1.shape[0] == 0:
        matches = torch.zeros((0, 2), dtype=torch.int64, device=t0.device)
        scores = torch.zeros((0,), dtype=torch.float32, device=t0.device)
    else:
        sim = t0.float() @ t1.float().t()

        def dist(similarity: torch.Tensor) -> torch.Tensor:
            return torch.sqrt(torch.clamp(2.0 - 2.0 * similarity, min=0.0))

        matches, scores = _mutual(sim, ratio, dist)
        if min_similarity is not None:
            keep = scores >= float(min_similarity)
            matches, scores = matches[keep], scores[keep]
    if as_numpy:
        return matches.cpu().numpy().astype(np.int64), scores.cpu().numpy().astype(np.float32)
    return matches, scores


def _unpack_bits(t: torch.Tensor) -> torch.Tensor:
    """(N, B) uint8 -> (N, 8B) float32 of 0/1."""
    shifts = torch.arange(8, device=t.device, dtype=torch.uint8)
    return ((t[:, :, None] >> shifts) & 1).reshape(t.shape[0], -1).float()


def mutual_nn_match_hamming(desc0, desc1, ratio: float | None = None, max_distance: int | None = None):
    """Mutual nearest-neighbour matches of packed binary descriptors (e.g. ORB's 32 bytes) by Hamming distance.

    Distances come from one matrix product of the unpacked bits: ``|a| + |b| - 2 a.b`` (exact in float32).
    Integer distances tie often; ties are resolved as in :func:`mutual_nn_match` (towards the lower index).

    Args:
        desc0: (N0, B) uint8 descriptors of image 0 (B bytes = 8B bits), numpy array or torch tensor.
        desc1: (N1, B) uint8 descriptors of image 1, same kind as ``desc0``.
        ratio: Lowe's ratio test on Hamming distances, both directions, as in :func:`mutual_nn_match`.
        max_distance: if set, drop matches whose Hamming distance exceeds it (bits).

    Returns:
        ``(matches, distances)``: (M, 2) int64 index pairs and (M,) int64 Hamming distances in bits; numpy for
        numpy input, torch (same device) for torch input.

    Raises:
        TypeError: not uint8, or mixed numpy / torch.
        ValueError: not 2-D, different byte counts, invalid ``ratio`` / ``max_distance``.
    """
    t0, t1, as_numpy = _as_tensor_pair(desc0, desc1, "binary descriptors")
    if t0.dtype != torch.uint8 or t1.dtype != torch.uint8:
        raise TypeError(f"binary descriptors must be uint8 (packed bits), got {t0.dtype} and {t1.dtype}")
    _check_ratio(ratio)
    if max_distance is not None and (isinstance(max_distance, bool) or int(max_distance) < 0):
        raise ValueError(f"max_distance must be None or a non-negative number of bits, got {max_distance!r}")

    if t0.shape[0] == 0 or t1.shape[0] == 0:
        matches = torch.zeros((0, 2), dtype=torch.int64, device=t0.device)
        dists = torch.zeros((0,), dtype=torch.int64, device=t0.device)
    else:
        b0, b1 = _unpack_bits(t0), _unpack_bits(t1)
        c0, c1 = b0.sum(1, keepdim=True), b1.sum(1, keepdim=True)  # bit counts
        ones0, ones1 = torch.ones_like(c0), torch.ones_like(c1)
        # [2 a, -1, -|a|] . [b, |b|, 1] = 2 a.b - |b| - |a| = minus the Hamming distance, in one product
        neg_cost = torch.cat([2.0 * b0, -ones0, -c0], dim=1) @ torch.cat([b1, c1, ones1], dim=1).t()
        matches, best = _mutual(neg_cost, ratio, lambda s: -s)
        dists = (-best).round().long()
        if max_distance is not None:
            keep = dists <= int(max_distance)
            matches, dists = matches[keep], dists[keep]
    if as_numpy:
        return matches.cpu().numpy().astype(np.int64), dists.cpu().numpy().astype(np.int64)
    return matches, dists


# ------------------------------------------------------------------------------------------------ robust geometry
@dataclass(frozen=True)
class GeometryResult:
    """Result of :func:`verify_geometry`.

    Attributes:
        matrix: (3, 3) float64 homography (image 0 -> image 1 pixels) or fundamental matrix
            (``x1^T F x0 = 0``); ``None`` when too few matches were given or no model was found.
        inliers: (M,) bool mask over the input matches (all False when ``matrix`` is None).
        model: ``"homography"`` or ``"fundamental"``.
    """

    matrix: np.ndarray | None
    inliers: np.ndarray
    model: str

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())


def _points(kpts, name: str) -> np.ndarray:
    if isinstance(kpts, torch.Tensor):
        kpts = kpts.detach().cpu().numpy()
    if not isinstance(kpts, np.ndarray):
        raise TypeError(f"{name} must be a numpy array or torch tensor, got {type(kpts).__name__}")
    if kpts.ndim != 2 or kpts.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2) (x, y pixels), got {kpts.shape}")
    pts = kpts.astype(np.float64)
    if not np.isfinite(pts).all():
        raise ValueError(f"{name} contains NaN or infinite coordinates")
    return pts


def verify_geometry(
    kpts0,
    kpts1,
    matches,
    model: str = "homography",
    threshold: float = 3.0,
    confidence: float = 0.999,
    max_iters: int = 10000,
) -> GeometryResult:
    """Robustly fit a homography or fundamental matrix to matched keypoints with OpenCV's ``USAC_MAGSAC``.

    Args:
        kpts0: (N0, 2) keypoints of image 0, ``(x, y)`` pixels (numpy or torch).
        kpts1: (N1, 2) keypoints of image 1.
        matches: (M, 2) integer index pairs into ``kpts0`` and ``kpts1`` (e.g. from :func:`mutual_nn_match`).
        model: ``"homography"`` (needs >= 4 matches) or ``"fundamental"`` (needs >= 8).
        threshold: inlier threshold in pixels (reprojection error in image 1 for a homography, distance to the
            epipolar line for a fundamental matrix); MAGSAC++ uses it as the upper bound of its noise scale.
        confidence: RANSAC confidence in (0, 1).
        max_iters: maximum number of iterations (>= 1).

    Returns:
        :class:`GeometryResult`. Fewer matches than the model's minimum, or a degenerate configuration on which
        OpenCV finds no model, give ``matrix=None`` and an all-False mask (never an OpenCV exception).

    Raises:
        ValueError: unknown ``model`` (the message lists the choices), bad shapes, out-of-range indices or
            parameters.
    """
    if model not in GEOMETRY_MODELS:
        raise ValueError(f"unknown geometry model {model!r}; choose one of {sorted(GEOMETRY_MODELS)}")
    if not float(threshold) > 0:
        raise ValueError(f"threshold must be a positive number of pixels, got {threshold!r}")
    if not 0.0 < float(confidence) < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence!r}")
    if isinstance(max_iters, bool) or not isinstance(max_iters, int | np.integer) or max_iters < 1:
        raise ValueError(f"max_iters must be a positive int, got {max_iters!r}")
    p0, p1 = _points(kpts0, "kpts0"), _points(kpts1, "kpts1")
    if isinstance(matches, torch.Tensor):
        matches = matches.detach().cpu().numpy()
    matches = np.asarray(matches)
    if matches.size == 0:
        matches = matches.reshape(0, 2)
    if matches.ndim != 2 or matches.shape[1] != 2 or not np.issubdtype(matches.dtype, np.integer):
        raise ValueError(f"matches must be an (M, 2) integer array of index pairs, got {matches.dtype} {matches.shape}")
    m = matches.shape[0]
    if m and (matches.min() < 0 or matches[:, 0].max() >= len(p0) or matches[:, 1].max() >= len(p1)):
        raise ValueError(f"match indices out of range for {len(p0)} and {len(p1)} keypoints")

    failed = GeometryResult(None, np.zeros(m, dtype=bool), model)
    if m < GEOMETRY_MODELS[model]:
        return failed
    src = np.ascontiguousarray(p0[matches[:, 0]])
    dst = np.ascontiguousarray(p1[matches[:, 1]])
    try:
        if model == "homography":
            matrix, mask = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, float(threshold), None, int(max_iters),
                                              float(confidence))  # fmt: skip
        else:
            matrix, mask = cv2.findFundamentalMat(
                src, dst, cv2.USAC_MAGSAC, float(threshold), float(confidence), int(max_iters)
            )
    except cv2.error:
        return failed
    if matrix is None or mask is None or matrix.shape != (3, 3) or not np.isfinite(matrix).all():
        return failed
    return GeometryResult(np.asarray(matrix, dtype=np.float64), mask.reshape(-1).astype(bool), model)
