"""Each model's hyper-parameters, declared once, with their checks; the registry (`magic_model.registry`) says
which of them a run may set. Torch-free, so the command line can read the names and defaults without loading a
model. The defaults are the authors' code: MAGiC's from rcorona/magic_snare (branch pointe)
`vlg/snare-master/models/transformer.py` and `cfgs/peract/peract_pointe.yaml`, MATCH's from SNARE's
(snaredataset/snare) `models/single_cls.py` and `cfgs/match/match.yaml`."""

from __future__ import annotations

from dataclasses import dataclass, field

from snare_features.errors import BadInputError

# Bounds on what `--set` may build: beyond them a typo (width=100000000, layers=10**6) would fill memory or spend
# hours building Python objects before a one-line error could say so.
MAX_PARAMETERS = 1_000_000_000  # about 670x the authors' MAGiC
MAX_LAYERS = 1_000


def _linear(inputs: int, outputs: int) -> int:
    return inputs * outputs + outputs


def _check_size(title: str, parameters: int, layers: int, hint: str) -> None:
    if layers > MAX_LAYERS:
        raise BadInputError(f"{title} with {layers:,} layers: more than {MAX_LAYERS:,}; check {hint}")
    if parameters > MAX_PARAMETERS:
        raise BadInputError(f"{title} would have {parameters:.1e} parameters (limit {MAX_PARAMETERS:.0e}); "
                            f"check {hint}")


def _positive(title: str, **sizes: int) -> None:
    """Layer sizes and counts: 0 or less would build an empty or invalid layer, or divide by zero, deep in torch."""
    for name, value in sizes.items():
        if value < 1:
            raise BadInputError(f"{title}: {name} = {value}: must be at least 1")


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
        _positive("MAGiC", image_dim=self.image_dim, text_width=self.text_width, width=self.width, layers=self.layers,
                  heads=self.heads, feedforward=self.feedforward, head_hidden=self.head_hidden,
                  n_token_types=self.n_token_types)
        if self.width % self.heads:  # torch's attention would stop on an assert deep in the model's build
            raise BadInputError(f"width = {self.width} and heads = {self.heads}: width must be a multiple of heads")
        _check_size("MAGiC", self.parameters(), self.layers, "width, layers, feedforward, head_hidden")

    def parameters(self) -> int:
        """Trainable parameters of the model this config builds (1,485,313 at the defaults), without building it."""
        w, f = self.width, self.feedforward
        layer = _linear(w, 3 * w) + _linear(w, w) + _linear(w, f) + _linear(f, w) + 2 * 2 * w  # attention, FFN, norms
        projections = _linear(self.image_dim, w) + _linear(self.text_width, w) + 2 * 2 * w  # Linear, LayerNorm each
        head = _linear(w, self.head_hidden) + _linear(self.head_hidden, 1)
        return projections + self.n_token_types * w + self.layers * layer + 2 * w + head


@dataclass(frozen=True)
class MatchConfig:
    """MATCH hyper-parameters (SNARE's `models/single_cls.py`): `[img; lang] -> 512 -> 256 -> 1`."""

    image_dim: int = 512
    embed_dim: int = 512
    hidden: tuple[int, ...] = field(default=(512, 256))
    dropout: float = 0.1

    def __post_init__(self) -> None:
        _fraction(self, "dropout")
        _positive("MATCH", image_dim=self.image_dim, embed_dim=self.embed_dim,
                  **{f"hidden[{i}]": size for i, size in enumerate(self.hidden)})
        _check_size("MATCH", self.parameters(), len(self.hidden), "hidden")

    def parameters(self) -> int:
        """Trainable parameters of the scoring MLP, without building it."""
        sizes = [self.image_dim + self.embed_dim, *self.hidden, 1]
        return sum(_linear(a, b) for a, b in zip(sizes[:-1], sizes[1:], strict=True))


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
