"""The demo encoder's warm-up step on one replica with torch's threads against two replicas in threads of one torch
thread each (producers/replicas.py), side by side in one process: blocks of steps alternate, so both see the same
machine.

    python benchmarks/warmup_replicas.py [--blocks 6] [--steps 8] [--threads 2]

The step is the warm-up's: the demo's model (snare_features/configs/demo-clip.json), 32 descriptions and their 64
views (target and distractor), augmented, `encode_share` on each share, open_clip's ClipLoss, fused AdamW; the
auxiliary heads (linear layers on 64-wide embeddings) are left out. Views are noise: a step's cost does not
depend on what they show. Prints each block and the medians, with the machine's load.
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--blocks", type=int, default=6, help="blocks of steps per setting")
    parser.add_argument("--steps", type=int, default=8, help="steps per block")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (the replicas split them)")
    args = parser.parse_args()

    from snare_features import runtime

    runtime.quiet_openmp()  # what the console script runs with (OMP_WAIT_POLICY=PASSIVE), before torch loads OpenMP
    import open_clip

    from snare_features.encoders import EncoderSpec, load_encoder
    from snare_features.producers.replicas import Replicas
    from snare_features.producers.warmup import augment_views, encode_share, share_layout

    torch.set_num_threads(args.threads)
    encoder = load_encoder(EncoderSpec(model=str(ROOT / "snare_features/configs/demo-clip.json"), pretrained="none",
                                       device="cpu"))
    base = encoder.model.train().to(memory_format=torch.channels_last)
    side = encoder.model.visual.image_size
    side = side[0] if isinstance(side, tuple) else side
    batch = 32
    images = torch.rand(2 * batch, 3, side, side)
    tokens = encoder.tokenizer([f"a small red lamp with {i} legs and a knob on its left" for i in range(batch)])
    loss_fn = open_clip.ClipLoss()
    rng = np.random.default_rng(0)

    def block(n: int) -> float:
        model, optimizer = setups[n]
        shares, rows, unshare = share_layout(batch, n)
        with Replicas(model, n, threads=True) as replicas:
            start = time.perf_counter()
            for _ in range(args.steps):
                views = augment_views(images, rng)
                inputs = [(views[r], tokens[s]) for r, s in zip(rows, shares, strict=True)]
                outputs = replicas.forward(encode_share, inputs)
                image = torch.nn.functional.normalize(torch.cat([o[0] for o in outputs])[unshare], dim=-1)
                text = torch.cat([o[1] for o in outputs])
                loss = loss_fn(image[:batch], text, model.logit_scale.exp())
                optimizer.zero_grad(set_to_none=True)
                replicas.backward(loss)
                optimizer.step()
                replicas.sync()
            return 1000 * (time.perf_counter() - start) / args.steps

    setups = {}
    for n in (1, 2):
        model = copy.deepcopy(base)
        setups[n] = (model, torch.optim.AdamW(model.parameters(), lr=1e-3, fused=True))
    block(1), block(2)  # first steps allocate
    times: dict[int, list[float]] = {1: [], 2: []}
    print(f"load average before: {os.getloadavg()[0]:.2f}; torch threads {args.threads}")
    for b in range(args.blocks):
        for n in (1, 2) if b % 2 == 0 else (2, 1):
            times[n].append(block(n))
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    print("| setting | ms/step, median | blocks |\n|---|---:|---|")
    labels = {1: f"one replica, {args.threads} torch threads", 2: "two replicas in threads, "
              f"{max(1, args.threads // 2)} torch thread(s) each"}
    for n in (1, 2):
        print(f"| {labels[n]} | {statistics.median(times[n]):.1f} | {', '.join(f'{t:.0f}' for t in times[n])} |")
    print(f"speed-up: {statistics.median(times[1]) / statistics.median(times[2]):.2f}x")


if __name__ == "__main__":
    main()
