"""The training configuration: every option of `snare-feat train`, with each model's recipe."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from snare_features.errors import BadInputError
from snare_features.store import DEFAULT_STORE

# What the authors' code uses when an option is left unset (REFERENCE.md sections 3 and 4).
RECIPES: dict[str, dict[str, Any]] = {
    "magic": {"epochs": 75, "optimizer": "adamw", "weight_decay": 0.01, "warmup_steps": 10_000},
    "match": {"epochs": 50, "optimizer": "adam", "weight_decay": 0.0, "warmup_steps": 0},
    "zero-shot": {"epochs": 0, "optimizer": "none", "weight_decay": 0.0, "warmup_steps": 0},
}


@dataclass(frozen=True)
class TrainConfig:
    """One training run. `None` fields take the model's recipe (see `resolved`)."""

    train: str
    val: str
    out: str
    store: str = DEFAULT_STORE
    encoder: str | None = None
    model: str = "magic"
    object_context: bool = True
    view_context: bool = True
    views: int | None = None
    objects: int = 2
    epochs: int | None = None
    batch_size: int = 64
    eval_batch_size: int = 256
    lr: float = 1e-3
    optimizer: str | None = None
    weight_decay: float | None = None
    warmup_steps: int | None = None
    view_mask: float = 0.1
    lang_mask: float = 0.2
    dropout: float = 0.1
    label_smoothing: float = 0.1
    seed: int = 0
    eval_seed: int = 0  # fixes views / second objects / distractors at evaluation, the same for every seed

    def resolved(self) -> TrainConfig:
        """Fill unset fields from the model's recipe and check the values."""
        if self.model not in RECIPES:
            raise BadInputError(f"--model {self.model!r}: choose one of {', '.join(RECIPES)}")
        recipe = {k: v for k, v in RECIPES[self.model].items() if getattr(self, k) is None}
        cfg = dataclasses.replace(self, **recipe)
        if cfg.batch_size < 1 or cfg.eval_batch_size < 1:
            raise BadInputError("--batch-size must be at least 1")
        if cfg.epochs < 0 or cfg.warmup_steps < 0:
            raise BadInputError("--epochs and --warmup-steps must not be negative")
        for name in ("view_mask", "lang_mask", "dropout", "label_smoothing"):
            if not 0 <= getattr(cfg, name) < 1:
                raise BadInputError(f"{name} = {getattr(cfg, name)}: must be in [0, 1)")
        return cfg

    def model_options(self) -> dict[str, Any]:
        """Keyword arguments of `magic_model.models.build_model` besides the input dimensions."""
        return {
            "object_context": self.object_context,
            "view_context": self.view_context,
            "view_mask": self.view_mask,
            "lang_mask": self.lang_mask,
            "dropout": self.dropout,
        }

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise BadInputError(f"unknown training options: {', '.join(sorted(unknown))}")
        return cls(**values)
