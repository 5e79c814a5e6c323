"""The demo encoder's warm-up step, as ``contrastive_warmup`` runs it, for the benchmarks that time it
(``warmup_replicas.py``, ``contention.py``): the demo's model, 32 descriptions and their 64 views (target and
distractor), augmented, the batch in shares on ``Replicas`` (``encode_share`` on each), open_clip's ClipLoss, fused
AdamW. The auxiliary heads (linear layers on 64-wide embeddings) are left out. Views are noise: a step's cost does
not depend on what they show.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
BATCH = 32  # descriptions a step (WarmupConfig.batch_size)


def block_options(doc: str, blocks: int, steps: int) -> argparse.Namespace:
    """The options of the benchmarks that alternate blocks of warm-up steps (--blocks, --steps, --threads), with
    OpenMP's wait policy and torch's threads set as the console script sets them."""
    from snare_features import runtime

    parser = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    parser.add_argument("--blocks", type=int, default=blocks, help="blocks of steps per setting")
    parser.add_argument("--steps", type=int, default=steps, help="steps per block")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (the replicas split them)")
    args = parser.parse_args()
    runtime.quiet_openmp()  # OMP_WAIT_POLICY=PASSIVE, before OpenMP's first parallel region
    torch.set_num_threads(args.threads)
    return args


@dataclass
class WarmupInputs:
    model: torch.nn.Module
    images: torch.Tensor  # (2 * BATCH, 1, 3, H, W) uint8 views, as decoded: the targets, then the distractors
    normalise: Callable[[torch.Tensor], torch.Tensor]  # uint8 views -> the preprocess's float32
    tokens: torch.Tensor
    loss_fn: torch.nn.Module


def demo_inputs(config: Path = ROOT / "snare_features/configs/demo-clip.json") -> WarmupInputs:
    """The demo's encoder at random init, in training mode and channels-last (as the warm-up runs it), and a batch."""
    import open_clip

    from snare_features.encoders import EncoderSpec, load_encoder

    encoder = load_encoder(EncoderSpec(model=str(config), pretrained="none", device="cpu"))
    model = encoder.model.train().to(memory_format=torch.channels_last)
    side = model.visual.image_size
    side = side[0] if isinstance(side, tuple) else side
    tokens = encoder.tokenizer([f"a small red lamp with {i} legs and a knob on its left" for i in range(BATCH)])
    images = torch.randint(0, 256, (2 * BATCH, 1, 3, side, side), dtype=torch.uint8)
    return WarmupInputs(model, images, encoder.decode_transform.normalise, tokens, open_clip.ClipLoss())


@contextmanager
def warmup_steps(inputs: WarmupInputs, optimizer: torch.optim.Optimizer, replicas: int, seed: int = 0,
                 shares_in_threads: bool = True) -> Iterator[Callable[[], None]]:
    """A function that runs one step on ``replicas`` replicas (threads on a CPU, torch's threads split among them),
    valid inside the block. Each replica makes its share's views in its thread (producers/share_views.py), or
    with ``shares_in_threads=False`` the main thread makes the whole batch first (the warm-up until 2026-12-25)."""
    from snare_features.producers.replicas import Replicas
    from snare_features.producers.share_views import augment_views, draw_shifts, share_views
    from snare_features.producers.warmup import encode_share, share_layout

    shares, rows, unshare = share_layout(BATCH, replicas)
    rng = np.random.default_rng(seed)
    first_view = torch.zeros(2 * BATCH, dtype=torch.long)

    def made_here(replica: torch.nn.Module, share: torch.Tensor, shifts: object, tokens: torch.Tensor) -> object:
        return encode_share(replica, share_views(inputs.images, share, first_view[share], shifts, inputs.normalise),
                            tokens)

    with Replicas(inputs.model, replicas, threads=True) as copies:
        def step() -> None:
            if shares_in_threads:
                shifts = draw_shifts(rng, 2 * BATCH)
                outputs = copies.forward(made_here, [(r, shifts.take(r.numpy()), inputs.tokens[s])
                                                     for r, s in zip(rows, shares, strict=True)])
            else:
                views = augment_views(inputs.normalise(inputs.images[:, 0]), rng)
                outputs = copies.forward(encode_share, [(views[r], inputs.tokens[s])
                                                        for r, s in zip(rows, shares, strict=True)])
            image = torch.nn.functional.normalize(torch.cat([o[0] for o in outputs])[unshare], dim=-1)
            text = torch.cat([o[1] for o in outputs])
            loss = inputs.loss_fn(image[:BATCH], text, inputs.model.logit_scale.exp())
            optimizer.zero_grad(set_to_none=True)
            copies.backward(loss)
            optimizer.step()
            copies.sync()

        yield step
