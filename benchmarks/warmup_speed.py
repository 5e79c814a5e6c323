"""The demo encoder's warm-up step seven ways, side by side in one process (blocks of steps alternate, so all see
the same machine):

- the full 49,408-row token table in fp32 (the warm-up before 2026-12-24);
- the table of the rows the descriptions use (producers/vocabulary.py: the same weights to the bit);
- that with open_clip's image tower under bf16 autocast (2026-12-24);
- the bf16 tower with the attention pool for its first token, in fp32 (producers/pooling.py; 2026-12-25, stop 43);
- the compact fp32 step as a warm-up runs it now: each replica makes its share's views in its thread
  (producers/share_views.py) and the ResNet's average pools back-propagate faster (pooling.py), both the same
  weights to the bit;
- the bf16 step of stop 44: that, with the text tower over each share's longest description
  (producers/text_context.py);
- the bf16 step as a warm-up runs it now (what ``--precision auto`` gives on a CPU with native bf16): that, with
  the stem's BatchNorms on NCHW copies (producers/stem_norms.py; stop 45).

    python benchmarks/warmup_speed.py [--blocks 8] [--steps 10] [--threads 2]

The step is the warm-up's (benchmarks/warmup_step.py) on two replicas. Prints each block and the medians, with the
machine's load. The benchmark's descriptions are all 16 tokens long (the demo's: 8 on average, 17 at most), so it
understates what the text tower's cut saves in the demo.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import os
import statistics
import sys
import time
from pathlib import Path

import torch

SETTINGS = {"full": "full token table, fp32",
            "compact": "compact token table, fp32",
            "open-clip-bf16": "compact, open_clip's tower under bf16 autocast (2026-12-24)",
            "first-token-bf16": "compact, bf16 tower, first-token pool in fp32 (stop 43)",
            "fp32-now": "compact, fp32, shares made in their threads, fast pools (the fp32 warm-up's)",
            "bf16-stop44": "that in bf16 with the first-token pool and the text cut (stop 44)",
            "bf16-now": "that with the stem's BatchNorms on NCHW copies (the bf16 warm-up's)"}
NOW = ("fp32-now", "bf16-stop44", "bf16-now")  # shares made in their threads, the fast pools


def open_clip_bf16(model: torch.nn.Module, views: torch.Tensor, tokens: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """A share as the bf16 warm-up of 2026-12-24 encoded it: open_clip's whole image tower under autocast."""
    with torch.autocast(views.device.type, dtype=torch.bfloat16):
        image = model.encode_image(views.contiguous(memory_format=torch.channels_last))
    return image.float(), model.encode_text(tokens, normalize=True)


def first_token_bf16(model: torch.nn.Module, views: torch.Tensor, tokens: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """A share as the bf16 warm-up of stop 43 encoded it: the first-token pool, open_clip's text tower."""
    from snare_features.producers.pooling import encode_views

    image = encode_views(model, views.contiguous(memory_format=torch.channels_last), bf16=True)
    return image, model.encode_text(tokens, normalize=True)


def main() -> None:
    sys.path.insert(0, str(Path(__file__).parent))
    from warmup_step import block_options, demo_inputs, warmup_steps

    args = block_options(__doc__, blocks=8, steps=10)

    from snare_features.producers import warmup
    from snare_features.producers.pooling import fast_average_pools
    from snare_features.producers.stem_norms import stem_norms_on_nchw
    from snare_features.producers.vocabulary import CompactVocabulary

    base = demo_inputs()
    setups = {}
    for name in SETTINGS:
        inputs = dataclasses.replace(base, model=copy.deepcopy(base.model))
        if name != "full":
            vocabulary = CompactVocabulary(inputs.model, inputs.tokens)
            inputs = dataclasses.replace(inputs, tokens=vocabulary.remap(inputs.tokens))
        if name in NOW:
            fast_average_pools(inputs.model)
        if name == "bf16-now":
            stem_norms_on_nchw(inputs.model)
        encode = {"open-clip-bf16": open_clip_bf16, "first-token-bf16": first_token_bf16}.get(name) or \
            functools.partial(warmup.encode_share, precision="fp32" if name == "fp32-now" else "bf16")
        setups[name] = (inputs, torch.optim.AdamW(inputs.model.parameters(), lr=1e-3, fused=True), encode)
    plain = warmup.encode_share

    def block(name: str, steps: int) -> float:
        inputs, optimizer, encode = setups[name]
        warmup.encode_share = encode  # what warmup_steps looks up
        try:
            with warmup_steps(inputs, optimizer, 2, shares_in_threads=name in NOW) as step:
                start = time.perf_counter()
                for _ in range(steps):
                    step()
                return 1000 * (time.perf_counter() - start) / steps
        finally:
            warmup.encode_share = plain

    for name in SETTINGS:
        block(name, 2)  # first steps allocate
    times: dict[str, list[float]] = {name: [] for name in SETTINGS}
    print(f"load average before: {os.getloadavg()[0]:.2f}; torch threads {args.threads}; {os.cpu_count()} cores")
    for b in range(args.blocks):
        for name in list(SETTINGS) if b % 2 == 0 else list(SETTINGS)[::-1]:
            times[name].append(block(name, args.steps))
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    full = statistics.median(times["full"])
    print("| setting | ms/step, median | speed-up | blocks |\n|---|---:|---:|---|")
    for name, label in SETTINGS.items():
        median = statistics.median(times[name])
        print(f"| {label} | {median:.1f} | {full / median:.2f}x | {', '.join(f'{t:.0f}' for t in times[name])} |")


if __name__ == "__main__":
    main()
