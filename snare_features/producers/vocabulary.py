"""The warm-up's text tower on the corpus's own vocabulary: a token table of the rows its descriptions use.

Why: open_clip's token table has 49,408 rows and the demo's descriptions use a few hundred. On a CPU every step
filled a dense 49,408-row gradient per replica (9 ms of a replica's ~100 ms), summed it across the replicas, and
AdamW and the replicas' sync walked all of it: the step is 1.08-1.11x cheaper without it
(``benchmarks/warmup_speed.py``, 2 cores, 2026-12-24), within the noise of whole 300-step warm-ups (docs/demo.md).

The result is the same to the bit, not just close: the used rows see the same lookups, gradients and AdamW
updates in a smaller tensor (all element-wise), and a row no description uses gets a zero gradient, so AdamW only
decays it, ``row *= 1 - lr * weight_decay`` once a step, which ``restore`` replays with the steps' learning rates
(a compact and a full warm-up compared tensor by tensor in ``tests/test_probe.py``). Token ids are mapped to
their rank among the used ids, an order-keeping map, so argmax pooling (the end-of-text token has the highest id)
picks the same position.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

DECAY_BLOCK = 1 << 16  # elements of the unused rows decayed at a time: a block stays in cache over all the steps


class CompactVocabulary:
    """Swap ``model``'s token table for the rows ``tokens`` use (``remap`` gives the tokens in the new ids), and
    put the full table back with ``restore``. ``applies`` says whether the model's text tower allows it."""

    def __init__(self, model: torch.nn.Module, tokens: torch.Tensor) -> None:
        self.model = model
        self.full: torch.nn.Embedding = model.token_embedding
        self.used = torch.unique(tokens)  # sorted: the map keeps the ids' order
        rows = self.full.weight.detach()[self.used.to(self.full.weight.device)]
        model.token_embedding = torch.nn.Embedding.from_pretrained(rows, freeze=False)  # no draw from torch's RNG

    @staticmethod
    def applies(model: torch.nn.Module) -> bool:
        """An open_clip CLIP whose text tower looks tokens up in a plain table and pools at the highest id."""
        table = getattr(model, "token_embedding", None)
        return (isinstance(table, torch.nn.Embedding) and table.padding_idx is None and not table.sparse
                and table.max_norm is None and getattr(model, "text_pool_type", None) == "argmax")

    def remap(self, tokens: torch.Tensor) -> torch.Tensor:
        """``tokens`` (ids the table was built from) in the compact table's ids."""
        return torch.searchsorted(self.used, tokens)

    @torch.no_grad()
    def restore(self, learning_rates: Sequence[float], weight_decay: float) -> None:
        """Put the full table back: the used rows as trained, every other row decayed as AdamW decayed it, one
        ``mul_(1 - lr * weight_decay)`` per step in the steps' order (float32 rounding included)."""
        weight = self.full.weight
        rows = self.used.to(weight.device)
        trained = self.model.token_embedding.weight.detach()
        unused = torch.ones(weight.shape[0], dtype=torch.bool, device=weight.device)
        unused[rows] = False
        rest = weight[unused].reshape(-1)
        factors = [1 - lr * weight_decay for lr in learning_rates]
        threads = torch.get_num_threads()
        # one thread: each of the 4,000 x 73 products is too small for two, and with OpenMP's passive wait (the
        # console script's) waking the second thread for each cost more than the product (22.3 s against 2.2
        # for 4,000 steps on 2 idle cores, 2026-12-25)
        torch.set_num_threads(1)
        try:
            for start in range(0, rest.numel(), DECAY_BLOCK):
                block = rest[start:start + DECAY_BLOCK]
                for factor in factors:
                    block.mul_(factor)
        finally:
            torch.set_num_threads(threads)
        weight[unused] = rest.view(-1, weight.shape[1])
        weight[rows] = trained
        self.model.token_embedding = self.full
