"""Inference steps, each one small function: validate -> resize -> pad -> network -> detect -> describe -> map back.

Two ways to get the same keypoints and descriptors:

* the dense path (:func:`dense_maps_and_scores`): the network's ``forward`` builds the full 129-channel map, as in
  training; kept as the reference.
* the fast path (:func:`fast_logits` + :func:`fast_descriptors`): the fusion 1x1 conv is linear and commutes with
  bilinear upsampling, so the head is applied to every level at that level's own resolution. Only the score channel
  is computed densely; the 128 descriptor channels only at the keypoints, by interpolating each level exactly as
  ``align_corners=True`` upsampling followed by bilinear sampling would, gathering only the pixels that this reads.
  In eval mode on CPU the levels come from the fused encoder of :mod:`glfeat.fused`.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from .config import ExtractConfig
from .network import STRIDE, GLFeatNet


def image_to_tensor(image) -> torch.Tensor:
    """Validate one image and convert it to a (3, H, W) float32 tensor in [0, 1] on the host or its own device
    (not necessarily contiguous: an array's layout is kept, grayscale is expanded).

    Accepted: an H x W x 3 RGB or H x W grayscale numpy array (uint8, or float in [0, 1]), an H x W x 1 array, or a
    torch tensor shaped (3, H, W), (1, H, W), (H, W) or (1, 3, H, W) (uint8, or float in [0, 1]).

    Raises:
        TypeError: not an array or tensor.
        ValueError: wrong shape, channel count, dtype, empty image or non-finite / out-of-range values.
    """
    if isinstance(image, np.ndarray):
        arr = image
        if arr.ndim == 3 and arr.shape[2] == 1:
            arr = arr[:, :, 0]
        if arr.ndim == 2:
            arr = arr[:, :, None]
        elif arr.ndim != 3 or arr.shape[2] != 3:
            raise ValueError(
                f"image array must be H x W x 3 (RGB), H x W x 1 or H x W (grayscale), got shape {image.shape}"
            )
        t = torch.from_numpy(np.ascontiguousarray(arr)).permute(2, 0, 1)
    elif isinstance(image, torch.Tensor):
        t = image.detach()
        if t.ndim == 4 and t.shape[0] == 1:
            t = t[0]
        if t.ndim == 2:
            t = t[None]
        if t.ndim != 3 or t.shape[0] not in (1, 3):
            raise ValueError(
                f"image tensor must be (3, H, W), (1, H, W), (H, W) or (1, 3, H, W), got shape {tuple(image.shape)}"
            )
    else:
        raise TypeError(f"image must be a numpy array or a torch tensor, got {type(image).__name__}")

    if t.shape[1] == 0 or t.shape[2] == 0:
        raise ValueError(f"image is empty: {t.shape[1]} x {t.shape[2]} pixels")
    if t.dtype == torch.uint8:
        t = t.float().div_(255.0)  # keeps an H x W x 3 array's pixel-major layout: pad_batch writes channels-last
    elif t.dtype.is_floating_point:
        t = t.float()
        if not bool(torch.isfinite(t).all()):
            raise ValueError("image contains NaN or infinite values")
        lo, hi = float(t.min()), float(t.max())
        if lo < 0.0 or hi > 1.0:
            raise ValueError(f"float images must lie in [0, 1], got values in [{lo:.4g}, {hi:.4g}]; pass uint8 pixels")
    else:
        raise ValueError(f"image dtype must be uint8 or floating point in [0, 1], got {t.dtype}")
    if t.shape[0] == 1:
        t = t.expand(3, -1, -1)
    return t


def resize_long_edge(image: torch.Tensor, long_edge: int | None) -> tuple[torch.Tensor, tuple[float, float]]:
    """Resize a (3, H, W) image so that max(H, W) == long_edge (antialiased bilinear).

    Returns:
        the resized image and the scale ``(sx, sy)`` from resized pixels to original pixels.
    """
    return _resize_to(image, *resized_size(*image.shape[-2:], long_edge))


def resize_by(image: torch.Tensor, factor: float) -> tuple[torch.Tensor, tuple[float, float]]:
    """Resize a (3, H, W) image by ``factor`` (antialiased bilinear; each side rounded, at least 1 pixel).

    Returns:
        the resized image and the scale ``(sx, sy)`` from its pixels to the input's pixels.
    """
    h, w = image.shape[-2:]
    return _resize_to(image, max(1, round(h * factor)), max(1, round(w * factor)))


def _resize_to(image: torch.Tensor, nh: int, nw: int) -> tuple[torch.Tensor, tuple[float, float]]:
    h, w = image.shape[-2:]
    if (nh, nw) == (h, w):
        return image, (1.0, 1.0)
    out = F.interpolate(image[None], size=(nh, nw), mode="bilinear", align_corners=False, antialias=True)[0]
    return out.clamp_(0.0, 1.0), (w / nw, h / nh)


def resized_size(height: int, width: int, long_edge: int | None) -> tuple[int, int]:
    """``(height, width)`` after :func:`resize_long_edge` (unchanged when ``long_edge`` is None or already met)."""
    if long_edge is None or max(height, width) == long_edge:
        return height, width
    s = long_edge / max(height, width)
    return max(1, round(height * s)), max(1, round(width * s))


def padded_size(height: int, width: int) -> tuple[int, int]:
    """The network input size for an image: each side rounded up to a multiple of 32."""
    return math.ceil(height / STRIDE) * STRIDE, math.ceil(width / STRIDE) * STRIDE


def pad_batch(images: list[torch.Tensor]) -> torch.Tensor:
    """Zero-pad (bottom, right) each (3, H, W) image to its multiple-of-32 size and stack them, channels-last
    (the layout the encoder runs in), with one copy of each image.

    Raises:
        ValueError: the images do not share one padded size (batch only such images: each must see exactly the
            padding it would see alone).
    """
    sizes = {padded_size(*im.shape[-2:]) for im in images}
    if len(sizes) != 1:
        raise ValueError(f"pad_batch needs images of one padded size, got {sorted(sizes)}")
    ph, pw = sizes.pop()
    first = images[0]
    out = torch.empty((len(images), first.shape[0], ph, pw), dtype=first.dtype, device=first.device)
    out = out.contiguous(memory_format=torch.channels_last)
    for b, im in enumerate(images):
        h, w = im.shape[-2:]
        out[b, :, :h, :w] = im
        out[b, :, h:] = 0
        out[b, :, :h, w:] = 0
    return out


def fast_logits(net: GLFeatNet, levels: list[torch.Tensor]) -> torch.Tensor:
    """Score logits (B, H, W), from the head's score row applied at each level's own resolution."""
    size = levels[0].shape[-2:]
    logit = None
    for level, weight in zip(levels, net.head_weights(), strict=True):
        s = F.conv2d(level, weight[-1:, :, None, None].to(level.dtype)).float()
        if s.shape[-2:] != size:
            s = F.interpolate(s, size=size, mode="bilinear", align_corners=True)
        logit = s if logit is None else logit + s
    return logit[:, 0]


def fast_scores(net: GLFeatNet, levels: list[torch.Tensor]) -> torch.Tensor:
    """Score map (B, H, W) after the sigmoid (the paper's heatmap S)."""
    return torch.sigmoid(fast_logits(net, levels))


def _corners(x: torch.Tensor, y: torch.Tensor, w: int, h: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The four integer neighbours of continuous positions (x, y) of a w x h grid (clamped to it), as flat indices
    (4, ...) ``y * w + x`` and their bilinear weights (4, ...)."""
    x = x.clamp(0, w - 1)
    y = y.clamp(0, h - 1)
    x0 = x.floor().clamp(max=max(w - 2, 0))
    y0 = y.floor().clamp(max=max(h - 2, 0))
    fx, fy = x - x0, y - y0
    xi0, yi0 = x0.long(), y0.long()
    xi1, yi1 = (xi0 + 1).clamp(max=w - 1), (yi0 + 1).clamp(max=h - 1)
    idx = torch.stack([yi0 * w + xi0, yi0 * w + xi1, yi1 * w + xi0, yi1 * w + xi1])
    wts = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy])
    return idx, wts


def _mix(feat: torch.Tensor, idx: torch.Tensor, wts: torch.Tensor) -> torch.Tensor:
    """``sum_k wts[k, n] * feat[:, idx[k, n]]`` (N, C) for a (C, h, w) map, reading only those pixels.

    A channels-last map (inference) is a (h * w, C) table already: one ``embedding_bag`` (weighted sum of rows)
    does the gather and the mixing. Otherwise (training) the pixels are gathered per channel and mixed by a batched
    matmul. The result has the map's dtype (a bfloat16 map is mixed with bfloat16 weights, float32 accumulation,
    rather than casting every gathered value). Differentiable.
    """
    c, h, w = feat.shape
    k, n = idx.shape
    if feat.stride(0) == 1 and feat.stride(2) == c:
        table = feat.permute(1, 2, 0).reshape(h * w, c)
        bags = idx.t().contiguous()
        return F.embedding_bag(bags, table, per_sample_weights=wts.t().to(feat.dtype).contiguous(), mode="sum")
    vals = feat.reshape(c, h * w).index_select(1, idx.t().reshape(-1)).t()  # pixel-major: a bag's K rows adjacent
    weights = wts.t().to(feat.dtype).contiguous()[:, None, :]
    return torch.bmm(weights, vals.reshape(n, k, c))[:, 0]


def bilinear(feat: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Bilinear values (N, C) of feat (C, h, w) at continuous pixel positions xy (N, 2) of its own grid, float32.

    ``grid_sample(..., align_corners=True)`` for positions inside the map (others are clamped to it), from the four
    gathered neighbours of each position (:func:`_mix`). Differentiable (training samples its descriptors with it).
    """
    xy = xy.float()
    idx, wts = _corners(xy[:, 0], xy[:, 1], feat.shape[-1], feat.shape[-2])
    return _mix(feat, idx, wts).float()


def _coarse_taps(
    p0: torch.Tensor, w0: torch.Tensor, p1: torch.Tensor, w1: torch.Tensor, scale: float, size: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """One axis of a coarser level: two full-resolution taps (integer positions p0 <= p1 = p0 or p0 + 1, weights
    w0, w1) read that level bilinearly at ``p * scale`` (scale <= 1); together they touch at most 3 consecutive
    level pixels. Returns their indices (3, N) and summed weights (3, N)."""
    u0, u1 = p0 * scale, p1 * scale
    base = u0.floor().clamp(max=size - 1)
    wts = u0.new_zeros((3, u0.shape[0]))
    for u, wt in ((u0, w0), (u1, w1)):
        f = u.floor().clamp(max=size - 1)
        frac = u - f
        c = (f - base).long()[None]  # 0 or 1
        wts.scatter_add_(0, c, (wt * (1 - frac))[None])
        wts.scatter_add_(0, c + 1, (wt * frac)[None])
    b = base.long()
    return torch.stack([b, b + 1, b + 2]).clamp(max=size - 1), wts


def fast_descriptors(net: GLFeatNet, levels: list[torch.Tensor], index: int, keypoints: torch.Tensor) -> torch.Tensor:
    """Descriptors at keypoints of image ``index``, equal to bilinear sampling of the dense raw map, L2-normalised.

    The dense map at an integer pixel p is ``sum_l W_l up_l(level_l)(p)``, where ``up_l`` (bilinear,
    ``align_corners=True``) reads level l at ``p * (h_l - 1) / (H - 1)``. Sampling it bilinearly at a sub-pixel
    keypoint mixes its four integer neighbours, which read a coarser level at 3 x 3 pixels at most (bilinear is
    separable): everything is linear, so each level's pixels are mixed first (32 channels) and the four mixtures
    projected by the head at once.

    Args:
        keypoints: (N, 2) float (x, y) in network-input pixels.

    Returns:
        (N, D) float32 unit vectors.
    """
    if keypoints.shape[0] == 0:
        return keypoints.new_zeros((0, net.config.descriptor_dim), dtype=torch.float32)
    taps = _level_taps(levels, keypoints)
    mixed = torch.cat([_mix(level[index], idx, wts) for level, (idx, wts) in zip(levels, taps, strict=True)], dim=1)
    return _project(net, mixed)


def describe_batch(
    net: GLFeatNet, levels: list[torch.Tensor], image: torch.Tensor, keypoints: torch.Tensor, counts: list[int]
) -> torch.Tensor:
    """:func:`fast_descriptors` of the keypoints of a whole batch (as :func:`detect_batch` returns them): one
    gather per level over the batch; the head's projection per image, so that each image's descriptors equal
    ``fast_descriptors`` of that image alone.

    Args:
        image: (N,) int64 index in ``levels`` of each keypoint's image, in increasing order.
        keypoints: (N, 2) float (x, y) in network-input pixels.
        counts: keypoints per image (their sum is N).

    Returns:
        (N, D) float32 unit vectors.
    """
    if keypoints.shape[0] == 0:
        return keypoints.new_zeros((0, net.config.descriptor_dim), dtype=torch.float32)
    mixed = []
    for level, (idx, wts) in zip(levels, _level_taps(levels, keypoints), strict=True):
        n, c, h, w = level.shape
        table = level.permute(0, 2, 3, 1).reshape(n * h * w, c)  # a view of a channels-last map
        bags = (idx + image[None] * (h * w)).t().contiguous()
        mixed.append(F.embedding_bag(bags, table, per_sample_weights=wts.t().to(table.dtype).contiguous(), mode="sum"))
    mixed = torch.cat(mixed, dim=1)
    return torch.cat([_project(net, part) for part in torch.split(mixed, counts)])


def _level_taps(levels: list[torch.Tensor], keypoints: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """For each level, the flat pixel indices (K, N) in that level's (h, w) grid and bilinear weights (K, N) that
    sampling the dense map at the keypoints reads: 4 taps at full resolution, at most 9 on a coarser level."""
    full_h, full_w = levels[0].shape[-2:]
    xy = keypoints.float()
    x = xy[:, 0].clamp(0, full_w - 1)
    y = xy[:, 1].clamp(0, full_h - 1)
    x0, y0 = x.floor(), y.floor()
    fx, fy = x - x0, y - y0
    x1, y1 = (x0 + 1).clamp(max=full_w - 1), (y0 + 1).clamp(max=full_h - 1)
    taps = []
    for li, level in enumerate(levels):
        h, w = level.shape[-2:]
        if li == 0:
            taps.append(_corners(x, y, w, h))
            continue
        sx = (w - 1) / (full_w - 1) if full_w > 1 else 0.0
        sy = (h - 1) / (full_h - 1) if full_h > 1 else 0.0
        cols, wx = _coarse_taps(x0, 1 - fx, x1, fx, sx, w)
        rows, wy = _coarse_taps(y0, 1 - fy, y1, fy, sy, h)
        taps.append(((rows[:, None] * w + cols[None]).reshape(9, -1), (wy[:, None] * wx[None]).reshape(9, -1)))
    return taps


def _project(net: GLFeatNet, mixed: torch.Tensor) -> torch.Tensor:
    """The head's descriptor rows applied to mixed level features (N, 4 * fusion_channels): (N, D) unit vectors."""
    head = net.convhead2.weight[: net.config.descriptor_dim, :, 0, 0].to(mixed.dtype)
    return F.normalize((mixed @ head.t()).float(), dim=-1)


def dense_descriptors(raw: torch.Tensor, keypoints: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of a dense raw descriptor map (D, H, W) at keypoints (N, 2), L2-normalised: (N, D)."""
    if keypoints.shape[0] == 0:
        return raw.new_zeros((0, raw.shape[0]), dtype=torch.float32)
    return F.normalize(bilinear(raw, keypoints), dim=-1)


def detect(
    logits: torch.Tensor, config: ExtractConfig, probs: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Keypoints of one score map: NMS, border removal, threshold, top-k, optional sub-pixel refinement.

    NMS and ranking use the logits: ``sigmoid`` is monotonic, so the order is the same, but in float32 it rounds to
    exactly 1.0 above a logit of ~16.6, and trained detectors push their best logits there; ranking on the rounded
    scores would tie whole patches. Threshold, returned scores and the sub-pixel soft-argmax use ``sigmoid(logits)``.
    Equal logits rank in raster order (the sort is stable), so the result does not depend on the sort's algorithm.

    Args:
        logits: (H, W) score logits of the (unpadded) image.
        probs: ``sigmoid(logits)`` when the caller has it (the batched path computes it once for a whole batch;
            passing the same map makes both paths read identical scores).

    Returns:
        keypoints (N, 2) float32 (x, y) in pixels of that map, and their scores (N,) in [0, 1], best first.
    """
    h, w = logits.shape
    r = config.nms_radius
    s = logits.float()
    probs = torch.sigmoid(s) if probs is None else probs.float()
    peaks = s == _window_max(s, r) if r > 0 else torch.ones_like(s, dtype=torch.bool)
    b = config.remove_borders
    if b > 0:
        peaks[:b] = False
        peaks[-b:] = False
        peaks[:, :b] = False
        peaks[:, -b:] = False
    if config.detection_threshold > 0:
        peaks &= probs > config.detection_threshold
    ys, xs = torch.nonzero(peaks, as_tuple=True)
    order = torch.sort(s[ys, xs], descending=True, stable=True).indices[: config.keypoint_limit]
    ys, xs = ys[order], xs[order]
    kp = torch.stack([xs, ys], dim=-1).float()
    if config.subpixel and r > 0 and kp.shape[0] > 0:
        padded = F.pad(probs, (r, r, r, r))  # outside the map: score 0
        kp = kp + _soft_argmax_offsets(padded.reshape(-1), w + 2 * r, ys, xs, r, config.subpixel_temperature)
        kp[:, 0].clamp_(0, w - 1)
        kp[:, 1].clamp_(0, h - 1)
    return kp, probs[ys, xs]


def detection_key(config: ExtractConfig) -> tuple:
    """The options that :func:`detect_batch` needs to be shared by a batch's images."""
    return (
        config.nms_radius,
        config.remove_borders,
        config.detection_threshold,
        config.keypoint_limit,
        config.subpixel,
        config.subpixel_temperature,
    )


def detect_batch(
    logits: torch.Tensor, sizes: list[tuple[int, int]], config: ExtractConfig, probs: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`detect` for a whole padded batch in a few tensor ops on its device, with no host synchronisation
    besides the one ``nonzero`` needs for its size.

    Each image ``b`` is the top-left ``sizes[b]`` of its map; the rest of the map is padding and never yields a
    keypoint nor enters a window. Every image gets the same result as :func:`detect` of its own crop given the same
    ``probs`` (``tests/test_detect_batch.py``).

    Args:
        logits: (B, H, W) score logits of a padded batch.
        sizes: ``(height, width)`` of each image, at most ``(H, W)``.
        config: the detection options, shared by the batch (:func:`detection_key`).
        probs: ``sigmoid(logits)`` when the caller has it.

    Returns:
        ``(image, keypoints, scores)``: the image index (N,) int64, in increasing order; keypoints (N, 2) float32
        (x, y); scores (N,) float32, best first within each image.
    """
    n, H, W = logits.shape
    dev = logits.device
    r, b = config.nms_radius, config.remove_borders
    s = logits.float()
    probs = torch.sigmoid(s) if probs is None else probs.float()
    hs = torch.tensor([h for h, _ in sizes], device=dev)[:, None, None]
    ws = torch.tensor([w for _, w in sizes], device=dev)[:, None, None]
    rows = torch.arange(H, device=dev)[None, :, None]
    cols = torch.arange(W, device=dev)[None, None, :]
    inside = (rows < hs) & (cols < ws)
    s = s.masked_fill(~inside, -math.inf)
    peaks = s == F.max_pool2d(s[:, None], 2 * r + 1, stride=1, padding=r)[:, 0] if r > 0 else inside.clone()
    peaks &= (rows >= b) & (rows < hs - b) & (cols >= b) & (cols < ws - b)
    if config.detection_threshold > 0:
        peaks &= probs > config.detection_threshold
    image, ys, xs = torch.nonzero(peaks, as_tuple=True)  # raster order within each image
    vals = s[image, ys, xs]
    order = torch.sort(vals, descending=True, stable=True).indices
    order = order[torch.sort(image[order], stable=True).indices]  # by image, best first, ties in raster order
    image, ys, xs = image[order], ys[order], xs[order]
    if config.keypoint_limit is not None:
        counts = torch.bincount(image, minlength=n)
        starts = torch.cumsum(counts, 0) - counts
        keep = torch.arange(image.shape[0], device=dev) - starts[image] < config.keypoint_limit
        image, ys, xs = image[keep], ys[keep], xs[keep]
    kp = torch.stack([xs, ys], dim=-1).float()
    if config.subpixel and r > 0 and kp.shape[0] > 0:
        padded = F.pad(probs.masked_fill(~inside, 0.0), (r, r, r, r))
        flat_ys = image * (H + 2 * r) + ys  # rows of the stacked padded maps
        kp = kp + _soft_argmax_offsets(padded.reshape(-1), W + 2 * r, flat_ys, xs, r, config.subpixel_temperature)
        kp = torch.maximum(kp, kp.new_zeros(()))
        kp = torch.minimum(kp, torch.stack([ws.flatten()[image] - 1, hs.flatten()[image] - 1], dim=-1).float())
    return image, kp, probs[image, ys, xs]


def _window_max(s: torch.Tensor, r: int) -> torch.Tensor:
    """Max over each pixel's (2r+1)^2 window (outside the map counts as -inf).

    On CPU OpenCV's dilation gives the same values as ``max_pool2d`` in a fraction of its time.
    """
    if s.device.type == "cpu":
        kernel = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
        return torch.from_numpy(
            cv2.dilate(s.contiguous().numpy(), kernel, borderType=cv2.BORDER_CONSTANT, borderValue=-np.inf)
        )
    return F.max_pool2d(s[None, None], 2 * r + 1, stride=1, padding=r)[0, 0]


def _soft_argmax_offsets(
    flat: torch.Tensor, pitch: int, ys: torch.Tensor, xs: torch.Tensor, r: int, t: float
) -> torch.Tensor:
    """Soft-argmax (temperature t) of the scores in each peak's (2r+1)^2 window, as an (x, y) offset (N, 2).

    ``flat`` is a score map padded by ``r`` on every side with zeros (outside the image: score 0), flattened with
    row ``pitch``; ``(xs, ys)`` are the peaks in unpadded pixels. Only the windows are read (one flat gather); each
    row is reduced on its own, so a peak's offset does not depend on the other peaks computed with it.
    """
    d = torch.arange(2 * r + 1, device=flat.device)
    window = (d[:, None] * pitch + d[None]).reshape(-1)  # (K,) flat offsets from the window's top-left pixel
    patch = flat[(ys * pitch + xs)[:, None] + window[None]]  # (N, K)
    weight = torch.softmax((patch - patch.max(dim=1, keepdim=True).values) / t, dim=1)
    dx = (d - r).to(weight.dtype).repeat(2 * r + 1)  # (K,): the window's x offsets, row by row
    dy = (d - r).to(weight.dtype).repeat_interleave(2 * r + 1)
    return torch.stack([(weight * dx).sum(1), (weight * dy).sum(1)], dim=-1)


def map_to_original(keypoints: torch.Tensor, scale: tuple[float, float] | torch.Tensor) -> torch.Tensor:
    """Keypoints in resized pixels -> original pixels, pixel centres at integers: ``(kp + 0.5) * s - 0.5``.

    ``scale`` is one ``(sx, sy)`` for every keypoint, or an (N, 2) tensor of each keypoint's own (a batch of images
    resized differently). Keypoints whose scale is (1, 1) are returned as they are (the formula would round them).
    """
    if not isinstance(scale, torch.Tensor):
        return keypoints if scale == (1.0, 1.0) else (keypoints + 0.5) * keypoints.new_tensor(scale) - 0.5
    unscaled = (scale == 1.0).all(dim=1, keepdim=True)
    return torch.where(unscaled, keypoints, (keypoints + 0.5) * scale - 0.5)
