"""The demo encoder's warm-up step on one replica with torch's threads against two replicas in threads of one torch
thread each (producers/replicas.py), side by side in one process: blocks of steps alternate, so both see the same
machine.

    python benchmarks/warmup_replicas.py [--blocks 6] [--steps 8] [--threads 2]

The step is the warm-up's (benchmarks/warmup_step.py). Prints each block and the medians, with the machine's load.
"""

from __future__ import annotations

import copy
import dataclasses
import os
import statistics
import sys
import time
from pathlib import Path

import torch


def main() -> None:
    sys.path.insert(0, str(Path(__file__).parent))
    from warmup_step import block_options, demo_inputs, warmup_steps

    args = block_options(__doc__, blocks=6, steps=8)

    def block(n: int) -> float:
        inputs, optimizer = setups[n]
        with warmup_steps(inputs, optimizer, n) as step:
            start = time.perf_counter()
            for _ in range(args.steps):
                step()
            return 1000 * (time.perf_counter() - start) / args.steps

    base = demo_inputs()
    setups = {}
    for n in (1, 2):
        inputs = dataclasses.replace(base, model=copy.deepcopy(base.model))
        setups[n] = (inputs, torch.optim.AdamW(inputs.model.parameters(), lr=1e-3, fused=True))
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
