"""The training configuration: every option of `snare-feat train`, and how the command line's options map onto it
(`model_options`, `resume_changes`). Each model's recipe and hyper-parameters come from the registry
(`magic_model.registry`); a run records them all, resolved, in its config.json."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

from magic_model.registry import DEFAULT_MODEL, model_entry
from snare_features.devices import AUTO, check_device, check_precision
from snare_features.errors import BadInputError
from snare_features.store import DEFAULT_STORE

# Evaluation with fewer views than stored draws them again this many times, each entry scored once per draw
# and all draws pooled, as the authors' dataset does (`__len__` * 10 when n_views != 8, data/dataset.py).
EVAL_VIEW_DRAWS = 10
ORDERS = ("file", "shuffle")  # training order: the file's (the authors' `shuffle: False`), or shuffled per epoch

# Options a resumed run may change (more epochs); the others define the run, and its config.json keeps them.
RESUMABLE_CHANGES = ("epochs", "device")

# Model options that runs before the registry kept as TrainConfig fields, with the value they then had.
_LEGACY_OPTIONS = {"object_context": True, "view_context": True, "view_mask": 0.1, "lang_mask": 0.2, "dropout": 0.1}


@dataclass(frozen=True)
class TrainConfig:
    """One training run. `None` fields take the model's recipe (see `resolved`)."""

    train: str
    val: str
    out: str
    store: str = DEFAULT_STORE
    encoder: str | None = None
    model: str = DEFAULT_MODEL
    options: dict[str, Any] = field(default_factory=dict)  # the model's hyper-parameters (its config's fields)
    views: int | None = None
    objects: int = 2
    epochs: int | None = None
    batch_size: int = 64
    eval_batch_size: int = 256
    lr: float = 1e-3
    optimizer: str | None = None
    weight_decay: float | None = None
    warmup_steps: int | None = None
    data_order: str = "file"  # the authors' (shuffle: False); "shuffle": a new order every epoch
    label_smoothing: float = 0.1
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda | cuda:N; where a session ran is recorded in config.json's sessions
    # auto | fp32 | bf16 | fp16 autocast. auto (devices.auto_precision) is made concrete when the run starts and
    # config.json records that; None (runs recorded before auto): bf16 on CUDA, fp32 on CPU, every session
    precision: str | None = AUTO
    eval_seed: int = 0  # fixes views / second objects / distractors at evaluation, the same for every seed

    def resolved(self) -> TrainConfig:
        """Fill unset fields from the model's recipe, every model option from its config's defaults, and
        check the values (the model's config checks its own)."""
        entry = model_entry(self.model)
        recipe = {k: v for k, v in entry.recipe.items() if getattr(self, k) is None}
        options = entry.default_options() | self.options
        options = json.loads(json.dumps(options))  # as config.json holds them (tuples are lists)
        entry.config({}, options)  # unknown options and out-of-range values are refused here
        cfg = dataclasses.replace(self, **recipe, options=options)
        if cfg.batch_size < 1 or cfg.eval_batch_size < 1:
            raise BadInputError("--batch-size must be at least 1")
        if entry.trains and cfg.epochs < 1:
            raise BadInputError(f"--epochs {cfg.epochs}: a {cfg.model} run trains for at least 1 epoch")
        if cfg.epochs < 0 or cfg.warmup_steps < 0:
            raise BadInputError("--epochs and --warmup-steps must not be negative")
        if cfg.views is not None and cfg.views < 1:
            raise BadInputError(f"--views {cfg.views}: at least 1 view per object")
        if cfg.objects < 2:
            raise BadInputError(f"--objects {cfg.objects}: need at least 2 candidate objects")
        if entry.trains and not (math.isfinite(cfg.lr) and cfg.lr > 0):
            raise BadInputError(f"--lr {cfg.lr}: must be a positive finite number")
        if not (math.isfinite(cfg.weight_decay) and cfg.weight_decay >= 0):
            raise BadInputError(f"weight_decay {cfg.weight_decay}: must be a finite number >= 0")
        if cfg.precision is not None:
            check_precision(cfg.precision)
        check_device(cfg.device)
        if cfg.data_order not in ORDERS:
            raise BadInputError(f"--data-order {cfg.data_order!r}: choose {' or '.join(ORDERS)}")
        if not 0 <= cfg.label_smoothing < 1:  # NaN fails this too
            raise BadInputError(f"label_smoothing = {cfg.label_smoothing}: must be in [0, 1)")
        return cfg

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any], where: str = "config") -> TrainConfig:
        """A config read from disk (config.json, sweep.json): unknown keys and wrong types are refused."""
        if not isinstance(values, dict):
            raise BadInputError(f"{where}: expected an object of training options")
        fields = {f.name: f for f in dataclasses.fields(cls)}
        values = _moved_options(values, where)
        unknown = set(values) - set(fields)
        if unknown:
            raise BadInputError(f"{where}: unknown training options: {', '.join(sorted(unknown))}")
        for name, value in values.items():
            allowed = _TYPES[fields[name].type]
            if isinstance(value, bool) and bool not in allowed or not isinstance(value, allowed):
                raise BadInputError(f"{where}: {name} = {value!r} is not of type {fields[name].type}")
        return cls(**values)

    def differences(self, options: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
        """`{name: (this config's value, the given one)}` for each given option (a field, or a model option by its
        own name) whose value differs."""
        current = {**dataclasses.asdict(self), **self.options}  # model options are given like the others
        # precision auto asks for no setting but the device's native one: whatever a run made of it is that
        return {k: (current.get(k), v) for k, v in options.items()
                if current.get(k) != v and not (k == "precision" and v == AUTO)}

    def with_changes(self, options: dict[str, Any], where: str) -> tuple[TrainConfig, dict[str, Any]]:
        """The config of a resumed run given `options` again: equal values are fine, `epochs` may change
        (the caller rewrites `where`), any other difference is refused. Returns the config and the changes
        as `{name: {"was": old, "now": new}}`."""
        differ = self.differences(options)
        refused = {k: v for k, v in differ.items() if k not in RESUMABLE_CHANGES}
        if refused:
            listing = ", ".join(f"{k} = {old!r} (given {new!r})" for k, (old, new) in refused.items())
            raise BadInputError(f"{where}: a resumed run keeps its options: {listing}; start a new run with --out "
                                "for other options")
        cfg = dataclasses.replace(self, **{k: new for k, (_, new) in differ.items()}).resolved()
        return cfg, {k: {"was": old, "now": new} for k, (old, new) in differ.items()}


def warmup_warning(cfg: TrainConfig, train_entries: int) -> str | None:
    """A line when the LR warm-up outlasts the whole run (the learning rate then never reaches --lr), else None.
    The paper's 10,000 steps fit SNARE's 39,104 training entries (611 steps an epoch, 75 epochs); a small
    benchmark's run can be shorter than its warm-up. The value is kept as given: the user decides."""
    steps = cfg.epochs * -(-train_entries // cfg.batch_size)
    if not cfg.warmup_steps or cfg.warmup_steps <= steps:
        return None
    return (f"--warmup-steps {cfg.warmup_steps} is longer than the whole run ({cfg.epochs} epochs x "
            f"{-(-train_entries // cfg.batch_size)} batches = {steps} steps): the learning rate ends at "
            f"{100 * steps / cfg.warmup_steps:.2g} % of --lr {cfg.lr:g}; give --warmup-steps {steps} or fewer to "
            "reach it")


def _moved_options(values: dict[str, Any], where: str) -> dict[str, Any]:
    """A config written before the registry (model options as top-level fields): those options moved into
    `options` where the model has them, dropped where it has not and they hold what the run then used.
    A config without `data_order` predates it: those runs shuffled every epoch."""
    if "data_order" not in values:
        values = {**values, "data_order": "shuffle"}
    legacy = {k: values[k] for k in _LEGACY_OPTIONS if k in values}
    if not legacy:
        return values
    model = values.get("model", DEFAULT_MODEL)
    names = model_entry(model).option_names if isinstance(model, str) else []
    stray = [k for k, v in legacy.items() if k not in names and v != _LEGACY_OPTIONS[k]]
    if stray:
        raise BadInputError(f"{where}: {', '.join(stray)} are not options of model {model!r}")
    options = {k: v for k, v in legacy.items() if k in names} | dict(values.get("options") or {})
    return {k: v for k, v in values.items() if k not in legacy} | {"options": options}


# The field annotations (strings, under `from __future__ import annotations`) as the types JSON gives.
_TYPES: dict[str, tuple[type, ...]] = {
    "str": (str,),
    "str | None": (str, type(None)),
    "int": (int,),
    "int | None": (int, type(None)),
    "float": (int, float),
    "float | None": (int, float, type(None)),
    "bool": (bool,),
    "dict[str, Any]": (dict,),
}


def absolute(path: str | Path) -> str:
    """Local paths become absolute (a run must work from any folder); fsspec URLs stay as given."""
    return str(path) if "://" in str(path) else str(Path(path).resolve())


TRAINING_FIELDS = frozenset(f.name for f in dataclasses.fields(TrainConfig))


def parse_settings(pairs: Sequence[str] | None) -> dict[str, Any]:
    """`--set NAME=VALUE` pairs as model options: VALUE is read as JSON (`64`, `0.2`, `true`, `[512, 256]`), data
    and never code; which names a model has and what type each takes, its config checks (`ModelEntry.config`)."""
    settings: dict[str, Any] = {}
    for pair in pairs or ():
        name, equals, text = pair.partition("=")
        name = name.strip().replace("-", "_")
        if not equals or not name.isidentifier():
            raise BadInputError(f"--set {pair!r}: expected NAME=VALUE, e.g. --set width=128")
        if name in TRAINING_FIELDS:
            raise BadInputError(f"--set {name}: a training option, not a model option; give "
                                f"--{name.replace('_', '-')}")
        try:
            value = json.loads(text)
        except ValueError:
            raise BadInputError(f"--set {pair!r}: {text!r} is not a value; give a number, true/false or a list "
                                "like [512, 256]") from None
        if name in settings and settings[name] != value:
            raise BadInputError(f"--set {name}: given twice ({settings[name]!r} and {value!r})")
        settings[name] = value
    return settings


def model_options(*, no_object_context: bool = False, no_view_context: bool = False, view_mask: float | None = None,
                  lang_mask: float | None = None, dropout: float | None = None,
                  settings: dict[str, Any] | None = None) -> dict[str, Any]:
    """The model options that `train`'s flags and `--set NAME=VALUE` give (`--no-object-context` is
    `object_context = False`, a value left out is None); the rest take the model's defaults. An option given by its
    flag and by `--set` is refused rather than one of them silently winning."""
    given = {"object_context": False if no_object_context else None, "view_context": False if no_view_context else None,
             "view_mask": view_mask, "lang_mask": lang_mask, "dropout": dropout}
    flags = {k: v for k, v in given.items() if v is not None}
    both = sorted(set(flags) & set(settings or {}))
    if both:
        raise BadInputError(f"--set {both[0]}: that option has its own flag, given too; give it once")
    return flags | dict(settings or {})


def _plain(value: Any) -> Any:
    return value.value if isinstance(value, Enum) else value


# `train`'s options (by their parameter names) as TrainConfig fields or model options: what `--resume` compares
# with the run's config. Options not here (--out, --seeds, --progress ...) are not part of a run's config.
RESUME_OPTIONS: dict[str, tuple[str, Callable[[Any], Any]]] = {
    "train": ("train", absolute), "val": ("val", absolute), "store": ("store", absolute),
    "encoder": ("encoder", _plain), "model": ("model", _plain),
    "no_object_context": ("object_context", lambda v: not v), "no_view_context": ("view_context", lambda v: not v),
    **{name: (name, _plain) for name in ("views", "objects", "epochs", "batch_size", "lr", "warmup_steps", "view_mask",
                                         "lang_mask", "dropout", "seed", "data_order", "device", "precision")},
}


def resume_changes(given: dict[str, Any]) -> dict[str, Any]:
    """`train` options given again with `--resume` (`{parameter name: value}`, Enums or plain values) as the config
    fields and model options they set, for `TrainConfig.with_changes`; options that are not part of a run's
    config are left out."""
    changes = {}
    for name, value in given.items():
        if name == "settings":  # --set NAME=VALUE: model options, compared by their own names
            changes.update(parse_settings(value))
        elif name in RESUME_OPTIONS:
            field_name, convert = RESUME_OPTIONS[name]
            changes[field_name] = convert(value)
    return changes
