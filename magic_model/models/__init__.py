"""Model registry: build any model from its name, the store's dimensions and the run options."""

from __future__ import annotations

from torch import nn

from magic_model.models.magic import Magic, MagicConfig
from magic_model.models.match import Match, MatchConfig
from magic_model.models.zero_shot import ZeroShot, ZeroShotConfig
from snare_features.errors import BadInputError

MODEL_NAMES = ("magic", "match", "zero-shot")


def build_model(
    name: str,
    *,
    image_dim: int,
    text_width: int,
    embed_dim: int,
    object_context: bool = True,
    view_context: bool = True,
    view_mask: float = 0.1,
    lang_mask: float = 0.2,
    dropout: float = 0.1,
) -> nn.Module:
    """One place that maps CLI/config options to model configs, so train and evaluate agree."""
    if name == "magic":
        return Magic(
            MagicConfig(
                image_dim=image_dim,
                text_width=text_width,
                dropout=dropout,
                object_context=object_context,
                view_context=view_context,
                view_mask=view_mask,
                lang_mask=lang_mask,
            )
        )
    if not (object_context and view_context):
        raise BadInputError(
            f"--no-object-context / --no-view-context are MAGiC ablations, not options of {name!r}"
        )
    if name == "match":
        return Match(MatchConfig(image_dim=image_dim, embed_dim=embed_dim, dropout=dropout))
    if name == "zero-shot":
        return ZeroShot(ZeroShotConfig(image_dim=image_dim, embed_dim=embed_dim))
    raise BadInputError(f"unknown model {name!r}; choose one of {', '.join(MODEL_NAMES)}")


def n_parameters(model: nn.Module) -> int:
    """Trainable parameters (what the paper and config.json report)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


__all__ = [
    "MODEL_NAMES",
    "Magic",
    "MagicConfig",
    "Match",
    "MatchConfig",
    "ZeroShot",
    "ZeroShotConfig",
    "build_model",
    "n_parameters",
]
