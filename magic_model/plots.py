"""Training curves of a run: loss and validation accuracy per epoch, as a PNG next to the metrics."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any


def plot_curves(metrics: Sequence[dict[str, Any]], path: Path, chance: float | None = None) -> None:
    """Write `curves.png` (`curves_figure`)."""
    save_figure(curves_figure(metrics, chance), path)


def best_epoch(metrics: Sequence[dict[str, Any]]) -> dict[str, Any] | None:
    """The epoch whose validation accuracy (all) the best checkpoint holds: the first highest, as training keeps it."""
    scored = [m for m in metrics if m.get("val_all") is not None]
    return max(scored, key=lambda m: m["val_all"]) if scored else None  # max keeps the first of equals


def curves_figure(metrics: Sequence[dict[str, Any]], chance: float | None = None) -> Any:
    """Training loss (left) and visual / blind / all validation accuracy in % (right), with the chance level
    (`chance`, 1 / objects) and the best epoch (the checkpoint `eval` scores) marked. A run with no training
    (zero-shot: one evaluation) gets one panel: its accuracies against chance, not an empty loss plot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    epochs = [m["epoch"] for m in metrics]
    trained = [m for m in metrics if m.get("train_loss") is not None]
    best = best_epoch(metrics)
    if not trained:  # zero-shot: one evaluation, nothing per epoch
        fig, ax_acc = plt.subplots(figsize=(5, 4))
        splits = [s for s in ("all", "visual", "blind") if metrics and metrics[-1].get(f"val_{s}") is not None]
        values = [100 * metrics[-1][f"val_{s}"] for s in splits]
        ax_acc.bar(splits, values, color=["C0", "C1", "C2"][:len(splits)])
        for x, v in enumerate(values):
            ax_acc.annotate(f"{v:.1f}", (x, v), ha="center", va="bottom")
        ax_acc.set(ylabel="accuracy (%)", title="validation accuracy (no training: one evaluation)")
        axes = [ax_acc]
    else:
        fig, (ax_loss, ax_acc) = plt.subplots(1, 2, figsize=(10, 4))
        ax_loss.plot([m["epoch"] for m in trained], [m["train_loss"] for m in trained], marker=".", label="train")
        ax_loss.set(xlabel="epoch", ylabel="smoothed CE", title="loss")
        for split in ("all", "visual", "blind"):
            values = [math.nan if m[f"val_{split}"] is None else 100 * m[f"val_{split}"] for m in metrics]
            ax_acc.plot(epochs, values, marker=".", label=f"val {split}")
        if best is not None:
            ax_acc.axvline(best["epoch"], color="grey", linestyle=":",
                           label=f"best epoch {best['epoch']} ({100 * best['val_all']:.1f} %)")
        ax_acc.set(xlabel="epoch", ylabel="accuracy (%)", title="validation accuracy")
        axes = [ax_loss, ax_acc]
        for ax in axes:  # epochs are whole numbers (one epoch gave ticks at 0.96, 0.98, ...)
            if len(epochs) <= 15:
                ax.set_xticks(epochs)
            else:
                ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    if chance is not None:
        ax_acc.axhline(100 * chance, color="black", linestyle="--", linewidth=1, label=f"chance ({100 * chance:.0f} %)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    return fig


def plot_comparison(runs: Mapping[str, Sequence[dict[str, Any]]], path: Path, chance: float | None = None) -> None:
    """One figure for several runs (name -> metrics): training loss and validation accuracy (all, in %), with the
    chance level (1 / objects) when given."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    fig, (ax_loss, ax_acc) = plt.subplots(1, 2, figsize=(10, 4))
    for name, metrics in runs.items():
        trained = [m for m in metrics if m.get("train_loss") is not None]
        if trained:
            ax_loss.plot(
                [m["epoch"] for m in trained], [m["train_loss"] for m in trained], marker=".", label=name
            )
        epochs = [m["epoch"] for m in metrics]
        if len(epochs) == 1:  # zero-shot: one evaluation, drawn as a level line
            ax_acc.axhline(100 * metrics[0]["val_all"], linestyle="--", color="grey", label=name)
        else:
            ax_acc.plot(epochs, [100 * m["val_all"] for m in metrics], marker=".", label=name)
    if chance is not None:
        ax_acc.axhline(100 * chance, color="black", linestyle="--", linewidth=1, label=f"chance ({100 * chance:.0f} %)")
    ax_loss.set(xlabel="epoch", ylabel="smoothed CE", title="training loss")
    ax_acc.set(xlabel="epoch", ylabel="accuracy (%)", title="validation accuracy (all)")
    for ax in (ax_loss, ax_acc):
        ax.grid(alpha=0.3)
        ax.legend()
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # epochs are whole numbers (not 2.5, 7.5)
    save_figure(fig, path)


def save_figure(fig: Any, path: Path) -> None:
    """Through a temp file: a kill mid-write never leaves a torn PNG."""
    import matplotlib.pyplot as plt

    from snare_features.fileio import atomic_write

    fig.tight_layout()
    try:
        atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=100, format="png"))
    finally:
        plt.close(fig)
