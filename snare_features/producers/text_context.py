"""The warm-up's text tower over its share's longest description, not the tokenizer's whole context.

Why: open_clip's text tower runs every description over the whole context (32 tokens in the demo's config), and
the demo's descriptions are 3-17 tokens long, start and end of text included (8 on average). With its causal
mask and argmax pooling, a description's embedding is read at its end-of-text token, which attends only to the
tokens before it: the positions after a share's longest description change nothing but the cost. A share of 16
descriptions over its longest (13-17 tokens) took 16.4 ms forward and backward against 25.4 over the context
(one thread, 2026-12-25).

The math is open_clip's; the rounding is not quite (the products have fewer rows: embeddings differ by ~2e-7), so
like the first-token pool (pooling.py) it is used only in the bf16 warm-up, another draw of the recipe anyway.
``tests/test_probe.py`` compares it with open_clip's ``encode_text``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from open_clip.transformer import text_global_pool


def applies(model: torch.nn.Module) -> bool:
    """Whether ``model`` is an open_clip CLIP whose text tower has a causal mask and pools at the highest token id
    (the end of text): then a description's embedding does not depend on the positions after it."""
    mask = getattr(model, "attn_mask", None)
    needed = ("token_embedding", "positional_embedding", "transformer", "ln_final", "text_projection")
    if not isinstance(mask, torch.Tensor) or getattr(model, "text_pool_type", None) != "argmax" \
            or not all(hasattr(model, name) for name in needed):
        return False
    return torch.equal(mask, torch.full_like(mask, float("-inf")).triu(1))


def encode_texts(model: torch.nn.Module, tokens: torch.Tensor) -> torch.Tensor:
    """``model.encode_text(tokens, normalize=True)``, over the positions up to the longest description's end of
    text where ``applies``."""
    if not applies(model):
        return model.encode_text(tokens, normalize=True)
    length = int(tokens.argmax(dim=-1).max()) + 1
    tokens = tokens[:, :length]
    cast = model.transformer.get_cast_dtype()
    x = model.token_embedding(tokens).to(cast) + model.positional_embedding[:length].to(cast)
    x = model.ln_final(model.transformer(x, attn_mask=model.attn_mask[:length, :length]))
    x = text_global_pool(x, tokens, "argmax")
    projection = model.text_projection
    if projection is not None:
        x = projection(x) if isinstance(projection, torch.nn.Linear) else x @ projection
    return F.normalize(x, dim=-1)
