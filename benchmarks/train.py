"""Training throughput at SNARE size: full loop vs model step alone, data-wait share, peak memory.

Features are random but shaped like SNARE's with ViT-B-32 (8 views x 512-d images, 512-d tokens;
token lengths sampled from the real val annotations' CLIP token counts) and go through the same
`SnareDataset` the trainer uses (an in-memory encoder group stands in for the Zarr store).

    python benchmarks/train.py [--batches 40] [--repeats 2] [--model magic] [--threads N] [--device cuda]
        [--precisions fp32,bf16]
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import resource
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from magic_model.config import TrainConfig
from magic_model.data import SnareDataset
from magic_model.device import grad_scaler, resolve_device
from magic_model.evaluate import accuracy
from magic_model.models import build_model, n_parameters
from magic_model.registry import MODELS
from magic_model.train import EpochStats, make_optimizer, train_epoch, train_step
from snare_features.sources import Annotation

SNARE_VAL = Path(__file__).resolve().parents[1] / "tests" / "data" / "snare" / "folds_adversarial" / "val.json"
TRAIN_PAIRS, TRAIN_OBJECTS, TRAIN_TEXTS, VAL_PAIRS, VAL_OBJECTS = 39_104, 6_153, 34_000, 2_310, 371


@dataclass
class Texts:
    tokens: np.ndarray
    lengths: np.ndarray
    pooled: np.ndarray


class RandomGroup:
    """An encoder group of random float16 features (the store's read API, nothing on disk)."""

    def __init__(
        self, ids: list[str], texts: list[str], lengths: np.ndarray, dim: int = 512, n_views: int = 8
    ):
        self.key, self.n_views, self.image_dim, self.text_width, self.embed_dim = (
            "random",
            n_views,
            dim,
            dim,
            dim,
        )
        self._ids, self._texts = ids, texts
        self._length = dict(zip(texts, lengths.tolist(), strict=True))
        self._rng = np.random.default_rng(0)

    def object_ids(self) -> list[str]:
        return self._ids

    def texts(self) -> list[str]:
        return self._texts

    def read_images(self, ids: list[str]) -> np.ndarray:
        return self._rng.standard_normal((len(ids), self.n_views, self.image_dim), dtype=np.float32).astype(
            np.float16
        )

    def read_texts(self, texts: list[str]) -> Texts:
        lengths = np.array([self._length[t] for t in texts], dtype=np.int32)
        tokens = self._rng.standard_normal((len(texts), lengths.max(), self.text_width), dtype=np.float32)
        pooled = self._rng.standard_normal((len(texts), self.embed_dim), dtype=np.float32)
        return Texts(tokens.astype(np.float16), lengths, pooled.astype(np.float16))


def snare_token_lengths() -> np.ndarray:
    """CLIP token counts (SOT..EOT) of the real val annotations."""
    import open_clip

    texts = [e["annotation"] for e in json.loads(SNARE_VAL.read_text())]
    ids = open_clip.get_tokenizer("ViT-B-32")(texts)
    return (ids.argmax(dim=-1) + 1).numpy()  # EOT has the largest id


def split(
    n_pairs: int, n_objects: int, n_texts: int, rng: np.random.Generator, prefix: str
) -> list[Annotation]:
    pairs = rng.integers(n_objects, size=(n_pairs, 2))
    pairs[:, 1] = (pairs[:, 0] + 1 + rng.integers(n_objects - 1, size=n_pairs)) % n_objects
    texts = rng.integers(n_texts, size=n_pairs)
    return [
        Annotation(f"{prefix}t{t}", (f"{prefix}o{a}", f"{prefix}o{b}"), int(rng.integers(2)), bool(i % 2), i)
        for i, (a, b, t) in enumerate(zip(pairs[:, 0], pairs[:, 1], texts, strict=True))
    ]


def measure(args: argparse.Namespace, train_set: SnareDataset, val_set: SnareDataset, precision: str,
            device: torch.device) -> dict[str, float]:
    """Full loop and the trainer's own step alone (`train.train_step` on the same batches, pre-gathered), best of
    `--repeats` rounds."""
    torch.manual_seed(0)
    model = build_model(args.model, image_dim=512, text_width=512, embed_dim=512).to(device)
    opt, sched = make_optimizer(TrainConfig(train="-", val="-", out="-", model=args.model).resolved(), model)
    scaler = grad_scaler(device, precision)
    bs = args.batch_size

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    def loop() -> EpochStats:
        sync()
        stats = train_epoch(model, opt, sched, train_set, epoch=1, batch_size=bs, label_smoothing=0.1,
                            max_batches=args.batches, precision=precision, scaler=scaler)
        sync()
        return stats

    train_epoch(model, opt, sched, train_set, epoch=0, batch_size=bs, label_smoothing=0.1, max_batches=3,
                precision=precision, scaler=scaler)  # warm-up (first-call allocations), untimed
    batches = list(itertools.islice(train_set.batches(bs, epoch=1), args.batches))
    loops, step_seconds = [], []
    for _ in range(args.repeats):
        loops.append(loop())
        sync()
        t0 = time.perf_counter()
        for batch in batches:
            train_step(model, opt, sched, batch, label_smoothing=0.1, precision=precision, scaler=scaler)
        sync()
        step_seconds.append(time.perf_counter() - t0)
    best = min(loops, key=lambda stats: stats.seconds)
    t0 = time.perf_counter()
    accuracy(model, val_set, 256, precision)
    sync()
    val_s = time.perf_counter() - t0
    loop_sps = best.samples / best.seconds
    return {"loop_sps": loop_sps, "step_sps": args.batches * bs / min(step_seconds),
            "data_share": best.data_seconds / best.seconds, "val_s": val_s,
            "epoch_s": TRAIN_PAIRS / loop_sps + val_s, "n_parameters": n_parameters(model)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, default=40, help="training batches timed per measurement")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--model", default=next(iter(MODELS)), choices=[m for m, e in MODELS.items() if e.trains])
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--repeats", type=int, default=2, help="timing rounds (the best is reported)")
    parser.add_argument("--epochs", type=int, default=75, help="epochs of the projected run")
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda")
    parser.add_argument("--precisions", default="fp32,bf16", help="autocast precisions, measured side by side")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    rng = np.random.default_rng(0)
    lengths = snare_token_lengths()

    t0 = time.perf_counter()
    train_entries = split(TRAIN_PAIRS, TRAIN_OBJECTS, TRAIN_TEXTS, rng, "tr")
    val_entries = split(VAL_PAIRS, VAL_OBJECTS, 2_030, rng, "va")
    groups = []
    for entries in (train_entries, val_entries):
        ids = list(dict.fromkeys(o for e in entries for o in e.objects))
        texts = list(dict.fromkeys(e.annotation for e in entries))
        groups.append(RandomGroup(ids, texts, rng.choice(lengths, size=len(texts))))
    train_set = SnareDataset(train_entries, groups[0], train=True, seed=0).to(device)
    val_set = SnareDataset(val_entries, groups[1]).to(device)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in train_set.batches(args.batch_size, epoch=3):
        pass
    data_epoch_s = time.perf_counter() - t0

    results = {p: measure(args, train_set, val_set, p, device) for p in args.precisions.split(",")}
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    table_mb = (train_set.table_bytes() + val_set.table_bytes()) / 2**20
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {args.threads} torch threads"
    rows = [
        ("model", f"{args.model} ({next(iter(results.values()))['n_parameters']:,} parameters)"),
        ("device", f"{device} ({name}); load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"),
        ("training set", f"{TRAIN_PAIRS:,} pairs, {TRAIN_OBJECTS:,} objects x 8 views x 512, {TRAIN_TEXTS:,} texts"),
        ("token length (SOT..EOT)", f"mean {lengths.mean():.1f}, max {lengths.max()} (real val annotations)"),
        ("dataset build (train + val)", f"{build_s:.1f} s"),
        ("data path alone, one epoch", f"{data_epoch_s:.1f} s ({TRAIN_PAIRS / data_epoch_s:,.0f} samples/s)"),
        ("feature tables (train + val)", f"{table_mb:,.0f} MiB of float16 tensors on {train_set.gather_device}"),
        ("peak host memory (max RSS)", f"{peak_mb:,.0f} MiB (torch import alone: ~700 MiB here)"),
    ]
    width = max(len(k) for k, _ in rows)
    for key, value in rows:
        print(f"{key:<{width}}  {value}")
    print(f"\n| precision | full loop samples/s | model step alone | waiting for data | validation (2,310) | "
          f"{args.epochs}-epoch run |")
    print("|---|---:|---:|---:|---:|---:|")
    for precision, r in results.items():
        run_s = args.epochs * r["epoch_s"]
        run = f"{run_s / 3600:.1f} h" if run_s > 5400 else f"{run_s / 60:.1f} min"
        print(f"| {precision} | {r['loop_sps']:,.0f} | {r['step_sps']:,.0f} | {100 * r['data_share']:.1f} % | "
              f"{r['val_s']:.1f} s | {run} |")
    if len(results) > 1:
        base, *others = results
        for other in others:
            print(f"{other} / {base}: {results[other]['loop_sps'] / results[base]['loop_sps']:.2f}x (full loop)")


if __name__ == "__main__":
    main()
