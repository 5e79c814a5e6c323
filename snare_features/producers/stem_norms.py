"""The ResNet stem's BatchNorms on NCHW copies of their channels-last maps, for a bf16 warm-up on a CPU.

Why: the warm-up runs the image tower channels-last (its convolutions are 2-3x faster so), but torch's CPU
BatchNorm vectorises a channels-last map along its channels, and the demo's stem has 6, 6 and 12 of them at
48 x 48: forward and backward took 2.7-3.3 ms for one such BatchNorm of a replica's 32 views (bf16, one thread),
against 0.4-0.7 on the same map in NCHW, where a layout copy costs 0.15-0.3 ms (docs/demo.md, stop 45). With
each copy's gradient also copied back to its input's layout (plain ``.contiguous()`` would hand the channels-last
gradient to the NCHW BatchNorm, and its NCHW gradient to the channels-last convolution: slower than no copy), the
stem's three cost about 5 ms less a replica, and a whole bf16 warm-up step was 1.08x cheaper (median of 20
alternating blocks, 2 cores, 2026-12-25). The later stages' maps have 12-384 channels at 24 x 24 or less, where the
copies gained nothing.

The math is BatchNorm's (the same module, state_dict and running statistics), the rounding is not (the NCHW
kernel sums in another order), so it is used only in the bf16 warm-up, another draw of the recipe anyway
(``BF16_TOWER`` in warmup.py records it), never in an fp32 warm-up or at extraction.
"""

from __future__ import annotations

import torch
from open_clip.modified_resnet import ModifiedResNet

STEM_NORMS = ("bn1", "bn2", "bn3")  # ModifiedResNet's stem: conv1-bn1, conv2-bn2, conv3-bn3, then its pool


class _ToNchw(torch.autograd.Function):
    """``x.contiguous()``, whose gradient goes back channels-last, as its input was."""

    @staticmethod
    def forward(ctx: object, x: torch.Tensor) -> torch.Tensor:
        return x.contiguous()

    @staticmethod
    def backward(ctx: object, grad: torch.Tensor) -> torch.Tensor:
        return grad.contiguous(memory_format=torch.channels_last)


class _ToChannelsLast(torch.autograd.Function):
    """``x`` channels-last, whose gradient goes back NCHW, as its input was."""

    @staticmethod
    def forward(ctx: object, x: torch.Tensor) -> torch.Tensor:
        return x.contiguous(memory_format=torch.channels_last)

    @staticmethod
    def backward(ctx: object, grad: torch.Tensor) -> torch.Tensor:
        return grad.contiguous()


class NchwBatchNorm2d(torch.nn.BatchNorm2d):
    """``nn.BatchNorm2d`` that normalises a channels-last map on an NCHW copy and returns it channels-last; any
    other input goes to torch's BatchNorm as it is."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4 or x.is_contiguous() or not x.is_contiguous(memory_format=torch.channels_last):
            return super().forward(x)
        return _ToChannelsLast.apply(super().forward(_ToNchw.apply(x)))


def stem_norms_on_nchw(model: torch.nn.Module) -> int:
    """Give the stem BatchNorms of ``model``'s ModifiedResNet the ``NchwBatchNorm2d`` forward, in place (the same
    parameters and buffers: the state_dict is unchanged); returns how many (0 for any other image tower)."""
    visual = getattr(model, "visual", None)
    if type(visual) is not ModifiedResNet:
        return 0
    swapped = 0
    for name in STEM_NORMS:
        norm = getattr(visual, name, None)
        if type(norm) is torch.nn.BatchNorm2d:
            norm.__class__ = NchwBatchNorm2d  # the module itself: its tensors, hooks and training flag stay
            swapped += 1
    return swapped
