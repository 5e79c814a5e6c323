"""Model properties on tensors made here: symmetries, masking, padding, capacity, parameter count."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from magic_model.models import (
    Magic,
    MagicConfig,
    Match,
    MatchConfig,
    ZeroShot,
    ZeroShotConfig,
    build_model,
    n_parameters,
)
from magic_model.models.layers import smoothed_cross_entropy
from snare_features.errors import BadInputError

pytestmark = pytest.mark.usefixtures("one_torch_thread")

B, M, K, DI, L, W, E = 6, 3, 4, 24, 7, 20, 24
SMALL = dict(image_dim=DI, text_width=W, width=32, heads=4, feedforward=32, head_hidden=16)
VARIANTS = {
    "magic": lambda: Magic(MagicConfig(**SMALL)),
    "no-object-context": lambda: Magic(MagicConfig(**SMALL, object_context=False)),
    "no-view-context": lambda: Magic(MagicConfig(**SMALL, view_context=False)),
    "no-context": lambda: Magic(MagicConfig(**SMALL, object_context=False, view_context=False)),
    "match": lambda: Match(MatchConfig(image_dim=DI, embed_dim=E, hidden=(32, 16))),
    "zero-shot": lambda: ZeroShot(ZeroShotConfig(image_dim=DI, embed_dim=E)),
}



def inputs(seed: int = 0, b: int = B) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    lengths = torch.randint(2, L + 1, (b,), generator=g)
    pad = torch.arange(L)[None] >= lengths[:, None]
    return (
        torch.randn(b, M, K, DI, generator=g),
        torch.randn(b, L, W, generator=g),
        pad,
        torch.randn(b, E, generator=g),
    )


def model(name: str) -> torch.nn.Module:
    torch.manual_seed(0)
    return VARIANTS[name]().eval()


def test_default_magic_parameter_count() -> None:
    m = build_model("magic", image_dim=512, text_width=512, embed_dim=512)
    assert n_parameters(m) == 1_485_313


@pytest.mark.parametrize("options", [{}, {"width": 64, "heads": 4, "feedforward": 96, "head_hidden": 32, "layers": 2},
                                     {"layers": 5, "n_token_types": 2, "view_context": False}])
def test_a_configs_parameter_count_is_known_before_the_model_is_built(options: dict) -> None:
    """What `--set` bounds (hparams.MAX_PARAMETERS) is counted from the config alone; it is the built model's."""
    config = MagicConfig(image_dim=DI, text_width=W, **options)
    assert config.parameters() == n_parameters(Magic(config))
    for hidden in ((512, 256), (), (7, 5, 3)):
        match = MatchConfig(image_dim=DI, embed_dim=E, hidden=hidden)
        assert match.parameters() == n_parameters(Match(match))


@pytest.mark.parametrize(("build", "message"), [
    (lambda: MagicConfig(width=100_000_000), "MAGiC would have 1.2e+17 parameters (limit 1e+09); check width"),
    (lambda: MagicConfig(layers=1_000_000), "MAGiC with 1,000,000 layers: more than 1,000"),
    (lambda: MatchConfig(hidden=(1_000_000, 1_000_000)), "MATCH would have 1.0e+12 parameters"),
    (lambda: MatchConfig(hidden=(8,) * 5000), "MATCH with 5,000 layers: more than 1,000; check hidden"),
])
def test_a_config_too_large_to_build_is_refused_before_anything_is_allocated(build, message: str) -> None:
    with pytest.raises(BadInputError, match=message.replace("+", r"\+").replace("(", r"\(").replace(")", r"\)")):
        build()


@pytest.mark.parametrize(("build", "message"), [
    (lambda: MagicConfig(heads=0), "MAGiC: heads = 0: must be at least 1"),  # was a ZeroDivisionError
    (lambda: MagicConfig(width=0), "MAGiC: width = 0: must be at least 1"),  # was built: an empty model
    (lambda: MagicConfig(layers=-1), "MAGiC: layers = -1: must be at least 1"),
    (lambda: MagicConfig(feedforward=0), "MAGiC: feedforward = 0: must be at least 1"),
    (lambda: MagicConfig(head_hidden=-3), "MAGiC: head_hidden = -3: must be at least 1"),
    (lambda: MatchConfig(hidden=(256, 0)), r"MATCH: hidden\[1\] = 0: must be at least 1"),
    (lambda: MatchConfig(image_dim=0), "MATCH: image_dim = 0: must be at least 1"),
])
def test_a_size_below_one_is_refused_in_one_line(build, message: str) -> None:
    with pytest.raises(BadInputError, match=message):
        build()


@pytest.mark.parametrize("name", VARIANTS)
def test_swapping_objects_swaps_logits(name: str) -> None:
    m, (img, tok, pad, pooled) = model(name), inputs()
    perm = torch.tensor([2, 0, 1])
    with torch.no_grad():
        torch.testing.assert_close(m(img[:, perm], tok, pad, pooled), m(img, tok, pad, pooled)[:, perm])


@pytest.mark.parametrize("name", VARIANTS)
def test_permuting_views_leaves_logits_unchanged(name: str) -> None:
    m, (img, tok, pad, pooled) = model(name), inputs()
    with torch.no_grad():
        torch.testing.assert_close(m(img[:, :, [3, 1, 0, 2]], tok, pad, pooled), m(img, tok, pad, pooled))


@pytest.mark.parametrize("name", ["magic", "no-object-context", "no-view-context", "no-context"])
def test_masking_is_off_in_eval_and_on_in_train(name: str) -> None:
    m, (img, tok, pad, pooled) = model(name), inputs()
    unmasked = VARIANTS[name]()
    unmasked.config = dataclasses.replace(m.config, view_mask=0.0, lang_mask=0.0)
    unmasked.load_state_dict(m.state_dict())
    unmasked.eval()
    m.config = dataclasses.replace(m.config, view_mask=0.9, lang_mask=0.9, dropout=0.0)
    with torch.no_grad():
        torch.testing.assert_close(m(img, tok, pad, pooled), unmasked(img, tok, pad, pooled), rtol=0, atol=0)
        m.train()
        for module in m.modules():  # dropout off: any train/eval difference now comes from masking
            if isinstance(module, torch.nn.Dropout):
                module.p = 0.0
        out = m(img, tok, pad, pooled)
        assert torch.isfinite(out).all(), "a fully masked sequence must fall back to its padding mask"
        assert not torch.allclose(out, unmasked(img, tok, pad, pooled))


@pytest.mark.parametrize("name", VARIANTS)
def test_padding_tokens_never_change_the_output(name: str) -> None:
    m, (img, tok, pad, pooled) = model(name), inputs()
    extra = 5
    tok_padded = torch.cat([tok, 100 * torch.randn(B, extra, W)], dim=1)
    pad_padded = torch.cat([pad, torch.ones(B, extra, dtype=torch.bool)], dim=1)
    garbage = torch.where(
        pad[..., None], 1e3 * torch.randn_like(tok), tok
    )  # features under padding are noise
    with torch.no_grad():
        ref = m(img, tok, pad, pooled)
        torch.testing.assert_close(m(img, tok_padded, pad_padded, pooled), ref, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(m(img, garbage, pad, pooled), ref, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("name", ["magic", "no-object-context", "no-view-context", "no-context", "match"])
def test_overfits_a_small_batch(name: str) -> None:
    torch.manual_seed(0)
    m = VARIANTS[name]()
    img, tok, pad, pooled = inputs(seed=1, b=16)
    labels = torch.randint(0, M, (16,), generator=torch.Generator().manual_seed(2))
    opt = torch.optim.AdamW(m.parameters(), lr=3e-3)
    for _ in range(150):
        m.train()
        loss = smoothed_cross_entropy(m(img, tok, pad, pooled), labels, alpha=0.1)
        opt.zero_grad()
        loss.backward()
        opt.step()
    m.eval()
    with torch.no_grad():
        assert (m(img, tok, pad, pooled).argmax(-1) == labels).all()


def test_smoothed_ce_matches_reference_targets() -> None:
    logits = torch.tensor([[2.0, -1.0], [0.5, 0.3]])
    labels = torch.tensor([0, 1])
    targets = torch.tensor([[0.95, 0.05], [0.05, 0.95]])
    expected = -(targets * logits.log_softmax(-1)).sum(-1).mean()
    torch.testing.assert_close(smoothed_cross_entropy(logits, labels, alpha=0.1), expected)


def test_zero_shot_needs_joint_embedding_space() -> None:
    with pytest.raises(BadInputError, match="image_dim=512, pooled text dim=768"):
        build_model("zero-shot", image_dim=512, text_width=512, embed_dim=768)


def test_ablation_flags_are_magic_only() -> None:
    with pytest.raises(BadInputError, match="MAGiC ablations"):
        build_model("match", image_dim=8, text_width=8, embed_dim=8, object_context=False)
