"""A run directory as one object: its config.json read once and checked (it is untrusted input: a run may come
from someone else), the training config and input sizes it records, its model built through the registry, and
its checkpoints loaded with the one check of which code wrote them. Training (`--resume`), eval, predict and
ask open runs through `Run`."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from magic_model.config import TrainConfig
from magic_model.device import resolve_device
from magic_model.registry import ModelEntry, model_entry
from magic_model.rundir import BEST, CONFIG, check_trained_encoder, load_checkpoint, load_weights, read_config
from snare_features.errors import BadInputError

# What `last.pt` holds beside the weights for training to go on from it (train.fit writes them all, every epoch).
RESUME_STATE = ("epoch", "optimizer", "scheduler", "rng", "best")


@dataclass(frozen=True)
class Run:
    path: Path
    info: dict[str, Any]  # config.json as read (`rundir.read_config` checked its shape)
    config: TrainConfig  # its "config", resolved and checked

    @classmethod
    def open(cls, path: str | Path) -> Run:
        path = Path(path)
        info = read_config(path)
        return cls(path, info, TrainConfig.from_dict(info["config"], str(path / CONFIG)).resolved())

    @property
    def dims(self) -> dict[str, int]:
        """The input sizes the run was trained for (its store group's)."""
        return self.info["dims"]

    @property
    def entry(self) -> ModelEntry:
        return model_entry(self.config.model)

    def build_model(self) -> nn.Module:
        """The run's model, freshly initialised: the registry builds it from the recorded sizes and options."""
        return self.entry.build(self.dims, self.config.options)

    def checkpoint(self, name: str = BEST, *, resuming: bool = False) -> dict[str, Any]:
        """A checkpoint of the run, read without running code (`rundir.load_checkpoint`), trained on the group
        config.json names, and written by this code's layers: one that predates a change of the model's layers is
        refused for training on (`resuming`) and evaluated with a warning."""
        path = self.path / name
        state = load_checkpoint(path)
        check_trained_encoder(state, self.info, path)
        if resuming:
            _check_resume_state(state, path)
        found = state.get("format", 0)
        change = self.entry.predated_change(found)
        if change is not None and resuming:
            raise BadInputError(
                f"{path}: this {self.entry.title} run predates {change.what} (checkpoint format {found} < "
                f"{change.format}): it trained {change.before}, so it cannot go on with this code; evaluate it as "
                "it is, or train a new run with --out")
        if change is not None:
            warnings.warn(f"{path}: predates {change.what} (format {found}); its weights load unchanged and evaluate "
                          f"the same (the layers differ in training only), but it was trained {change.before}",
                          stacklevel=3)
        return state

    def load_model(self, name: str = BEST, device: str = "cpu") -> nn.Module:
        """The run's model with the weights of checkpoint `name` (best validation by default), on `device`, in
        eval mode."""
        model = self.build_model()
        load_weights(model, self.checkpoint(name), self.path / name)
        return model.to(resolve_device(device)).eval()


def _check_resume_state(state: dict[str, Any], path: Path) -> None:
    """A checkpoint to train on from: every part of the training state there, the epoch a count and the random
    state a tensor (a best.pt copied over last.pt, or an edited file, would otherwise fail deep in torch)."""
    missing = [k for k in RESUME_STATE if k not in state]
    if missing:
        raise BadInputError(f"{path}: holds no {', '.join(missing)}, so training cannot go on from it (a best.pt "
                            "holds weights only); evaluate the run as it is, or train a new run with --out")
    epoch = state["epoch"]
    if isinstance(epoch, bool) or not isinstance(epoch, int) or epoch < 0 or not isinstance(state["rng"],
                                                                                             torch.Tensor):
        raise BadInputError(f"{path}: its epoch ({str(epoch)[:40]}) or random state is not what training wrote")
