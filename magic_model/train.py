"""Training loop: seeded, deterministic on CPU, resumable after a kill at any point.

Each epoch's data order and augmentation come from `(seed, epoch)`; the torch RNG (dropout,
masking), model, optimizer and scheduler states are checkpointed at every epoch end. `resume`
therefore replays the interrupted epoch exactly and ends with the same metrics as an uninterrupted
run.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch
from torch import nn
from tqdm import tqdm

from magic_model.config import TrainConfig
from magic_model.data import SnareDataset, open_split
from magic_model.evaluate import accuracy
from magic_model.models import build_model, n_parameters
from magic_model.models.layers import smoothed_cross_entropy
from magic_model.plots import plot_curves
from magic_model.rundir import (
    BEST,
    CURVES,
    LAST,
    METRICS,
    append_metrics,
    load_checkpoint,
    read_config,
    read_metrics,
    run_summary,
    save_checkpoint,
    truncate_metrics,
    write_config,
)
from snare_features.errors import BadInputError


class WarmupConstant:
    """LambdaLR factor `min(step / warmup, 1)`: the authors' linear warm-up, then constant."""

    def __init__(self, warmup_steps: int) -> None:
        self.warmup_steps = warmup_steps

    def __call__(self, step: int) -> float:
        return min(step / self.warmup_steps, 1.0) if self.warmup_steps else 1.0


@dataclass
class EpochStats:
    """Training statistics of one epoch; the timings are for benchmarks, not for metrics.jsonl."""

    loss: float
    accuracy: float
    samples: int
    seconds: float
    data_seconds: float


@dataclass
class Setup:
    cfg: TrainConfig
    model: nn.Module
    optimizer: torch.optim.Optimizer | None
    scheduler: torch.optim.lr_scheduler.LRScheduler | None
    train_set: SnareDataset | None
    val_set: SnareDataset


def make_optimizer(
    cfg: TrainConfig, model: nn.Module
) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LambdaLR]:
    """AdamW + warm-up for MAGiC, plain Adam for MATCH (their authors' recipes)."""
    if cfg.optimizer == "adamw":
        opt: torch.optim.Optimizer = torch.optim.AdamW(
            model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay
        )
    elif cfg.optimizer == "adam":
        opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    else:
        raise BadInputError(f"optimizer {cfg.optimizer!r}: choose adamw or adam")
    return opt, torch.optim.lr_scheduler.LambdaLR(opt, WarmupConstant(cfg.warmup_steps))


def train_epoch(
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    dataset: SnareDataset,
    *,
    epoch: int,
    batch_size: int,
    label_smoothing: float,
    progress: bool = False,
    max_batches: int | None = None,
) -> EpochStats:
    """One pass over `dataset` (or its first `max_batches` batches) with the epoch's augmentation."""
    model.train()
    total_loss, correct, seen, data_seconds = 0.0, 0, 0, 0.0
    n_batches = -(-len(dataset) // batch_size)
    if max_batches is not None:
        n_batches = min(n_batches, max_batches)
    batches = dataset.batches(batch_size, epoch=epoch)
    bar = tqdm(total=n_batches, desc=f"epoch {epoch}", disable=not progress, leave=False, unit="batch")
    start = time.perf_counter()
    for _ in range(n_batches):
        t0 = time.perf_counter()
        batch = next(batches)
        data_seconds += time.perf_counter() - t0
        logits = model(batch.images, batch.tokens, batch.token_pad, batch.pooled)
        loss = smoothed_cross_entropy(logits, batch.labels, label_smoothing)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        scheduler.step()
        total_loss += loss.item() * len(batch)
        correct += int((logits.argmax(dim=1) == batch.labels).sum())
        seen += len(batch)
        bar.update()
        bar.set_postfix(loss=f"{total_loss / seen:.4f}", acc=f"{correct / seen:.3f}", refresh=False)
    bar.close()
    return EpochStats(total_loss / seen, correct / seen, seen, time.perf_counter() - start, data_seconds)


def _setup(cfg: TrainConfig) -> Setup:
    """Datasets, then the seeded model, optimizer and scheduler, in one fixed order for train and resume."""
    val_set = open_split(
        cfg.val, cfg.store, cfg.encoder, views=cfg.views, objects=cfg.objects, seed=cfg.eval_seed
    )
    train_set = None
    if cfg.model != "zero-shot":
        train_set = open_split(
            cfg.train,
            cfg.store,
            val_set.encoder,
            views=cfg.views,
            objects=cfg.objects,
            train=True,
            seed=cfg.seed,
        )
    cfg = replace(cfg, encoder=val_set.encoder)
    torch.manual_seed(cfg.seed)
    model = build_model(cfg.model, **_dims(val_set), **cfg.model_options())
    optimizer, scheduler = make_optimizer(cfg, model) if train_set is not None else (None, None)
    return Setup(cfg, model, optimizer, scheduler, train_set, val_set)


def _dims(ds: SnareDataset) -> dict[str, int]:
    return {"image_dim": ds.image_dim, "text_width": ds.text_width, "embed_dim": ds.embed_dim}


def train(config: TrainConfig, *, progress: bool = True, stop_after: int | None = None) -> dict[str, Any]:
    """Train into a new run directory `config.out`; returns the run summary (best / last validation).

    `stop_after` ends the call after that many epochs, as a kill right after a checkpoint would:
    `resume` finishes the run.
    """
    cfg = config.resolved()
    run = Path(cfg.out)
    if (run / METRICS).exists() or (run / LAST).exists():
        raise BadInputError(f"{run}: already holds a run; continue it with `snare-feat train --resume {run}`")
    run.mkdir(parents=True, exist_ok=True)
    s = _setup(cfg)
    write_config(
        run,
        {
            "config": s.cfg.to_dict(),
            "n_parameters": n_parameters(s.model),
            "encoder": s.val_set.encoder,
            "store": s.cfg.store,
            "dims": _dims(s.val_set),
            "train_entries": len(s.train_set) if s.train_set is not None else 0,
            "val_entries": len(s.val_set),
        },
    )
    return _run(s, run, start_epoch=0, best=None, progress=progress, stop_after=stop_after)


def resume(run_dir: str | Path, *, progress: bool = True, stop_after: int | None = None) -> dict[str, Any]:
    """Continue a run from its last checkpoint (or from scratch if it died before the first one)."""
    run = Path(run_dir)
    s = _setup(TrainConfig.from_dict(read_config(run)["config"]))
    if not (run / LAST).exists():
        truncate_metrics(run, 0)
        return _run(s, run, start_epoch=0, best=None, progress=progress, stop_after=stop_after)
    ckpt = load_checkpoint(run / LAST)
    s.model.load_state_dict(ckpt["model"])
    if s.optimizer is not None:
        s.optimizer.load_state_dict(ckpt["optimizer"])
        s.scheduler.load_state_dict(ckpt["scheduler"])
    torch.set_rng_state(ckpt["rng"])
    truncate_metrics(run, ckpt["epoch"])
    return _run(
        s, run, start_epoch=ckpt["epoch"], best=ckpt["best"], progress=progress, stop_after=stop_after
    )


def _run(
    s: Setup, run: Path, *, start_epoch: int, best: float | None, progress: bool, stop_after: int | None
) -> dict[str, Any]:
    cfg = s.cfg
    if s.train_set is None:  # zero-shot: nothing to train, one evaluation
        if not read_metrics(run):
            _end_epoch(s, run, epoch=0, stats=None, best=best)
        return run_summary(run)
    epoch = start_epoch
    while epoch < cfg.epochs and (stop_after is None or epoch - start_epoch < stop_after):
        epoch += 1
        stats = train_epoch(
            s.model,
            s.optimizer,
            s.scheduler,
            s.train_set,
            epoch=epoch,
            batch_size=cfg.batch_size,
            label_smoothing=cfg.label_smoothing,
            progress=progress,
        )
        best = _end_epoch(s, run, epoch=epoch, stats=stats, best=best)
        if progress:
            last = read_metrics(run)[-1]
            tqdm.write(
                f"epoch {epoch}/{cfg.epochs}  loss {stats.loss:.4f}  train acc {stats.accuracy:.3f}  "
                f"val all {last['val_all']:.3f}  ({stats.samples / stats.seconds:.0f} samples/s)"
            )
    return run_summary(run)


def _end_epoch(s: Setup, run: Path, *, epoch: int, stats: EpochStats | None, best: float | None) -> float:
    """Validate, then write metrics, best and last checkpoints and curves, in the order resume relies on."""
    val = accuracy(s.model, s.val_set, s.cfg.eval_batch_size)
    record = {
        "epoch": epoch,
        "step": s.scheduler.last_epoch if s.scheduler is not None else 0,
        "lr": s.optimizer.param_groups[0]["lr"] if s.optimizer is not None else None,
        "train_loss": stats.loss if stats else None,
        "train_acc": stats.accuracy if stats else None,
        **{f"val_{k}": v for k, v in val.items() if k != "n"},
    }
    append_metrics(run, record)
    if best is None or val["all"] > best:
        best = val["all"]
        save_checkpoint(run / BEST, {"epoch": epoch, "model": s.model.state_dict(), "val": val})
    state = {
        "epoch": epoch,
        "model": s.model.state_dict(),
        "optimizer": s.optimizer.state_dict() if s.optimizer is not None else None,
        "scheduler": s.scheduler.state_dict() if s.scheduler is not None else None,
        "rng": torch.get_rng_state(),
        "best": best,
    }
    save_checkpoint(run / LAST, state)
    plot_curves(read_metrics(run), run / CURVES)
    return best
