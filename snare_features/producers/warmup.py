"""Contrastive warm-up of a small open_clip model on rendered views and their descriptions.

Only for settings with no real CLIP weights (the offline demo): random-init encoders give features
that carry little of what the descriptions talk about. This trains the model with open_clip's own
ClipLoss on (view of the described object, description) pairs from the given sources (a benchmark's
TRAINING split, and/or a separate pretraining corpus of other objects, like CLIP's web data), and saves
a state_dict that `--pretrained PATH` loads like any checkpoint. It is clearly not CLIP: label results
accordingly."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from snare_features.encoders import RANDOM_INIT_SEED, EncoderSpec, load_encoder
from snare_features.fileio import atomic_write
from snare_features.interrupts import check as check_interrupt
from snare_features.sources import DEFAULT_VIEWS, ViewSource, load_annotations, load_rgb


@dataclass(frozen=True)
class WarmupConfig:
    model: str  # open_clip model name or config JSON
    sources: tuple[tuple[Path, Path], ...]  # (screenshots folder, labelled SNARE annotation file) pairs
    out: Path  # where the state_dict goes
    steps: int = 300
    batch_size: int = 32  # descriptions a step; each brings its target and its distractor view
    lr: float = 2e-3
    weight_decay: float = 0.1
    augment: bool = True  # random shifts and horizontal flips of the views
    pair_weight: float = 1.0  # weight of the within-pair loss: the description against its own distractor
    seed: int = 0
    views: tuple[int, ...] = DEFAULT_VIEWS


def augment_views(images: torch.Tensor, rng: np.random.Generator, pad: int = 4) -> torch.Tensor:
    """Random translation by up to ``pad`` px (edge padding) and horizontal flips; colours and proportions kept."""
    n, _, h, w = images.shape
    padded = torch.nn.functional.pad(images, (pad, pad, pad, pad), mode="replicate")
    dy, dx = rng.integers(0, 2 * pad + 1, size=(2, n))
    out = torch.stack([padded[i, :, dy[i]:dy[i] + h, dx[i]:dx[i] + w] for i in range(n)])
    flip = torch.from_numpy(rng.random(n) < 0.5)
    out[flip] = out[flip].flip(-1)
    return out


def contrastive_warmup(cfg: WarmupConfig, progress: bool = True) -> Path:
    """ClipLoss on (random view of the described object, description) plus a within-pair loss (the description
    against a view of its distractor); returns the checkpoint."""
    import open_clip

    encoder = load_encoder(EncoderSpec(model=cfg.model, pretrained="none", device="cpu"))
    model = encoder.model.train()
    texts: list[str] = []
    targets: list[tuple[Path, str]] = []
    distractors: list[tuple[Path, str]] = []
    for screenshots, labelled in cfg.sources:
        entries = [a for a in load_annotations(labelled) if a.ans is not None and len(a.objects) == 2]
        texts += [a.annotation for a in entries]
        targets += [(Path(screenshots), a.objects[a.ans]) for a in entries]
        distractors += [(Path(screenshots), a.objects[1 - a.ans]) for a in entries]
    objects = list(dict.fromkeys(targets + distractors))
    row = {o: i for i, o in enumerate(objects)}
    sources = {s: ViewSource(s, cfg.views) for s, _ in cfg.sources}
    images = torch.stack([torch.stack([encoder.preprocess(load_rgb(p)) for p in sources[s].view_paths(o)])
                          for s, o in objects])  # (objects, views, 3, H, W): decoded once
    tokens = encoder.tokenizer(texts)
    target_rows = torch.tensor([row[t] for t in targets])
    distractor_rows = torch.tensor([row[d] for d in distractors])
    loss_fn = open_clip.ClipLoss()
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay,
                                  fused=True)  # one kernel over all 6 M parameters: 5 ms a step on CPU, not 28+
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, cfg.lr, total_steps=cfg.steps, pct_start=0.1)
    rng = np.random.default_rng(cfg.seed)
    torch.manual_seed(cfg.seed + RANDOM_INIT_SEED)
    bar = tqdm(range(cfg.steps), desc="contrastive warm-up", disable=not progress)
    for _ in bar:
        check_interrupt()
        pick = torch.from_numpy(rng.choice(len(texts), size=min(cfg.batch_size, len(texts)), replace=False))
        view = torch.from_numpy(rng.integers(0, len(cfg.views), size=(2, len(pick))))
        batch = torch.cat([images[target_rows[pick], view[0]], images[distractor_rows[pick], view[1]]])
        image_features, text_features, scale = model(augment_views(batch, rng) if cfg.augment else batch,
                                                     tokens[pick])[:3]
        target, distractor = image_features.chunk(2)
        loss = loss_fn(target, text_features, scale)
        if cfg.pair_weight:  # hard negatives: which of the two objects of its pair the description names
            logits = scale * torch.stack([(target * text_features).sum(-1), (distractor * text_features).sum(-1)], 1)
            loss = loss + cfg.pair_weight * torch.nn.functional.cross_entropy(logits, torch.zeros_like(pick))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        schedule.step()
        bar.set_postfix(loss=f"{loss.item():.3f}")
    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(cfg.out, lambda tmp: torch.save(model.state_dict(), tmp))
    return cfg.out
