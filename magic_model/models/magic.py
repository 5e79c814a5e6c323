"""MAGiC: one transformer over all objects' views and the language tokens (as rcorona/magic_snare, branch pointe,
`vlg/snare-master/models/transformer.py: TransformerClassifier` builds it)."""

from __future__ import annotations

import torch
from torch import nn

from magic_model.hparams import MagicConfig
from magic_model.models.layers import ScoreHead, drop_keys, never_fully_masked, pad_views, projection

LANGUAGE, VIEW = 0, 1


class EncoderLayer(nn.Module):
    """The authors' pre-LN layer: `x + attn(norm1(x))`, then `x + ffn(norm2(x))`. Dropout acts on the
    attention weights and inside the feed-forward (after the ReLU and after its second Linear), never on
    the attention output before the residual add (torch's `TransformerEncoderLayer` adds `dropout1` there).
    Submodule names are torch's, so its state dicts load."""

    def __init__(self, width: int, heads: int, feedforward: int, dropout: float) -> None:
        super().__init__()
        self.self_attn = nn.MultiheadAttention(width, heads, dropout=dropout, batch_first=True)
        self.linear1 = nn.Linear(width, feedforward)
        self.dropout = nn.Dropout(dropout)
        self.linear2 = nn.Linear(feedforward, width)
        self.dropout2 = nn.Dropout(dropout)
        self.norm1 = nn.LayerNorm(width)
        self.norm2 = nn.LayerNorm(width)

    def forward(self, x: torch.Tensor, key_padding_mask: torch.Tensor) -> torch.Tensor:
        h = self.norm1(x)
        x = x + self.self_attn(h, h, h, key_padding_mask=key_padding_mask, need_weights=False)[0]
        return x + self.dropout2(self.linear2(self.dropout(torch.relu(self.linear1(self.norm2(x))))))


class Transformer(nn.Module):
    """`layers` layers, each built (and so initialised) on its own as the authors' code builds them
    (torch's `TransformerEncoder` deep-copies one layer: all start identical), then a final LayerNorm."""

    def __init__(self, config: MagicConfig) -> None:
        super().__init__()
        self.layers = nn.ModuleList(
            EncoderLayer(config.width, config.heads, config.feedforward, config.dropout) for _ in range(config.layers))
        self.norm = nn.LayerNorm(config.width)

    def forward(self, x: torch.Tensor, src_key_padding_mask: torch.Tensor) -> torch.Tensor:
        for layer in self.layers:
            x = layer(x, src_key_padding_mask)
        return self.norm(x)


class Magic(nn.Module):
    """Scores each candidate object against the language, attending across objects and views.

    Ablations: `object_context=False` encodes each object with the language in its own sequence;
    `view_context=False` max-pools each object's projected views into one token before the
    transformer. Masking (train mode only) hides keys; it never changes which outputs are pooled.
    """

    def __init__(self, config: MagicConfig) -> None:
        super().__init__()
        self.config = config
        self.img_fc = projection(config.image_dim, config.width)
        self.lang_fc = projection(config.text_width, config.width)
        self.token_type = nn.Embedding(config.n_token_types, config.width)
        self.encoder = Transformer(config)
        self.head = ScoreHead(config.width, [config.head_hidden], config.dropout)

    def forward(
        self, images: torch.Tensor, tokens: torch.Tensor, token_pad: torch.Tensor, pooled: torch.Tensor,
        view_pad: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Images `(B, M, K, Di)`, tokens `(B, L, W)` with `token_pad` `(B, L)` (True = padding).

        `pooled` is unused (MAGiC reads token features); it keeps one signature for all models. `view_pad`
        `(B, M, K)` (True = padding) marks views that are not there (objects with fewer photos than K): they are
        hidden as keys and left out of each object's max pool (without view context, of the max over its
        views); None: every view is real. Returns logits `(B, M)`.
        """
        b, m = images.shape[:2]
        views = self.img_fc(images) + self.token_type.weight[VIEW]
        if not self.config.view_context:
            if view_pad is not None:
                views = pad_views(views, view_pad)
                view_pad = None  # one pooled token per object, always real
            views = views.max(dim=2, keepdim=True).values
        k = views.shape[2]
        lang = self.lang_fc(tokens) + self.token_type.weight[LANGUAGE]
        if self.config.object_context:
            views = views.reshape(b, m * k, -1)
        else:
            views = views.reshape(b * m, k, -1)
            lang, token_pad = lang.repeat_interleave(m, dim=0), token_pad.repeat_interleave(m, dim=0)
        if view_pad is None:
            view_keys = torch.zeros(views.shape[:2], dtype=torch.bool, device=views.device)
        else:
            view_keys = view_pad.reshape(views.shape[:2])
        pad = torch.cat([view_keys, token_pad], dim=1)
        mask = pad
        if self.training:
            dropped = [
                drop_keys(view_keys, self.config.view_mask),
                drop_keys(token_pad, self.config.lang_mask),
            ]
            mask = never_fully_masked(torch.cat(dropped, dim=1), pad)
        out = self.encoder(torch.cat([views, lang], dim=1), src_key_padding_mask=mask)
        per_view = out[:, : views.shape[1]].reshape(b, m, k, -1)
        if view_pad is not None:
            per_view = pad_views(per_view, view_pad)
        return self.head(per_view.max(dim=2).values)
