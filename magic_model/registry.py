"""The models a run can train, registered once, and every per-model question answered here: its config class
(which options apply, their defaults), the module and class that build it, its authors' training recipe,
whether it trains at all, whether its recipe warms the learning rate up, whether it reads token features, and
which checkpoints of it this code can go on training. Nothing outside this module tests a model's name.
Torch-free: nothing is imported until a model is built."""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field, fields
from typing import Any

from magic_model.hparams import MagicConfig, MatchConfig, ZeroShotConfig
from snare_features.errors import BadInputError

DIMS = ("image_dim", "text_width", "embed_dim")  # what the store decides, never a training option


@dataclass(frozen=True)
class LayerChange:
    """A change of a model's layers that its older checkpoints predate: their weights load into the new layers
    unchanged and evaluate the same, but training cannot go on from them (it would mix two recipes)."""

    format: int  # the first checkpoint format (rundir.CHECKPOINT_FORMAT) the changed layers wrote
    what: str  # the change, for messages
    before: str  # how the older runs trained, for messages


@dataclass(frozen=True)
class ModelEntry:
    name: str
    title: str  # its name in prose
    config_class: type
    module: str  # where the nn.Module lives
    class_name: str
    recipe: dict[str, Any]  # TrainConfig fields the authors' code sets for this model
    summary: str
    options_are: str = ""  # what its options are, for messages
    uses: tuple[str, ...] = field(default=())  # input dimensions its config takes
    trains: bool = True  # False: scored as it is (zero-shot), one evaluation and no optimizer
    layer_change: LayerChange | None = None

    @property
    def option_names(self) -> list[str]:
        """The hyper-parameters a run may set (its config's fields but the input sizes)."""
        return [f.name for f in fields(self.config_class) if f.name not in DIMS]

    def default_options(self) -> dict[str, Any]:
        defaults = self.config_class()
        return {name: getattr(defaults, name) for name in self.option_names}

    @property
    def warms_up(self) -> bool:
        """Whether its recipe warms the learning rate up (a study's or the demo's warm-up applies to it)."""
        return self.recipe["warmup_steps"] > 0

    @property
    def reads_tokens(self) -> bool:
        """Whether it reads the expression's token features (not only the pooled sentence)."""
        return "text_width" in self.uses

    def config(self, dims: dict[str, int], options: dict[str, Any]) -> Any:
        """The model's config from the store's input sizes and a run's options; unknown options refused."""
        unknown = [k for k in options if k not in self.option_names]
        if unknown:
            owners = [m for m in MODELS.values() if set(unknown) <= set(m.option_names)]
            where = f"; they are {owners[0].name}'s ({owners[0].options_are})" if owners else ""
            raise BadInputError(f"{', '.join(unknown)}: not options of model {self.name!r} (its options: "
                                f"{', '.join(self.option_names) or 'none'}){where}")
        defaults = self.config_class()
        for name, value in options.items():
            if not _same_type(value, getattr(defaults, name)):
                raise BadInputError(f"model option {name} = {value!r}: expected a value like "
                                    f"{getattr(defaults, name)!r}")
        return self.config_class(**{k: v for k, v in dims.items() if k in self.uses}, **options)

    def check_features(self, token_features: bool, where: str) -> None:
        """Refuse a group without token features for a model that reads tokens: it would learn without language
        (every token masked) and say nothing."""
        if self.reads_tokens and not token_features:
            pooled = " or ".join(f"--model {m.name}" for m in MODELS.values() if not m.reads_tokens)
            raise BadInputError(f"{where}: holds no token features (SNARE's released features hold the pooled "
                                f"sentence only), and model {self.name!r} reads the expression's tokens; use "
                                f"{pooled}, or extract the annotations with an encoder into this store")

    def predated_change(self, checkpoint_format: int) -> LayerChange | None:
        """The layer change a checkpoint of `checkpoint_format` predates, or None when this code wrote it."""
        change = self.layer_change
        return change if change is not None and checkpoint_format < change.format else None

    def build(self, dims: dict[str, int], options: dict[str, Any]) -> Any:
        """The nn.Module, its weights freshly initialised from torch's current seed."""
        module = importlib.import_module(self.module)
        return getattr(module, self.class_name)(self.config(dims, options))


MODELS: dict[str, ModelEntry] = {e.name: e for e in (
    ModelEntry("magic", "MAGiC", MagicConfig, "magic_model.models.magic", "Magic",
               {"epochs": 75, "optimizer": "adamw", "weight_decay": 0.01, "warmup_steps": 10_000},
               "one transformer over all objects' views and the language tokens",
               "MAGiC ablations and masking", ("image_dim", "text_width"),
               # checkpoint format 2: the authors' encoder layer (no dropout on the attention output, layers
               # initialised one by one); the layers differ in training only
               layer_change=LayerChange(2, "the authors' encoder layer",
                                        "with dropout on the attention output and identical initial layers")),
    ModelEntry("match", "MATCH", MatchConfig, "magic_model.models.match", "Match",
               {"epochs": 50, "optimizer": "adam", "weight_decay": 0.0, "warmup_steps": 0},
               "SNARE's baseline: max-pooled views and the pooled sentence, each object alone",
               "the scoring MLP", ("image_dim", "embed_dim")),
    ModelEntry("zero-shot", "zero-shot", ZeroShotConfig, "magic_model.models.zero_shot", "ZeroShot",
               {"epochs": 0, "optimizer": "none", "weight_decay": 0.0, "warmup_steps": 0},
               "CLIP alone: cosine of max-pooled views and the pooled sentence, no training",
               "", ("image_dim", "embed_dim"), trains=False),
)}
DEFAULT_MODEL = next(iter(MODELS))
assert all(set(e.uses) <= set(DIMS) for e in MODELS.values())


def _same_type(value: Any, default: Any) -> bool:
    """JSON-typed `value` fits where `default` stands: bools are bools, ints ints, floats any number, and
    sequences of ints sequences of ints."""
    if isinstance(default, bool):
        return isinstance(value, bool)
    if isinstance(default, int):
        return isinstance(value, int) and not isinstance(value, bool) and value > 0
    if isinstance(default, float):
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if isinstance(default, (tuple, list)):
        return isinstance(value, (tuple, list)) and all(_same_type(v, 1) for v in value)
    return isinstance(value, type(default))


def model_entry(name: str) -> ModelEntry:
    if name not in MODELS:
        raise BadInputError(f"--model {name!r}: choose one of {', '.join(MODELS)}")
    return MODELS[name]
