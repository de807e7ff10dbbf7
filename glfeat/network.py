"""The GLFeat network (Section II-A of the paper), as a trainable ``nn.Module``.

FEM (ALIKE-N encoder) -> GEM (2-D sinusoidal positional embedding + non-local block on F4) -> FFM (per-level 1x1 conv,
ReLU, bilinear upsampling with ``align_corners=True`` to full resolution, concatenation, 1x1 conv to 129 channels).

``forward`` returns the dense maps used for training. Inference (``glfeat.model``) uses :meth:`GLFeatNet.levels`
and the split head so that the 128 descriptor channels are only computed at keypoints.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from .config import GLFeatConfig

#: Each level's resolution relative to the input: F1 at H, F2 at H/2, F3 at H/8, F4 at H/32.
LEVEL_STRIDES = (1, 2, 8, 32)
#: The input height and width must be multiples of this (the model pads and crops back).
STRIDE = 32


class DenseMaps(NamedTuple):
    """Dense network output for a batch.

    Attributes:
        descriptors: (B, D, H, W) raw descriptors (not normalised; L2-normalise along dim 1 to use them).
        logits: (B, 1, H, W) score logits; ``sigmoid(logits)`` is the score map of the paper.
    """

    descriptors: torch.Tensor
    logits: torch.Tensor


def fold_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> tuple[torch.Tensor, torch.Tensor]:
    """Weight and bias of the one convolution equal to ``bn(conv(x))`` with BatchNorm's running statistics."""
    scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
    weight = conv.weight * scale[:, None, None, None]
    bias = bn.bias - bn.running_mean * scale
    if conv.bias is not None:
        bias = bias + conv.bias * scale
    return weight, bias


def conv_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d, x: torch.Tensor) -> torch.Tensor:
    """``bn(conv(x))``; in eval mode BatchNorm is folded into the convolution (one pass over the map, not two)."""
    if bn.training:
        return bn(conv(x))
    return F.conv2d(x, *fold_bn(conv, bn), conv.stride, conv.padding)


class ConvBlock(nn.Module):
    """conv3x3 -> BN -> ReLU -> conv3x3 -> BN -> ReLU (FEM's first block, full resolution)."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.relu(conv_bn(self.conv1, self.bn1, x))
        return F.relu(conv_bn(self.conv2, self.bn2, x))


class ResBlock(nn.Module):
    """Basic residual block (He et al.) with a biased 1x1 projection on the identity path."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = nn.Conv2d(cin, cout, 1, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(conv_bn(self.conv1, self.bn1, x))
        out = conv_bn(self.conv2, self.bn2, out)
        return F.relu(out + self.downsample(x))


def sinusoidal_embedding_2d(channels: int, height: int, width: int, device=None, dtype=None) -> torch.Tensor:
    """The 2-D absolute sinusoidal positional embedding of eq. 3 (LoFTR's form).

    Channel ``4k`` is ``sin(w_k x)``, ``4k+1`` ``cos(w_k x)``, ``4k+2`` ``sin(w_k y)``, ``4k+3`` ``cos(w_k y)``, with
    ``w_k = 10000^(-2k / (C/2))`` and positions counted from 1 in cells of the map.

    Returns:
        (C, height, width) tensor.
    """
    k = torch.arange(channels // 4, device=device, dtype=torch.float32)
    omega = torch.exp(k * (-2.0 * math.log(10000.0) / (channels // 2)))
    x = torch.arange(1, width + 1, device=device, dtype=torch.float32)
    y = torch.arange(1, height + 1, device=device, dtype=torch.float32)
    wx = omega[:, None] * x[None, :]  # (C/4, W)
    wy = omega[:, None] * y[None, :]  # (C/4, H)
    pe = torch.empty(channels // 4, 4, height, width, device=device, dtype=torch.float32)
    pe[:, 0] = torch.sin(wx)[:, None, :]
    pe[:, 1] = torch.cos(wx)[:, None, :]
    pe[:, 2] = torch.sin(wy)[:, :, None]
    pe[:, 3] = torch.cos(wy)[:, :, None]
    return pe.reshape(channels, height, width).to(dtype or torch.float32)


class NonLocalBlock(nn.Module):
    """The non-local block of eq. 2: ``F_g = BN(W_x softmax(Theta^T Phi) G^T)^T + X``.

    theta, phi and g are 1x1 convs from c to c/2; ``W_x`` lifts back to c and is followed by BatchNorm whose scale is
    initialised to zero (Wang et al.), so a freshly built block is the identity.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        inner = channels // 2
        self.theta = nn.Conv2d(channels, inner, 1)
        self.phi = nn.Conv2d(channels, inner, 1)
        self.g = nn.Conv2d(channels, inner, 1)
        self.w_x = nn.Conv2d(inner, channels, 1)
        self.bn = nn.BatchNorm2d(channels)
        nn.init.zeros_(self.bn.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        theta = self.theta(x).flatten(2)  # (B, c/2, N)
        phi = self.phi(x).flatten(2)
        g = self.g(x).flatten(2)
        attention = torch.softmax(theta.transpose(1, 2) @ phi, dim=-1)  # (B, N, N), rows sum to one
        y = (attention @ g.transpose(1, 2)).transpose(1, 2).reshape(b, c // 2, h, w)
        return self.bn(self.w_x(y)) + x


class GlobalEnhancement(nn.Module):
    """GEM: add the positional embedding, then the non-local block (Section II-A)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.channels = channels
        self.non_local = NonLocalBlock(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pe = sinusoidal_embedding_2d(self.channels, x.shape[2], x.shape[3], device=x.device, dtype=x.dtype)
        return self.non_local(x + pe)


class GLFeatNet(nn.Module):
    """The whole network. Input: (B, 3, H, W) RGB in [0, 1], H and W multiples of 32.

    Parameter names of the FEM and FFM are ALIKE-N's own (``block1..4``, ``conv1..4``, ``convhead2``), so an ALIKE-N
    checkpoint maps onto ``GLFeatNet(GLFeatConfig(gem=False))`` one to one; the GEM lives under ``gem.``.
    """

    def __init__(self, config: GLFeatConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or GLFeatConfig()
        c1, c2, c3, c4 = config.channels
        f = config.fusion_channels
        self.block1 = ConvBlock(3, c1)
        self.block2 = ResBlock(c1, c2)
        self.block3 = ResBlock(c2, c3)
        self.block4 = ResBlock(c3, c4)
        self.gem = GlobalEnhancement(c4) if config.gem else None
        self.conv1 = nn.Conv2d(c1, f, 1, bias=False)
        self.conv2 = nn.Conv2d(c2, f, 1, bias=False)
        self.conv3 = nn.Conv2d(c3, f, 1, bias=False)
        self.conv4 = nn.Conv2d(c4, f, 1, bias=False)
        self.convhead2 = nn.Conv2d(4 * f, config.descriptor_dim + 1, 1, bias=False)

    def levels(self, image: torch.Tensor) -> list[torch.Tensor]:
        """The four fusion inputs ``ReLU(conv_i(F_i))`` at their own resolutions (strides 1, 2, 8, 32).

        Args:
            image: (B, 3, H, W), H and W multiples of 32.

        Returns:
            four tensors of shape (B, fusion_channels, H/s, W/s) for s in ``LEVEL_STRIDES``.
        """
        h, w = image.shape[-2:]
        if h % STRIDE or w % STRIDE:
            raise ValueError(f"GLFeatNet needs H and W divisible by {STRIDE}, got {h}x{w} (GLFeat.extract pads)")
        x1 = self.block1(image)
        x2 = self.block2(F.max_pool2d(x1, 2))
        x3 = self.block3(F.max_pool2d(x2, 4))
        x4 = self.block4(F.max_pool2d(x3, 4))
        if self.gem is not None:
            x4 = self.gem(x4)
        return [F.relu(self.conv1(x1)), F.relu(self.conv2(x2)), F.relu(self.conv3(x3)), F.relu(self.conv4(x4))]

    def head_weights(self) -> list[torch.Tensor]:
        """The fusion head split per level: four (D+1, fusion_channels) matrices, summing to the 1x1 conv."""
        weight = self.convhead2.weight[:, :, 0, 0]
        return list(weight.split(self.config.fusion_channels, dim=1))

    def forward(self, image: torch.Tensor) -> DenseMaps:
        """Dense maps for training and for the reference (dense) inference path."""
        h, w = image.shape[-2:]
        feats = self.levels(image)
        up = [feats[0]] + [F.interpolate(t, size=(h, w), mode="bilinear", align_corners=True) for t in feats[1:]]
        out = self.convhead2(torch.cat(up, dim=1))
        return DenseMaps(descriptors=out[:, :-1], logits=out[:, -1:])


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters (BatchNorm running statistics excluded)."""
    return sum(p.numel() for p in module.parameters())
