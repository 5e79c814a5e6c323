"""Zero-shot CLIP: cosine between each object's max-pooled view embedding and the sentence."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from magic_model.models.layers import max_over_views
from snare_features.errors import BadInputError


@dataclass(frozen=True)
class ZeroShotConfig:
    """Only the dimensions: both embeddings must live in CLIP's joint space."""

    image_dim: int = 512
    embed_dim: int = 512

    def __post_init__(self) -> None:
        if self.image_dim != self.embed_dim:
            raise BadInputError(
                f"zero-shot needs image and pooled text embeddings of one size (CLIP's joint space); "
                f"the store has image_dim={self.image_dim}, pooled text dim={self.embed_dim}"
            )


class ZeroShot(nn.Module):
    """No parameters and no training: the baseline that shows what CLIP alone gets."""

    def __init__(self, config: ZeroShotConfig) -> None:
        super().__init__()
        self.config = config

    def forward(
        self, images: torch.Tensor, tokens: torch.Tensor, token_pad: torch.Tensor, pooled: torch.Tensor
    ) -> torch.Tensor:
        """Images `(B, M, K, D)` and pooled sentence `(B, D)` -> cosine logits `(B, M)`."""
        img = F.normalize(max_over_views(images), dim=-1)
        return torch.einsum("bmd,bd->bm", img, F.normalize(pooled, dim=-1))
