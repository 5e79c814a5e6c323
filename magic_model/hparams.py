"""Each model's hyper-parameters, declared once, with their checks; the registry (`magic_model.registry`) says
which of them a run may set. Torch-free, so the command line can read the names and defaults without loading a
model. The defaults are the authors' code: MAGiC's from rcorona/magic_snare (branch pointe)
`vlg/snare-master/models/transformer.py` and `cfgs/peract/peract_pointe.yaml`, MATCH's from SNARE's
(snaredataset/snare) `models/single_cls.py` and `cfgs/match/match.yaml`."""

from __future__ import annotations

from dataclasses import dataclass, field

from snare_features.errors import BadInputError


def _fraction(owner: object, *names: str) -> None:
    for name in names:
        value = getattr(owner, name)
        if not 0 <= value < 1:  # NaN fails this too
            raise BadInputError(f"{name} = {value}: must be in [0, 1)")


@dataclass(frozen=True)
class MagicConfig:
    """MAGiC hyper-parameters; defaults are the authors' code (1,485,313 parameters at 512/512).

    `n_token_types` is 3 because the authors' `Embedding` has three rows although only the
    language and view types are used; keeping it reproduces their parameter count.
    """

    image_dim: int = 512
    text_width: int = 512
    width: int = 256
    layers: int = 3
    heads: int = 8
    feedforward: int = 256
    dropout: float = 0.1
    head_hidden: int = 128
    n_token_types: int = 3
    object_context: bool = True  # False: each object with the language in its own sequence (ablation)
    view_context: bool = True  # False: views max-pooled to one token before the transformer (ablation)
    view_mask: float = 0.1  # per-view key masking probability in training
    lang_mask: float = 0.2  # per-token language key masking probability in training

    def __post_init__(self) -> None:
        _fraction(self, "dropout", "view_mask", "lang_mask")
        if self.width % self.heads:  # torch's attention would stop on an assert deep in the model's build
            raise BadInputError(f"width = {self.width} and heads = {self.heads}: width must be a multiple of heads")


@dataclass(frozen=True)
class MatchConfig:
    """MATCH hyper-parameters (SNARE's `models/single_cls.py`): `[img; lang] -> 512 -> 256 -> 1`."""

    image_dim: int = 512
    embed_dim: int = 512
    hidden: tuple[int, ...] = field(default=(512, 256))
    dropout: float = 0.1

    def __post_init__(self) -> None:
        _fraction(self, "dropout")


@dataclass(frozen=True)
class ZeroShotConfig:
    """Only the dimensions: both embeddings must live in CLIP's joint space."""

    image_dim: int = 512
    embed_dim: int = 512

    def __post_init__(self) -> None:
        if self.image_dim != self.embed_dim:
            raise BadInputError(
                f"zero-shot needs image and pooled text embeddings of one size (CLIP's joint space); "
                f"the store has image_dim={self.image_dim}, pooled text dim={self.embed_dim}"
            )
