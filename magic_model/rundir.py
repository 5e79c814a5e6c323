"""The files of a run directory, each written so that a kill at any instant leaves a usable run.

`config.json` (options, n_parameters, encoder key, store, input dimensions), `metrics.jsonl`
(one line per finished epoch), `last.pt` (everything needed to resume), `best.pt` (weights of the
best validation epoch), `curves.png`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch

from snare_features.errors import BadInputError

CONFIG, METRICS, LAST, BEST, CURVES = "config.json", "metrics.jsonl", "last.pt", "best.pt", "curves.png"


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Temp file in the same folder, fsync, then `os.replace`: readers see the old or the new file."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """`torch.save` through a temp file, so a kill never leaves a torn checkpoint."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    torch.save(state, tmp)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load_checkpoint(path: Path) -> dict[str, Any]:
    if not path.exists():
        raise BadInputError(f"{path}: checkpoint not found (is {path.parent} a finished or started run?)")
    return torch.load(path, map_location="cpu", weights_only=False)


def write_config(run: Path, info: dict[str, Any]) -> None:
    atomic_write_bytes(run / CONFIG, (json.dumps(info, indent=2) + "\n").encode())


def read_config(run: Path) -> dict[str, Any]:
    """The run's `config.json`; a clear error when the folder is not a run."""
    path = Path(run) / CONFIG
    if not path.exists():
        raise BadInputError(f"{run}: not a run directory (no {CONFIG}); train one with `snare-feat train`")
    return json.loads(path.read_text())


def append_metrics(run: Path, record: dict[str, Any]) -> None:
    """One line per epoch, flushed to disk before the checkpoint that covers it is written."""
    with open(run / METRICS, "a") as f:
        f.write(json.dumps(record) + "\n")
        f.flush()
        os.fsync(f.fileno())


def read_metrics(run: Path) -> list[dict[str, Any]]:
    """Complete lines of `metrics.jsonl` (a line torn by a kill is ignored)."""
    path = Path(run) / METRICS
    if not path.exists():
        return []
    records = []
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return records


def truncate_metrics(run: Path, last_epoch: int) -> list[dict[str, Any]]:
    """Drop lines of epochs after the checkpoint: those epochs are replayed on resume."""
    kept = [m for m in read_metrics(run) if m["epoch"] <= last_epoch]
    atomic_write_bytes(run / METRICS, "".join(json.dumps(m) + "\n" for m in kept).encode())
    return kept


def best_record(metrics: list[dict[str, Any]]) -> dict[str, Any]:
    """The epoch with the best validation accuracy on all entries (the earliest on ties)."""
    if not metrics:
        raise BadInputError("the run has no finished epoch yet")
    return max(metrics, key=lambda m: (m["val_all"], -m["epoch"]))


def run_summary(run: Path) -> dict[str, Any]:
    """Best and last validation accuracies of a run, from its metrics."""
    metrics = read_metrics(run)
    best, last = best_record(metrics), metrics[-1]

    def accs(m: dict[str, Any]) -> dict[str, float]:
        return {s: m[f"val_{s}"] for s in ("visual", "blind", "all")}

    info = read_config(run)
    return {
        "run_dir": str(run),
        "seed": info["config"]["seed"],
        "epochs_done": last["epoch"],
        "epochs": info["config"]["epochs"],
        "best_epoch": best["epoch"],
        "best": accs(best),
        "last": accs(last),
        "n_parameters": info["n_parameters"],
    }


def fraction(correct: int, total: int) -> float | None:
    """Accuracy as a fraction; None (JSON null) when the split has no entries (e.g. no blind ones)."""
    return correct / total if total else None
