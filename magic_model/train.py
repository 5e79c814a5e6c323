"""Training loop: seeded, deterministic on CPU, resumable after a kill at any point.

Each epoch's data order and augmentation come from `(seed, epoch)`; the torch RNG (dropout,
masking), model, optimizer and scheduler states are checkpointed at every epoch end. `resume`
therefore replays the interrupted epoch exactly and ends with the same metrics as an uninterrupted
run. `fit` is the whole loop, top to bottom: set-up, resume, then per epoch train, validate, log,
checkpoint.
"""

from __future__ import annotations

import math
import sys
import time
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch
from torch import nn
from tqdm import tqdm

from magic_model.config import TrainConfig, warmup_warning
from magic_model.data import Batch, SnareDataset, open_split
from magic_model.device import autocast, grad_scaler, resolve_device, resolve_precision, to_cpu
from magic_model.evaluate import accuracy
from magic_model.models import n_parameters
from magic_model.models.layers import smoothed_cross_entropy
from magic_model.plots import plot_curves
from magic_model.registry import model_entry
from magic_model.run import Run
from magic_model.rundir import (
    BEST,
    CONFIG,
    CURVES,
    LAST,
    METRICS,
    append_metrics,
    load_weights,
    lock_run,
    save_checkpoint,
    summarize,
    truncate_metrics,
    write_config,
)
from snare_features.devices import AUTO
from snare_features.errors import BadInputError, TrainingError
from snare_features.fileio import claim_folder, remove_stale_temps
from snare_features.interrupts import check as check_interrupt
from snare_features.runtime import device_record

CHECK_EVERY = 32  # steps between reads of the losses from the device (each read waits for it)
# seconds between redraws of curves.png during a run (a call's first and last epochs are always drawn): a redraw
# took 0.3 s, 7 s of the demo's 24 epochs of 0.5-6 s (2026-12-25), and a long run's epochs take minutes anyway
PLOT_EVERY = 30.0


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


def train_step(model: nn.Module, optimizer: torch.optim.Optimizer, scheduler: torch.optim.lr_scheduler.LRScheduler,
               batch: Batch, *, label_smoothing: float, precision: str = "fp32",
               scaler: torch.amp.GradScaler | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """One optimisation step on `batch`, on its device in `precision`: forward and smoothed cross-entropy under
    autocast, backward (through `scaler` for fp16), optimizer and scheduler steps. Returns the loss and the logits,
    detached and not read back (a read waits for the device)."""
    with autocast(batch.images.device, precision):
        logits = model(batch.images, batch.tokens, batch.token_pad, batch.pooled)
        loss = smoothed_cross_entropy(logits.float(), batch.labels, label_smoothing)
    optimizer.zero_grad(set_to_none=True)
    if scaler is None:
        loss.backward()
        optimizer.step()
    else:
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()
    scheduler.step()
    return loss.detach(), logits.detach()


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
    precision: str = "fp32",
    scaler: torch.amp.GradScaler | None = None,
) -> EpochStats:
    """One pass over `dataset` (or its first `max_batches` batches) with the epoch's augmentation, on the
    dataset's device in `precision`. Losses are read back every CHECK_EVERY steps, not every step (a read
    waits for the device); a non-finite one stops training there (a TrainingError naming its step): the
    weights are garbage from then on, and the last checkpoint is still the last good state."""
    model.train()
    device = dataset.device
    n_batches = -(-len(dataset) // batch_size)
    if max_batches is not None:
        n_batches = min(n_batches, max_batches)
    batches = dataset.batches(batch_size, epoch=epoch)
    bar = tqdm(total=n_batches, desc=f"epoch {epoch}", disable=not progress, leave=False, unit="batch")
    total_loss, seen, data_seconds, first_step = 0.0, 0, 0.0, scheduler.last_epoch + 1
    correct = torch.zeros((), dtype=torch.int64, device=device)
    pending: list[tuple[torch.Tensor, int]] = []  # (loss, batch size) not yet read back

    def read_back() -> None:
        nonlocal total_loss
        for i, (value, n) in enumerate(zip(torch.stack([v for v, _ in pending]).tolist(),
                                           [n for _, n in pending], strict=True)):
            if not math.isfinite(value):
                bar.close()
                step = first_step + steps_before + i
                raise TrainingError(
                    f"{dataset.source}: training loss is {value} at step {step} (epoch {epoch}, lr "
                    f"{optimizer.param_groups[0]['lr']:.3g}); stopped. Lower --lr, or check the features with "
                    "`snare-feat verify`")
            total_loss += value * n  # the same float64 sums, in the same order, as reading every step
        pending.clear()

    start = time.perf_counter()
    steps_before = 0
    for step in range(n_batches):
        check_interrupt()  # a Ctrl-C that a library swallowed stops training here
        t0 = time.perf_counter()
        batch = next(batches)
        data_seconds += time.perf_counter() - t0
        loss, logits = train_step(model, optimizer, scheduler, batch, label_smoothing=label_smoothing,
                                  precision=precision, scaler=scaler)
        pending.append((loss, len(batch)))
        correct += (logits.argmax(dim=1) == batch.labels).sum()
        seen += len(batch)
        if len(pending) == CHECK_EVERY or step == n_batches - 1:
            read_back()
            steps_before = step + 1
            bar.set_postfix(loss=f"{total_loss / seen:.4f}", acc=f"{100 * int(correct) / seen:.1f}%", refresh=False)
        bar.update()
    bar.close()
    return EpochStats(total_loss / seen, int(correct) / seen, seen, time.perf_counter() - start, data_seconds)


def train(config: TrainConfig, *, progress: bool = True, stop_after: int | None = None) -> dict[str, Any]:
    """Train into a new run directory `config.out`; returns the run summary (best / last validation).

    `stop_after` ends the call after that many epochs, as a kill right after a checkpoint would:
    `resume` finishes the run.
    """
    cfg = config.resolved()
    run = Path(cfg.out)
    claim_folder(run, "a run", "train", ours=lambda folder: (folder / CONFIG).exists())  # a run: refused below
    with lock_run(run):
        if (run / METRICS).exists() or (run / LAST).exists() or (run / CONFIG).exists():
            raise BadInputError(f"{run}: already holds a run; continue it with `snare-feat train --resume {run}`")
        return fit(run, cfg, recorded=None, progress=progress, stop_after=stop_after)


def resume(run_dir: str | Path, *, progress: bool = True, stop_after: int | None = None,
           changes: dict[str, Any] | None = None) -> dict[str, Any]:
    """Continue a run from its last checkpoint (or from scratch if it died before the first one).

    `changes` are options given again with `--resume`: equal to the run's are fine, `epochs` may grow
    (config.json is updated and the summary's `changed` says so); any other difference is refused."""
    run = Path(run_dir)
    with lock_run(run):
        recorded = Run.open(run)  # config.json, read once
        cfg, changed = recorded.config.with_changes(changes or {}, str(run / CONFIG))  # fit records them once it
        summary = fit(run, cfg, recorded=recorded, progress=progress, stop_after=stop_after)  # accepts the run
    return {**summary, "changed": changed} if changed else summary


def fit(run: Path, cfg: TrainConfig, *, recorded: Run | None, progress: bool, stop_after: int | None
        ) -> dict[str, Any]:
    """The loop, top to bottom (the caller holds the run lock); `recorded`: the run being resumed, as opened."""
    resuming, entry = recorded is not None, model_entry(cfg.model)
    remove_stale_temps(run)  # checkpoints a kill -9 left half-written

    # data, then the seeded model, optimizer and scheduler: one fixed order for a new and a resumed run
    val_set = open_split(cfg.val, cfg.store, cfg.encoder, views=cfg.views, objects=cfg.objects, seed=cfg.eval_seed)
    train_set = None
    if entry.trains:
        train_set = open_split(cfg.train, cfg.store, val_set.encoder, views=cfg.views, objects=cfg.objects,
                               train=True, seed=cfg.seed, order=cfg.data_order)
    entry.check_features(val_set.token_features, f"encoder group {val_set.encoder} of {cfg.store}")
    cfg = replace(cfg, encoder=val_set.encoder)
    dims = {"image_dim": val_set.image_dim, "text_width": val_set.text_width, "embed_dim": val_set.embed_dim}
    device = resolve_device(cfg.device)
    precision = resolve_precision(cfg.precision, device)
    if cfg.precision == AUTO:  # a new run records what auto is on this device (a resumed one has it recorded)
        cfg = replace(cfg, precision=precision)
    for dataset in (val_set, train_set):
        if dataset is not None:
            dataset.to(device)
    torch.manual_seed(cfg.seed)  # every device's generator: dropout and masking draw on the model's device
    model = entry.build(dims, cfg.options).to(device)  # initialised on the CPU, as ever
    optimizer, scheduler = make_optimizer(cfg, model) if train_set is not None else (None, None)
    scaler = grad_scaler(device, precision) if train_set is not None else None
    if recorded is not None and recorded.dims != dims:
        raise BadInputError(f"{run / CONFIG}: records input sizes {recorded.dims}, but encoder group "
                            f"{val_set.encoder} of {cfg.store} has {dims}; was config.json replaced?")
    session = {"device": str(device), "precision": precision, "torch": torch.__version__,
               **device_record(), "from_epoch": 0}  # where and how this call trains: a resumed run may move
    if not resuming:
        if train_set is not None and (warning := warmup_warning(cfg, len(train_set))):
            warnings.warn(warning, stacklevel=2)
        write_config(run, {
            "config": cfg.to_dict(), "n_parameters": n_parameters(model), "encoder": val_set.encoder,
            "store": cfg.store, "dims": dims, "train_entries": len(train_set) if train_set is not None else 0,
            "val_entries": len(val_set), "sessions": [session],
        })

    # resume: the state after the last checkpointed epoch; metrics of later epochs are replayed
    epoch, best = 0, None
    if recorded is not None and (run / LAST).exists():
        ckpt = recorded.checkpoint(LAST, resuming=True)  # trained on this group, by this code's layers
        load_weights(model, ckpt, run / LAST)
        if optimizer is not None:
            optimizer.load_state_dict(ckpt["optimizer"])  # its state follows the parameters' device
            scheduler.load_state_dict(ckpt["scheduler"])
        if scaler is not None and ckpt.get("scaler"):
            scaler.load_state_dict(ckpt["scaler"])
        torch.set_rng_state(ckpt["rng"])
        if device.type == "cuda" and ckpt.get("cuda_rng") is not None and ckpt.get("device") == str(device):
            torch.cuda.set_rng_state(ckpt["cuda_rng"], device)
        epoch, best = int(ckpt["epoch"]), ckpt["best"]
    history = truncate_metrics(run, epoch) if resuming else []
    if epoch > cfg.epochs:
        raise BadInputError(f"{run}: {epoch} epochs are done already, more than --epochs {cfg.epochs}")
    if recorded is not None:  # the checks passed: record this session and the options --resume changed
        write_config(run, {**recorded.info, "config": cfg.to_dict(),
                           "sessions": [*recorded.info.get("sessions", []), {**session, "from_epoch": epoch}]})

    # epochs: train, validate, log, checkpoint (zero-shot: one evaluation, no training)
    last_epoch = cfg.epochs if stop_after is None else min(cfg.epochs, epoch + stop_after)
    plotted = None  # when curves.png was last drawn in this call
    while (train_set is None and not history) or epoch < last_epoch:
        stats = None
        if train_set is not None:
            epoch += 1
            stats = train_epoch(model, optimizer, scheduler, train_set, epoch=epoch, batch_size=cfg.batch_size,
                                label_smoothing=cfg.label_smoothing, progress=progress, precision=precision,
                                scaler=scaler)
        val = accuracy(model, val_set, cfg.eval_batch_size, precision)
        record = {
            "epoch": epoch,
            "step": scheduler.last_epoch if scheduler is not None else 0,
            "lr": optimizer.param_groups[0]["lr"] if optimizer is not None else None,
            "train_loss": stats.loss if stats else None,
            "train_acc": stats.accuracy if stats else None,
            **{f"val_{k}": v for k, v in val.items() if k != "n"},
        }
        append_metrics(run, record)  # before the checkpoints: resume truncates what they do not cover
        history.append(record)
        if best is None or val["all"] > best:
            best = val["all"]
            save_checkpoint(run / BEST, {"epoch": epoch, "model": to_cpu(model.state_dict()), "val": val,
                                         "encoder": cfg.encoder})
        save_checkpoint(run / LAST, {  # device-neutral: every tensor on the CPU
            "epoch": epoch,
            "model": to_cpu(model.state_dict()),
            "optimizer": to_cpu(optimizer.state_dict()) if optimizer is not None else None,
            "scheduler": scheduler.state_dict() if scheduler is not None else None,
            "scaler": scaler.state_dict() if scaler is not None else None,
            "rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state(device) if device.type == "cuda" else None,
            "device": str(device),
            "best": best,
            "encoder": cfg.encoder,  # the group these weights were trained on (check_trained_encoder)
        })
        if plotted is None or epoch >= last_epoch or time.monotonic() - plotted >= PLOT_EVERY:
            plot_curves(history, run / CURVES, chance=1 / cfg.objects)
            plotted = time.monotonic()
            check_interrupt()  # matplotlib's first import can swallow a Ctrl-C
        if progress and stats is not None:
            # on stderr, beside the bars: stdout is the result's (train --json prints only the JSON line); accuracies
            # in percent, as the summary prints them
            tqdm.write(f"epoch {epoch}/{cfg.epochs}  loss {stats.loss:.4f}  train acc {100 * stats.accuracy:.1f} %  "
                       f"val all {100 * val['all']:.1f} %  ({stats.samples / stats.seconds:.0f} samples/s)",
                       file=sys.stderr)
    return summarize(run, cfg.to_dict(), history, n_parameters(model))
