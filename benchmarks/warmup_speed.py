"""The demo encoder's warm-up step four ways, side by side in one process (blocks of steps alternate, so all see
the same machine): the full 49,408-row token table in fp32 (the warm-up before 2026-12-24), the table of the rows
the descriptions use (producers/vocabulary.py: the same weights to the bit), that with open_clip's image tower
under bf16 autocast (2026-12-24), and the bf16 tower a warm-up runs now (WarmupConfig.precision bf16, what
``--precision auto`` gives on a CPU with native bf16): the attention pool for its first token, in fp32
(producers/pooling.py), not open_clip's pool in bf16, whose flash attention back-propagates 10x slower than in fp32.

    python benchmarks/warmup_speed.py [--blocks 8] [--steps 10] [--threads 2]

The step is the warm-up's (benchmarks/warmup_step.py) on two replicas. Prints each block and the medians, with the
machine's load.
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

SETTINGS = {"full": "full token table, fp32", "compact": "compact token table, fp32",
            "open-clip-bf16": "compact token table, open_clip's tower under bf16 autocast (2026-12-24)",
            "compact-bf16": "compact token table, bf16 tower, first-token pool in fp32 (the warm-up's)"}


def open_clip_bf16(model: torch.nn.Module, views: torch.Tensor, tokens: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """A share as the bf16 warm-up of 2026-12-24 encoded it: open_clip's whole image tower under autocast."""
    with torch.autocast(views.device.type, dtype=torch.bfloat16):
        image = model.encode_image(views.contiguous(memory_format=torch.channels_last))
    return image.float(), model.encode_text(tokens, normalize=True)


def main() -> None:
    sys.path.insert(0, str(Path(__file__).parent))
    from warmup_step import block_options, demo_inputs, warmup_steps

    args = block_options(__doc__, blocks=8, steps=10)

    from snare_features.producers import warmup
    from snare_features.producers.vocabulary import CompactVocabulary

    base = demo_inputs()
    setups = {}
    for name in SETTINGS:
        inputs = dataclasses.replace(base, model=copy.deepcopy(base.model))
        if name != "full":
            vocabulary = CompactVocabulary(inputs.model, inputs.tokens)
            inputs = dataclasses.replace(inputs, tokens=vocabulary.remap(inputs.tokens))
        encode = open_clip_bf16 if name == "open-clip-bf16" else \
            functools.partial(warmup.encode_share, precision="bf16" if name.endswith("bf16") else "fp32")
        setups[name] = (inputs, torch.optim.AdamW(inputs.model.parameters(), lr=1e-3, fused=True), encode)
    plain = warmup.encode_share

    def block(name: str, steps: int) -> float:
        inputs, optimizer, encode = setups[name]
        warmup.encode_share = encode  # what warmup_steps looks up
        try:
            with warmup_steps(inputs, optimizer, 2) as step:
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
