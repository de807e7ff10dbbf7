"""The encoder for CPU inference: oneDNN convolutions with their ReLU / residual add fused in, weights folded once.

:meth:`GLFeatNet.levels` is the reference (and the training path). In eval mode on CPU it spends as long in the
separate ReLU and residual-add passes over the full- and half-resolution maps as in the convolutions themselves, and
under bfloat16 autocast also in casts of every weight and activation. This module computes the same four fusion
levels with ``torch.ops.mkldnn._convolution_pointwise`` (the fused kernels torch.compile's CPU backend emits), so each
map is written once: conv+BN+ReLU, conv+BN+add+ReLU for the residual blocks, conv+ReLU for the fusion inputs.
BatchNorm is folded into the weights once per (weights, dtype) and the weights are kept in the compute dtype.
The GEM (128 channels at 1/32 resolution, a few hundred tokens) runs in float32 through the module.

float32 results equal the module path to float32 rounding (``tests/test_fused.py``); bfloat16 is bfloat16 throughout
the encoder.
"""

from __future__ import annotations

import threading

import torch

from .network import ConvBlock, GLFeatNet, ResBlock, fold_bn

__all__ = ["FusedLevels", "fused_levels", "supported"]

_DTYPES = (torch.float32, torch.bfloat16)


def supported(device: torch.device, dtype: torch.dtype) -> bool:
    """Whether the fused encoder runs for this device and compute dtype (CPU with oneDNN, float32 or bfloat16)."""
    return (
        device.type == "cpu"
        and dtype in _DTYPES
        and torch.backends.mkldnn.is_available()
        and hasattr(torch.ops.mkldnn, "_convolution_pointwise")
    )


def _fold(conv: torch.nn.Conv2d, bn: torch.nn.BatchNorm2d | None, dtype: torch.dtype):
    weight, bias = (conv.weight, conv.bias) if bn is None else fold_bn(conv, bn)
    weight = weight.detach().to(dtype).contiguous(memory_format=torch.channels_last)
    return weight, None if bias is None else bias.detach().to(dtype), conv.padding[0]


class FusedLevels:
    """:meth:`GLFeatNet.levels` for eval-mode CPU inference in one compute dtype (a snapshot of the weights)."""

    def __init__(self, net: GLFeatNet, dtype: torch.dtype) -> None:
        if dtype not in _DTYPES:
            raise ValueError(f"fused encoder dtype must be one of {_DTYPES}, got {dtype}")
        if net.training:
            raise ValueError("the fused encoder is for eval mode (BatchNorm folded with its running statistics)")
        self.dtype = dtype
        self.net = net
        with torch.no_grad():
            b1: ConvBlock = net.block1
            self.block1 = (_fold(b1.conv1, b1.bn1, dtype), _fold(b1.conv2, b1.bn2, dtype))
            self.res = []
            blocks: tuple[ResBlock, ...] = (net.block2, net.block3, net.block4)
            for blk in blocks:
                convs = _fold(blk.conv1, blk.bn1, dtype), _fold(blk.conv2, blk.bn2, dtype)
                self.res.append((*convs, _fold(blk.downsample, None, dtype)))
            self.fusion = [_fold(getattr(net, f"conv{i}"), None, dtype) for i in range(1, 5)]

    @staticmethod
    def _conv(x: torch.Tensor, wbp, unary: str = "relu") -> torch.Tensor:
        w, b, p = wbp
        return torch.ops.mkldnn._convolution_pointwise(x, w, b, [p, p], [1, 1], [1, 1], 1, unary, [], "")

    @staticmethod
    def _conv_add_relu(x: torch.Tensor, other: torch.Tensor, wbp) -> torch.Tensor:
        w, b, p = wbp
        return torch.ops.mkldnn._convolution_pointwise.binary(
            x, other, w, b, [p, p], [1, 1], [1, 1], 1, "add", 1.0, "relu", [], ""
        )

    def _res(self, x: torch.Tensor, params) -> torch.Tensor:
        c1, c2, down = params
        return self._conv_add_relu(self._conv(x, c1), self._conv(x, down, "none"), c2)

    @staticmethod
    def _max_pool(x: torch.Tensor, k: int) -> torch.Tensor:
        """``F.max_pool2d(x, k)`` for k a power of two dividing H and W, as element-wise maxima of strided views:
        the same values, and cheaper than ``max_pool2d`` on these channels-last maps."""
        while k > 1:
            x = torch.maximum(x[:, :, 0::2], x[:, :, 1::2])
            x = torch.maximum(x[:, :, :, 0::2], x[:, :, :, 1::2])
            k //= 2
        return x

    def __call__(self, image: torch.Tensor) -> list[torch.Tensor]:
        """The four fusion levels (B, fusion_channels, H/s, W/s), channels-last, in the compute dtype."""
        h, w = image.shape[-2:]
        if h % 32 or w % 32:
            raise ValueError(f"the encoder needs H and W divisible by 32, got {h}x{w}")
        x = image.to(self.dtype).contiguous(memory_format=torch.channels_last)
        x1 = self._conv(self._conv(x, self.block1[0]), self.block1[1])
        x2 = self._res(self._max_pool(x1, 2), self.res[0])
        x3 = self._res(self._max_pool(x2, 4), self.res[1])
        x4 = self._res(self._max_pool(x3, 4), self.res[2])
        if self.net.gem is not None:
            x4 = self.net.gem(x4.float()).to(self.dtype).contiguous(memory_format=torch.channels_last)
        return [self._conv(x, p) for x, p in zip((x1, x2, x3, x4), self.fusion, strict=True)]


_LOCK = threading.Lock()


def _weights_key(net: GLFeatNet) -> tuple:
    # data_ptr changes when the weights move or are replaced, _version on every in-place update (optimiser, load)
    return tuple((t.data_ptr(), t._version) for t in (*net.parameters(), *net.buffers()))


def fused_levels(net: GLFeatNet, image: torch.Tensor, dtype: torch.dtype) -> list[torch.Tensor]:
    """``net.levels(image)`` through a :class:`FusedLevels` per dtype cached on ``net``, rebuilt when its weights
    change."""
    key = _weights_key(net)
    cache: dict = net.__dict__.setdefault("_fused_levels", {})
    entry = cache.get(dtype)
    if entry is None or entry[0] != key:
        with _LOCK:
            entry = cache.get(dtype)
            if entry is None or entry[0] != key:
                entry = (key, FusedLevels(net, dtype))
                cache[dtype] = entry
    return entry[1](image)
