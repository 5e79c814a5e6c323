"""The files of a run directory, each written so that a kill at any instant leaves a usable run.

`config.json` (options, n_parameters, encoder key, store, input dimensions), `metrics.jsonl`
(one line per finished epoch), `last.pt` (everything needed to resume), `best.pt` (weights of the
best validation epoch; both record the encoder group they were trained on), `curves.png`, `.lock`
while a process writes the run, and the folder marker (`fileio.MARKER`). Checkpoints hold tensors
and plain values only and are read with `weights_only=True`: a shared run directory cannot make
`eval` or `--resume` run code.
"""

from __future__ import annotations

import json
import os
import pickle
import zipfile
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

import torch

from snare_features.errors import BadInputError
from snare_features.fileio import atomic_write, owner_lock, parse_json, plain_name, read_json

CONFIG, METRICS, LAST, BEST, CURVES = "config.json", "metrics.jsonl", "last.pt", "best.pt", "curves.png"
LOCK = ".lock"


CHECKPOINT_FORMAT = 2  # bump when what a checkpoint holds (or the model that wrote it) changes
# Which formats a model's runs can go on training from is the registry's (`ModelEntry.layer_change`): format 2 is
# MAGiC's change to the authors' encoder layer.


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """`torch.save` through a temp file, so a kill never leaves a torn checkpoint. Only tensors and plain
    values go in (the format `torch.load(weights_only=True)` reads), with the format version."""
    atomic_write(path, lambda tmp: torch.save({"format": CHECKPOINT_FORMAT, **state}, tmp))


def load_checkpoint(path: Path) -> dict[str, Any]:
    """A checkpoint read with `weights_only=True`: a file that needs any other object to unpickle (which
    could run code) is refused, never executed."""
    if not path.exists():
        raise BadInputError(f"{path}: checkpoint not found (is {path.parent} a finished or started run?)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        first = str(err).strip().splitlines()[-1] if str(err).strip() else type(err).__name__
        raise BadInputError(f"{path}: refused: the checkpoint holds Python objects other than tensors and plain "
                            f"values, and unpickling them could run code ({first[:200]})") from None
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile) as err:
        raise BadInputError(f"{path}: not a readable checkpoint ({type(err).__name__}: "
                            f"{str(err).splitlines()[0][:200] if str(err) else ''})") from None
    if not isinstance(state, dict) or "model" not in state:
        raise BadInputError(f"{path}: not a snare-feat checkpoint (no model weights in it)")
    found = state.get("format", 0)
    if isinstance(found, bool) or not isinstance(found, int):
        raise BadInputError(f"{path}: checkpoint format {str(found)[:40]!r} is not a whole number")
    return state


def lock_run(run: Path) -> AbstractContextManager[None]:
    """One writer per run directory: a second `train --out RUN` or `--resume RUN` while one runs is refused
    (naming the owner pid); the lock of a killed run is taken over."""
    return owner_lock(str(Path(run).resolve() / LOCK), f"{run}: this run")


def write_config(run: Path, info: dict[str, Any]) -> None:
    atomic_write(run / CONFIG, (json.dumps(info, indent=2) + "\n").encode())


def read_config(run: Path) -> dict[str, Any]:
    """The run's `config.json`; a clear error when the folder is not a run or the file is junk."""
    path = Path(run) / CONFIG
    if not path.exists():
        raise BadInputError(f"{run}: not a run directory (no {CONFIG}); train one with `snare-feat train`")
    info = read_json(path, "run config")
    if not isinstance(info, dict) or not isinstance(info.get("config"), dict):
        raise BadInputError(f"{path}: not a snare-feat run config (expected 'config' and 'dims')")
    dims = info.get("dims")
    if not isinstance(dims, dict) or set(dims) != {"image_dim", "text_width", "embed_dim"} or not all(
            isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in dims.values()):
        raise BadInputError(f"{path}: 'dims' must give image_dim, text_width and embed_dim as positive integers")
    for where, key in ((f"{path}: encoder", info.get("encoder")), (f"{path}: config.encoder",
                                                                   info["config"].get("encoder"))):
        if key is not None:
            plain_name(key, where)  # a store group's name: a path here would open (or write) outside the store
    return info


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
    for line in path.read_text(errors="replace").splitlines():
        try:
            record = parse_json(line, str(path))
        except BadInputError:
            break
        if not isinstance(record, dict) or not isinstance(record.get("epoch"), int):
            break
        records.append(record)
    return records


def truncate_metrics(run: Path, last_epoch: int) -> list[dict[str, Any]]:
    """Drop lines of epochs after the checkpoint: those epochs are replayed on resume."""
    kept = [m for m in read_metrics(run) if m["epoch"] <= last_epoch]
    atomic_write(run / METRICS, "".join(json.dumps(m) + "\n" for m in kept).encode())
    return kept


def best_record(metrics: list[dict[str, Any]]) -> dict[str, Any]:
    """The epoch with the best validation accuracy on all entries (the earliest on ties)."""
    if not metrics:
        raise BadInputError("the run has no finished epoch yet")
    return max(metrics, key=lambda m: (m["val_all"], -m["epoch"]))


def summarize(run: Path, config: dict[str, Any], metrics: list[dict[str, Any]], n_parameters: int
              ) -> dict[str, Any]:
    """Best and last validation accuracies of a run."""
    best, last = best_record(metrics), metrics[-1]

    def accs(m: dict[str, Any]) -> dict[str, float]:
        return {s: m.get(f"val_{s}") for s in ("visual", "blind", "all")}

    return {
        "run_dir": str(run),
        "seed": config["seed"],
        "epochs_done": last["epoch"],
        "epochs": config["epochs"],
        "best_epoch": best["epoch"],
        "best": accs(best),
        "last": accs(last),
        "n_parameters": n_parameters,
    }


def run_summary(run: Path) -> dict[str, Any]:
    """`summarize` of a run directory, from its files (sweeps, compare)."""
    info = read_config(run)
    metrics = read_metrics(run)
    if not metrics:
        raise BadInputError(f"{run}: the run has no finished epoch yet; continue it with "
                            f"`snare-feat train --resume {run}`")
    return summarize(run, info["config"], metrics, info.get("n_parameters", 0))


def check_trained_encoder(state: dict[str, Any], info: dict[str, Any], path: Path) -> None:
    """The encoder group a checkpoint was trained on (its `encoder`) must be the one the run's config.json names:
    a config.json edited to name another group of the same sizes would otherwise feed the weights other features
    without a word. Checkpoints written before this record carry none and are taken as their config says."""
    trained_on = state.get("encoder")
    if trained_on is None:
        return
    named = {info.get("encoder"), info["config"].get("encoder")} - {None}
    if named != {trained_on}:
        raise BadInputError(f"{path}: trained on encoder group {trained_on}, but {path.parent / CONFIG} names "
                            f"{', '.join(sorted(map(str, named))) or 'none'}; was config.json edited? Put back "
                            f"{trained_on}, or train a new run on the other group")


def load_weights(model: torch.nn.Module, state: dict[str, Any], path: Path) -> None:
    """Checkpoint weights into the model that config.json describes; a mismatch (a replaced config.json,
    a checkpoint of another run) is one clear error, not a torch traceback."""
    try:
        model.load_state_dict(state["model"])
    except (RuntimeError, KeyError, TypeError, AttributeError) as err:
        detail = " ".join(str(err).split())[:300]
        raise BadInputError(f"{path}: its weights do not fit the model described by {path.parent / CONFIG} "
                            f"({detail}); was config.json replaced or the checkpoint copied from another run?"
                            ) from None


def fraction(correct: int, total: int) -> float | None:
    """Accuracy as a fraction; None (JSON null) when the split has no entries (e.g. no blind ones)."""
    return correct / total if total else None
