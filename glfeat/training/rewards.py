"""Match annotation, rewards and the policy-gradient loss (Section II-B; DISK's estimator).

Annotation decides, for every pair (i, j) of keypoints of images A and B, whether matching them is correct:

* :func:`epipolar_correct` (eq. 7, after CASP): each point lies within ε of the epipolar line of the other, from
  the ground-truth fundamental matrix.
* :func:`homography_correct`: the symmetric reprojection error through the known homography is <= ε.

:func:`reward_matrix` turns that into ``R_ij = λ_tp`` (correct) or ``λ_fp`` (wrong), and :func:`reinforce_loss` is
DISK's gradient estimator of the expected reward of a pair,

    E[R] = sum_ij P_ij R_ij + λ_kp (N_A + N_B),

whose gradient is estimated by the surrogate ``sum_ij R_ij P_ij (log P_ij + log p_i + log p_j)
+ λ_kp (sum_i log p_i + sum_j log p_j)`` with ``P_ij`` (the cycle-consistent match probability) held constant:
the ``log P_ij`` part is the exact gradient of the expected match reward for the sampled keypoints, and the
keypoint log-probabilities ``log p`` carry the REINFORCE (score-function) gradient into the detector.
"""

from __future__ import annotations

import numpy as np
import torch

from .sampling import MatchDistribution


# -------------------------------------------------------------------------------------------------- geometry
def skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]], dtype=np.float64)


def relative_pose(cam_a, cam_b) -> tuple[np.ndarray, np.ndarray]:
    """(R_ab, t_ab) with ``x_b = R_ab x_a + t_ab`` in camera coordinates (cameras with R camera-to-world, C)."""
    r_ab = cam_b.R.T @ cam_a.R
    t_ab = cam_b.R.T @ (cam_a.C - cam_b.C)
    return r_ab, t_ab


def fundamental_from_cameras(cam_a, cam_b) -> np.ndarray:
    """Fundamental matrix ``F_ab`` (``x_b^T F x_a = 0``) from two cameras with K, R (camera-to-world), C."""
    r_ab, t_ab = relative_pose(cam_a, cam_b)
    e = skew(t_ab) @ r_ab
    f = np.linalg.inv(cam_b.K).T @ e @ np.linalg.inv(cam_a.K)
    return f / np.linalg.norm(f)


def _homogeneous(xy: torch.Tensor) -> torch.Tensor:
    xy = xy.to(torch.float64)
    return torch.cat([xy, torch.ones_like(xy[:, :1])], dim=1)


def epipolar_distances(xy_a: torch.Tensor, xy_b: torch.Tensor, f_ab: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Point-to-epipolar-line distances for all pairs.

    Returns:
        (N, M) ``dist(p_b^j, l(p_a^i))`` in image B and (N, M) ``dist(p_a^i, l(p_b^j))`` in image A, in pixels.
    """
    f = f_ab.to(device=xy_a.device, dtype=torch.float64)
    ha, hb = _homogeneous(xy_a), _homogeneous(xy_b)
    lines_b = ha @ f.t()  # (N, 3): l_b = F x_a
    lines_a = hb @ f  # (M, 3): l_a = F^T x_b
    num = lines_b @ hb.t()  # (N, M) = x_b^T F x_a
    d_in_b = num.abs() / lines_b[:, :2].norm(dim=1).clamp(min=1e-12)[:, None]
    d_in_a = num.abs() / lines_a[:, :2].norm(dim=1).clamp(min=1e-12)[None, :]
    return d_in_b, d_in_a


def epipolar_correct(xy_a: torch.Tensor, xy_b: torch.Tensor, f_ab: torch.Tensor, eps: float) -> torch.Tensor:
    """(N, M) bool: eq. 7, ``dist(p_a, l_b) <= ε and dist(p_b, l_a) <= ε``."""
    d_b, d_a = epipolar_distances(xy_a, xy_b, f_ab)
    return (d_b <= eps) & (d_a <= eps)


def project(xy: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """Points (N, 2) through a homography; points mapped to or behind infinity become NaN."""
    q = _homogeneous(xy) @ h.to(device=xy.device, dtype=torch.float64).t()
    w = q[:, 2:]
    out = q[:, :2] / w
    return torch.where(w > 1e-12, out, torch.full_like(out, float("nan")))


def homography_errors(xy_a: torch.Tensor, xy_b: torch.Tensor, h_ab: torch.Tensor) -> torch.Tensor:
    """(N, M) symmetric reprojection error ``max(|H p_a - p_b|, |H^-1 p_b - p_a|)`` (NaN -> inf)."""
    h = h_ab.to(torch.float64)
    pa_in_b = project(xy_a, h)
    pb_in_a = project(xy_b, torch.linalg.inv(h))
    e_b = torch.cdist(pa_in_b, xy_b.to(torch.float64))
    e_a = torch.cdist(xy_a.to(torch.float64), pb_in_a)
    err = torch.maximum(e_b, e_a)
    return torch.nan_to_num(err, nan=float("inf"))


def homography_correct(xy_a: torch.Tensor, xy_b: torch.Tensor, h_ab: torch.Tensor, eps: float) -> torch.Tensor:
    """(N, M) bool: the symmetric reprojection error through ``H_ab`` is <= ε."""
    return homography_errors(xy_a, xy_b, h_ab) <= eps


def annotate(kind: str, xy_a: torch.Tensor, xy_b: torch.Tensor, geometry: torch.Tensor, eps: float) -> torch.Tensor:
    """Correctness of all keypoint pairs of a view pair: ``kind`` is ``"homography"`` or ``"epipolar"``."""
    if kind == "homography":
        return homography_correct(xy_a, xy_b, geometry, eps)
    if kind == "epipolar":
        return epipolar_correct(xy_a, xy_b, geometry, eps)
    raise ValueError(f"unknown annotation kind {kind!r}; expected 'homography' or 'epipolar'")


# --------------------------------------------------------------------------------------------------- rewards
def reward_matrix(correct: torch.Tensor, lambda_tp: float, lambda_fp: float) -> torch.Tensor:
    """(N, M) float: ``λ_tp`` where the match is correct, ``λ_fp`` where it is wrong."""
    if lambda_tp <= 0:
        raise ValueError(f"λ_tp must be positive, got {lambda_tp!r}")
    if lambda_fp > 0:
        raise ValueError(f"λ_fp must be <= 0 (zero only during the warm-up ramp), got {lambda_fp!r}")
    tp = torch.tensor(float(lambda_tp), device=correct.device)
    fp = torch.tensor(float(lambda_fp), device=correct.device)
    return torch.where(correct, tp, fp)


def reinforce_loss(
    match: MatchDistribution,
    rewards: torch.Tensor,
    logp_a: torch.Tensor,
    logp_b: torch.Tensor,
    lambda_kp: float,
) -> tuple[torch.Tensor, dict[str, float]]:
    """DISK's policy-gradient loss for one image pair (minimise it to maximise the expected reward).

    Args:
        match: the match distribution of the pair's sampled descriptors.
        rewards: (N, M) reward of each possible match (:func:`reward_matrix`); no gradient.
        logp_a, logp_b: (N,), (M,) log-probabilities of the accepted keypoints.
        lambda_kp: reward of every accepted keypoint (<= 0).

    Returns:
        the loss (a scalar tensor) and statistics: ``reward`` (the expected reward), ``matches`` (expected number of
        cycle-consistent matches), ``tp`` (expected correct matches), ``keypoints`` (N + M).
    """
    if lambda_kp > 0:
        raise ValueError(f"λ_kp must be <= 0, got {lambda_kp!r}")
    if rewards.shape != match.shape:
        raise ValueError(f"reward matrix {tuple(rewards.shape)} does not match the pair {match.shape}")
    rewards = rewards.detach().to(match.logp_ab.dtype)
    dense_logp = match.dense_logp()
    with torch.no_grad():
        p = dense_logp.exp()
    kps_logp = logp_a[:, None] + logp_b[None, :]
    reinforce = (rewards * p * (dense_logp + kps_logp)).sum()
    kp_term = lambda_kp * (logp_a.sum() + logp_b.sum())
    loss = -(reinforce + kp_term)
    n_kp = int(logp_a.shape[0] + logp_b.shape[0])
    with torch.no_grad():
        expected = float((p * rewards).sum()) + lambda_kp * n_kp
        matches = float(p.sum())
        tp = float((p * (rewards > 0)).sum())
    return loss, {"reward": expected, "matches": matches, "tp": tp, "keypoints": float(n_kp)}
