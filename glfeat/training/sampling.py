"""The probabilistic feature extraction and matching of Section II-B (after DISK).

* :func:`sample_keypoints`: the score map is cut into ``cell x cell`` cells; in each cell one proposal is drawn from
  ``P_s = softmax(S^u)`` (eq. 4) and accepted with ``P_a = sigmoid(S^u_p)`` (eq. 5). Accepted keypoints keep
  ``log P_s + log P_a``, the log-probability of that decision.
* :class:`MatchDistribution`: ``P_A->B = softmax(-θ_M d)`` by rows of the descriptor distance matrix, ``P_B->A`` by
  columns, and the cycle-consistent ``P_A<->B = P_A->B * P_B->A`` (eq. 6).
* :func:`score_logits` / :func:`sampled_descriptors`: the network evaluated as the fast inference path does, with
  gradients: the score logit densely, the 128 descriptor channels only at the sampled keypoints.
"""

from __future__ import annotations

import copy
from typing import NamedTuple

import torch
import torch.nn.functional as F

from ..inference import bilinear, fast_descriptors, fast_logits
from ..network import GLFeatNet


class Keypoints(NamedTuple):
    """Accepted keypoints of one image.

    Attributes:
        xy: (N, 2) int64 pixel positions (x, y).
        logp: (N,) log-probability of each keypoint's sampling decision (proposal and acceptance).
    """

    xy: torch.Tensor
    logp: torch.Tensor


def tile(score: torch.Tensor, cell: int) -> torch.Tensor:
    """(B, H, W) -> (B, H/cell, W/cell, cell*cell), each cell's pixels in row-major order."""
    b, h, w = score.shape
    if h % cell or w % cell:
        raise ValueError(f"score map {h}x{w} is not divisible into {cell}x{cell} cells")
    return (
        score.reshape(b, h // cell, cell, w // cell, cell).permute(0, 1, 3, 2, 4).reshape(b, h // cell, w // cell, -1)
    )


def cell_log_probs(logits: torch.Tensor, cell: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-cell proposal and acceptance log-probabilities.

    Args:
        logits: (B, H, W) score logits ``S``.

    Returns:
        ``log P_s`` (B, h, w, cell*cell), log-softmax inside each cell (eq. 4), and the cell logits themselves, whose
        ``sigmoid`` is ``P_a`` (eq. 5).
    """
    tiles = tile(logits, cell)
    return F.log_softmax(tiles, dim=-1), tiles


def sample_keypoints(logits: torch.Tensor, cell: int, generator: torch.Generator | None = None) -> list[Keypoints]:
    """Draw one proposal per cell and accept it with the sigmoid of its logit (DISK's grid sampling).

    Args:
        logits: (B, H, W) score logits (with gradients for training).
        cell: cell side; H and W must be multiples of it.
        generator: random source (on the logits' device) for reproducible draws.

    Returns:
        one :class:`Keypoints` per image with only the accepted keypoints.
    """
    b = logits.shape[0]
    log_ps, tiles = cell_log_probs(logits, cell)
    gh, gw, k = log_ps.shape[1:]
    with torch.no_grad():
        probs = log_ps.detach().exp().reshape(-1, k)
        choice = torch.multinomial(probs, 1, generator=generator).reshape(b, gh, gw)
    proposal_logp = log_ps.gather(-1, choice[..., None])[..., 0]
    accept_logit = tiles.gather(-1, choice[..., None])[..., 0]
    with torch.no_grad():
        u = torch.rand(accept_logit.shape, generator=generator, device=logits.device, dtype=logits.dtype)
        accepted = u < torch.sigmoid(accept_logit.detach())
    # log P_a for accepted proposals; rejected ones are dropped (their reward is zero, so is their gradient)
    logp = proposal_logp + F.logsigmoid(accept_logit)
    cy = torch.arange(gh, device=logits.device)[:, None].expand(gh, gw)
    cx = torch.arange(gw, device=logits.device)[None, :].expand(gh, gw)
    out = []
    for i in range(b):
        m = accepted[i]
        ch = choice[i][m]
        x = cx[m] * cell + ch % cell
        y = cy[m] * cell + ch // cell
        out.append(Keypoints(torch.stack([x, y], dim=-1).long(), logp[i][m]))
    return out


def score_logits(net: GLFeatNet, levels: list[torch.Tensor]) -> torch.Tensor:
    """Dense score logits (B, H, W), equal to ``net(image).logits[:, 0]``: the fast path's
    :func:`glfeat.inference.fast_logits`, which is differentiable."""
    return fast_logits(net, levels)


def sampled_descriptors(net: GLFeatNet, levels: list[torch.Tensor], index: int, xy: torch.Tensor) -> torch.Tensor:
    """L2-normalised descriptors (N, D) of image ``index`` at integer pixels ``xy`` (N, 2), differentiable.

    The fast inference path (:func:`glfeat.inference.fast_descriptors`) specialised to integer pixels: there the
    dense map is ``sum_l W_l level_l(p * s_l)`` with ``s_l = (h_l - 1) / (H - 1)`` (``align_corners=True``
    upsampling), so each level is read once at the scaled position and projected by its slice of the head.
    """
    if xy.shape[0] == 0:
        return fast_descriptors(net, levels, index, xy.float())
    full_h, full_w = levels[0].shape[-2:]
    p = xy.to(levels[0].dtype)
    desc = None
    for level, weight in zip(levels, net.head_weights(), strict=True):
        h, w = level.shape[-2:]
        scale = p.new_tensor([(w - 1) / max(full_w - 1, 1), (h - 1) / max(full_h - 1, 1)])
        part = bilinear(level[index], p * scale) @ weight[:-1].t()
        desc = part if desc is None else desc + part
    return F.normalize(desc, dim=-1)


def distance_matrix(desc_a: torch.Tensor, desc_b: torch.Tensor) -> torch.Tensor:
    """Euclidean distances between unit descriptors, ``sqrt(2 - 2 a.b)`` (clamped away from 0 for the gradient)."""
    return torch.sqrt((2.0 - 2.0 * desc_a @ desc_b.t()).clamp(min=1e-6))


class MatchDistribution:
    """Cycle-consistent match distribution between the descriptors of two images (eq. 6).

    Attributes:
        logp_ab: (N, M) ``log P_A->B(j | i)``, log-softmax of ``-θ_M d`` along rows.
        logp_ba: (N, M) ``log P_B->A(i | j)``, log-softmax along columns.
    """

    def __init__(self, desc_a: torch.Tensor, desc_b: torch.Tensor, theta: float) -> None:
        if theta <= 0:
            raise ValueError(f"θ_M must be positive, got {theta!r}")
        affinity = -float(theta) * distance_matrix(desc_a, desc_b)
        self.theta = float(theta)
        self.logp_ab = F.log_softmax(affinity, dim=1)
        self.logp_ba = F.log_softmax(affinity, dim=0)

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.logp_ab.shape)  # type: ignore[return-value]

    def dense_logp(self) -> torch.Tensor:
        """``log P_A<->B(i <-> j)`` (N, M)."""
        return self.logp_ab + self.logp_ba

    def dense_p(self) -> torch.Tensor:
        """``P_A<->B(i <-> j) = P_A->B(j | i) P_B->A(i | j)`` (N, M)."""
        return self.dense_logp().exp()

    def mutual_argmax(self) -> torch.Tensor:
        """(K, 2) index pairs that are each other's most likely match (inference-style mutual NN)."""
        ab = self.logp_ab.argmax(dim=1)
        ba = self.logp_ba.argmax(dim=0)
        i = torch.arange(ab.shape[0], device=ab.device)
        keep = ba[ab] == i
        return torch.stack([i[keep], ab[keep]], dim=-1)


def calibrated(model: GLFeatNet, temperature: float) -> GLFeatNet:
    """A copy of the model whose score logit is divided by ``temperature`` (the head's score row scaled by 1/T).

    Training drives the score logits S of useful cells far up (P_a = sigmoid(S) -> 1), and float32 ``sigmoid``
    then ties many pixels at exactly 1.0, which breaks NMS and top-k at inference. ``S / T`` ranks pixels exactly as
    S does (the paper applies NMS to S itself) without saturating. ``temperature == 1`` returns the model itself.
    """
    if temperature == 1.0:
        return model
    out = copy.deepcopy(model)
    with torch.no_grad():
        out.convhead2.weight[-1].div_(float(temperature))
    if hasattr(model, "weights_name"):
        out.weights_name = f"{model.weights_name}/T{temperature:g}"
    return out
