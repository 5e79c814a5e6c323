"""The image tower's forward for the warm-up, with open_clip's attention pool computed for the one query it returns.

Why: open_clip's ``AttentionPool2d`` (the ModifiedResNet's head) projects queries, keys and values for all of the
map's tokens (its mean and each position: 10 at the demo's 96 px) and returns the first token's output alone, and
on a CPU torch's flash attention back-propagates it 10x slower in bf16 than in fp32 (13.0 against 1.3 ms for a
replica's 32 images, 6 heads, one thread). In a bf16 warm-up the pool took 14-22 ms of a replica's 70-110 ms. The
first token's output needs only its own query, and keys and values fold into it:

- score of token l in head h: ``q_h . (W_k,h x_l + b_k,h) = (W_k,h^T q_h) . x_l + q_h . b_k,h``; the last term is the
  same for every token, so softmax removes it (b_k has no effect on the output, and gets no gradient here);
- output of head h: ``sum_l a_hl (W_v,h x_l + b_v,h) = W_v,h (sum_l a_hl x_l) + b_v,h``, as the weights sum to 1.

So three products of one row per image replace three of ten rows, and the attention is a weighted mean of the
tokens. The math is open_clip's (``tests/test_probe.py`` compares output and gradients with its module); the
rounding is not, so a warm-up with it is another draw, used only where the warm-up is in bf16 (the demo's fast
path), where it also lets the pool run in fp32 for little: the embedding the losses compare is not rounded to
bf16's 8 bits. Inference (extraction) always runs open_clip's own module: the saved weights are an ordinary
state_dict.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from open_clip.modified_resnet import AttentionPool2d, ModifiedResNet


def applies(model: torch.nn.Module) -> bool:
    """Whether ``model``'s image tower is open_clip's ModifiedResNet with its own attention pool (else the warm-up
    runs ``model.encode_image``)."""
    visual = getattr(model, "visual", None)
    return type(visual) is ModifiedResNet and type(visual.attnpool) is AttentionPool2d


def first_token_attention(pool: AttentionPool2d, x: torch.Tensor) -> torch.Tensor:
    """``pool(x)`` for a map ``x`` (N, C, H, W): the first token's attention output, projected by ``c_proj``."""
    tokens = x.flatten(2).transpose(1, 2)  # (N, HW, C)
    tokens = torch.cat([tokens.mean(dim=1, keepdim=True), tokens], dim=1)
    tokens = tokens + pool.positional_embedding.to(tokens.dtype)  # (N, L, C)
    n, _, c = tokens.shape
    heads = pool.num_heads
    width = c // heads
    query = pool.q_proj(tokens[:, 0]).view(n, heads, width)  # (N, h, d)
    keyed = torch.einsum("nhd,hdc->nhc", query, pool.k_proj.weight.view(heads, width, c))  # W_k,h^T q_h
    scores = torch.einsum("nlc,nhc->nhl", tokens, keyed) / math.sqrt(width)
    mixed = torch.einsum("nhl,nlc->nhc", scores.softmax(dim=-1), tokens)  # each head's weighted mean of the tokens
    values = torch.einsum("nhc,hdc->nhd", mixed, pool.v_proj.weight.view(heads, width, c))
    return pool.c_proj(values.reshape(n, c) + pool.v_proj.bias)


def encode_views(model: torch.nn.Module, views: torch.Tensor, bf16: bool = False) -> torch.Tensor:
    """``model.encode_image(views)`` (raw, not normalised), the attention pool for its first token only where
    ``applies`` (ModifiedResNet's forward is its stem, four stages and the pool). With ``bf16`` the stem and the
    stages run under bf16 autocast and the pool in fp32 (a few rows of products): the embedding the losses compare
    keeps fp32's resolution. Autocast is per thread: entered here, in the caller's."""
    autocast = torch.autocast(views.device.type, dtype=torch.bfloat16, enabled=bf16)
    if not applies(model):
        with autocast:
            return model.encode_image(views).float()
    visual = model.visual
    with autocast:
        x = visual.stem(views)
        for stage in (visual.layer1, visual.layer2, visual.layer3, visual.layer4):
            x = stage(x)
    return first_token_attention(visual.attnpool, x.float())


class _HalvingMean(torch.autograd.Function):
    """``avg_pool2d(x, 2)`` of a map with even sides; its backward gives each input a quarter of its block's
    gradient by nearest-neighbour upsampling: what torch's ``avg_pool2d_backward`` computes (a quarter is exact in
    binary floating point), faster on a channels-last map."""

    @staticmethod
    def forward(ctx: object, x: torch.Tensor) -> torch.Tensor:
        return F.avg_pool2d(x, 2)

    @staticmethod
    def backward(ctx: object, grad: torch.Tensor) -> torch.Tensor:
        return F.interpolate(grad * 0.25, scale_factor=2, mode="nearest")


class FastAvgPool2d(torch.nn.AvgPool2d):
    """``nn.AvgPool2d`` with the same results: a 1x1 pool returns its input, a 2x2 pool of a map with even sides
    uses ``_HalvingMean``, anything else torch's own."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        plain = self.padding in (0, (0, 0)) and self.divisor_override is None and x.dim() == 4
        if plain and self.kernel_size in (1, (1, 1)) and self.stride in (1, (1, 1)):
            return x
        if plain and self.kernel_size in (2, (2, 2)) and self.stride in (2, (2, 2)) and not x.shape[-1] % 2 \
                and not x.shape[-2] % 2:
            return _HalvingMean.apply(x)
        return super().forward(x)


def fast_average_pools(model: torch.nn.Module) -> int:
    """Give every ``nn.AvgPool2d`` of ``model`` the ``FastAvgPool2d`` forward, in place (they hold no weights:
    the state_dict is unchanged); returns how many."""
    swapped = 0
    for module in model.modules():
        for name, child in module.named_children():
            if type(child) is torch.nn.AvgPool2d:
                fast = FastAvgPool2d(child.kernel_size, child.stride, child.padding, child.ceil_mode,
                                     child.count_include_pad, child.divisor_override)
                setattr(module, name, fast.train(child.training))
                swapped += 1
    return swapped
