"""Accuracy (visual / blind / all) and SNARE leaderboard predictions for a model or a run directory."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from torch import nn

from magic_model.config import TrainConfig
from magic_model.data import SnareDataset, open_split
from magic_model.device import autocast, resolve_device, resolve_precision
from magic_model.run import Run
from magic_model.rundir import BEST, fraction
from snare_features.errors import BadInputError
from snare_features.fileio import atomic_write, output_file

SPLITS = ("train", "val")


@torch.no_grad()
def predict_logits(model: nn.Module, dataset: SnareDataset, batch_size: int,
                   precision: str = "fp32") -> tuple[torch.Tensor, torch.Tensor]:
    """Logits `(R, M)` (fp32) and the entry of each row `(R,)`, in eval mode (no masking, no dropout), on the
    dataset's device; an entry has one row per view draw (one unless fewer views than stored are evaluated)."""
    model.eval()
    logits, index = [], []
    for b in dataset.batches(batch_size):
        with autocast(dataset.device, precision):
            logits.append(model(b.images, b.tokens, b.token_pad, b.pooled).float())
        index.append(b.index)
    return torch.cat(logits), torch.cat(index)


def entry_probabilities(model: nn.Module, dataset: SnareDataset, batch_size: int,
                        precision: str = "fp32") -> torch.Tensor:
    """`(N, M)` softmax over each entry's candidates, averaged over its view draws."""
    logits, index = predict_logits(model, dataset, batch_size, precision)
    probs = torch.zeros(len(dataset), logits.shape[1], device=logits.device).index_add_(
        0, index, logits.softmax(dim=1))
    return probs / torch.bincount(index, minlength=len(dataset)).clamp(min=1)[:, None]


def accuracy(model: nn.Module, dataset: SnareDataset, batch_size: int, precision: str = "fp32") -> dict[str, Any]:
    """Fractions correct on visual, blind and all labelled entries, every view draw counted as one example
    (pooled, as the authors' evaluation does); `n` labelled entries."""
    labelled = dataset.labels >= 0
    if not labelled.any():
        raise BadInputError(f"{dataset.source}: no labels ('ans'); use `snare-feat predict` for test files")
    logits, index = predict_logits(model, dataset, batch_size, precision)
    labels, kept = dataset.labels[index], labelled[index]
    correct = (logits.argmax(dim=1) == labels) & kept
    visual, blind = dataset.visual[index], dataset.blind[index]
    return {
        "visual": fraction(int(correct[visual].sum()), int((kept & visual).sum())),
        "blind": fraction(int(correct[blind].sum()), int((kept & blind).sum())),
        "all": fraction(int(correct.sum()), int(kept.sum())),
        "n": int(labelled.sum()),
    }


def load_run_model(run_dir: str | Path, checkpoint: str = BEST, device: str = "cpu") -> tuple[TrainConfig, nn.Module]:
    """The run's config and its model, on `device`, with the weights of `checkpoint` (best validation by
    default): `Run.load_model`."""
    run = Run.open(run_dir)
    return run.config, run.load_model(checkpoint, device)


def run_dataset(cfg: TrainConfig, annotations: str | Path, objects: int | None = None,
                device: str = "cpu") -> SnareDataset:
    """An evaluation dataset with the run's store, encoder, views and eval seed, on `device`."""
    return open_split(
        annotations,
        cfg.store,
        cfg.encoder,
        views=cfg.views,
        objects=cfg.objects if objects is None else objects,
        seed=cfg.eval_seed,
    ).to(resolve_device(device))


def evaluate(
    run_dir: str | Path, split: str = "val", annotations: str | Path | None = None, *, device: str = "auto",
    precision: str | None = None,
) -> dict[str, Any]:
    """Accuracy of the best checkpoint on the run's `split` file, or on `annotations` when given; on `device`
    in `precision` (default: the run's, resolved for that device)."""
    cfg, model = load_run_model(run_dir, device=device)
    if annotations is None:
        if split not in SPLITS:
            raise BadInputError(
                f"--split {split!r}: choose one of {', '.join(SPLITS)}, or pass --annotations FILE"
            )
        annotations = getattr(cfg, split)
    precision = resolve_precision(precision or cfg.precision, resolve_device(device))
    return accuracy(model, run_dataset(cfg, annotations, device=device), cfg.eval_batch_size, precision)


PREDICTION_FORMATS = ("leaderboard", "flat")
LEADERBOARD_VIEWS = 8  # the organisers' scorer reads output["0"] .. output["7"]


def leaderboard_file(rows: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """The file the SNARE leaderboard scores: what SNARE's `models/single_cls.py: test_epoch_end` writes (and the
    MAGiC authors' code, rcorona/magic_snare, the same), one list per view index "0".."7", each in the input
    order, every entry `{"annotation", "objects", "pred_ans", "num_steps"}`. The organisers' scorer
    (snaredataset/snare, `scripts/aggregate_results.py: compute_test_metrics`) matches entries to its answers by
    position and pools accuracy over the 8 lists. Our models see all views at once, so every list holds the
    same predictions, each taken in one step."""
    steps = [{**row, "num_steps": 1} for row in rows]
    return {str(view): steps for view in range(LEADERBOARD_VIEWS)}


def predict(run_dir: str | Path, annotations: str | Path, out: str | Path, *, device: str = "auto",
            precision: str | None = None, format: str = "leaderboard") -> list[dict[str, Any]]:
    """Predict every entry of `annotations` and write them to `out`: by default the leaderboard file
    (`leaderboard_file`), with `format="flat"` one `{"annotation", "objects", "pred_ans"}` per entry. Returns the
    flat rows, in input order.

    Each entry is scored on its own objects (two candidates), whatever `--objects` the run used; with fewer
    views than stored, the answer is the candidate most probable on average over the view draws.
    """
    if format not in PREDICTION_FORMATS:
        raise BadInputError(f"--format {format!r}: choose one of {', '.join(PREDICTION_FORMATS)}")
    out = output_file(out, "the prediction file")  # before any work: a folder there is refused at once
    cfg, model = load_run_model(run_dir, device=device)
    dataset = run_dataset(cfg, annotations, objects=2, device=device)
    precision = resolve_precision(precision or cfg.precision, dataset.device)
    pred = entry_probabilities(model, dataset, cfg.eval_batch_size, precision).argmax(dim=1).tolist()
    rows = [
        {"annotation": a.annotation, "objects": list(a.objects), "pred_ans": p}
        for a, p in zip(dataset.entries, pred, strict=True)
    ]
    document = leaderboard_file(rows) if format == "leaderboard" else rows
    atomic_write(out, (json.dumps(document, ensure_ascii=False) + "\n").encode())
    return rows
