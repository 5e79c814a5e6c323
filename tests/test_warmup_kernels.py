"""The warm-up's faster kernels: the share's views made in its thread and torch's average pools with a faster
backward give the same values to the bit; the text tower over the share's longest description gives open_clip's
embeddings and gradients up to rounding, and only where its causal mask makes that so."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from magic_model.demo import DEMO_CONFIG

MEAN, STD = torch.tensor([0.48, 0.46, 0.41]).view(1, -1, 1, 1), torch.tensor([0.27, 0.26, 0.28]).view(1, -1, 1, 1)


def normalise(images: torch.Tensor) -> torch.Tensor:
    return images.to(torch.float32).div_(255).sub_(MEAN).div_(STD)


def padded_crops(images: torch.Tensor, rng: np.random.Generator, pad: int = 4) -> torch.Tensor:
    """The warm-up's augmentation as it was written until 2026-12-25: replicate padding, a crop each, flips."""
    n, _, h, w = images.shape
    padded = torch.nn.functional.pad(images, (pad, pad, pad, pad), mode="replicate")
    dy, dx = rng.integers(0, 2 * pad + 1, size=(2, n))
    out = torch.stack([padded[i, :, dy[i]:dy[i] + h, dx[i]:dx[i] + w] for i in range(n)])
    flip = torch.from_numpy(rng.random(n) < 0.5)
    out[flip] = out[flip].flip(-1)
    return out


def test_a_shares_views_are_the_views_the_whole_batch_gave_gathered_shifted_and_normalised() -> None:
    """Shifting the uint8 views in the share's thread and normalising them after gives, to the bit, the share of
    the batch that was normalised, then shifted by crops of its padded views, then copied channels-last."""
    from snare_features.producers.share_views import draw_shifts, share_views

    images = torch.randint(0, 256, (9, 8, 3, 20, 24), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    for seed in range(4):
        rng = np.random.default_rng(seed)
        rows, views = torch.from_numpy(rng.integers(0, 9, 12)), torch.from_numpy(rng.integers(0, 8, 12))
        state = rng.bit_generator.state
        whole = padded_crops(normalise(images[rows, views]), rng)
        rng.bit_generator.state = state
        shifts = draw_shifts(rng, 12)
        for share in (np.arange(6), np.arange(6, 12)):
            ours = share_views(images, rows[share], views[share], shifts.take(share), normalise)
            assert ours.is_contiguous(memory_format=torch.channels_last)
            assert torch.equal(ours, whole[share])
        plain = share_views(images, rows, views, None, None)  # no augmentation, views already normalised
        assert torch.equal(plain, images[rows, views].to(plain.dtype))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("layout", [torch.channels_last, torch.contiguous_format])
def test_the_fast_average_pool_is_torchs_to_the_bit_forward_and_backward(
        dtype: torch.dtype, layout: torch.memory_format) -> None:
    """1x1 (the identity), 2x2 of maps with even sides (the gradient upsampled) and anything else (torch's own)."""
    from snare_features.producers.pooling import FastAvgPool2d

    generator = torch.Generator().manual_seed(1)
    for kernel, size in ((1, 12), (2, 12), (2, 7), (3, 12)):
        x = torch.randn(4, 6, size, size, generator=generator).to(dtype).contiguous(memory_format=layout)
        results = []
        for pool in (torch.nn.AvgPool2d(kernel), FastAvgPool2d(kernel)):
            leaf = x.clone().requires_grad_()
            out = pool(leaf)
            out.backward(torch.randn(out.shape, generator=torch.Generator().manual_seed(2)).to(dtype))
            results.append((out.detach(), leaf.grad))
        (theirs, their_grad), (ours, our_grad) = results
        assert torch.equal(ours, theirs) and torch.equal(our_grad, their_grad), (kernel, size)


def test_the_warm_up_gives_the_resnet_the_fast_pools_and_the_same_encoder_as_torchs(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """All eight of the demo ResNet's pools are swapped, its state_dict stays open_clip's, and a warm-up with torch's
    own pools trains the same weights to the bit."""
    from conftest import unrendered_benchmark
    from test_probe import short_warmup

    from snare_features.encoders import EncoderSpec, load_encoder
    from snare_features.producers import warmup
    from snare_features.producers.pooling import FastAvgPool2d, fast_average_pools

    model = load_encoder(EncoderSpec(model=str(DEMO_CONFIG), pretrained="none")).model
    keys = list(model.state_dict())
    assert fast_average_pools(model) == 8 and list(model.state_dict()) == keys
    assert not any(type(m) is torch.nn.AvgPool2d for m in model.modules())
    assert sum(isinstance(m, FastAvgPool2d) for m in model.modules()) == 8
    bench = unrendered_benchmark(tmp_path / "bench")
    fast = short_warmup(bench, tmp_path / "fast.pt", steps=2, precision="bf16")
    monkeypatch.setattr(warmup, "fast_average_pools", lambda model: 0)
    plain = short_warmup(bench, tmp_path / "plain.pt", steps=2, precision="bf16")
    assert [n for n in plain if not torch.equal(plain[n], fast[n])] == []


def test_the_text_tower_over_the_longest_description_is_open_clips_and_knows_where_it_applies() -> None:
    """Embeddings and gradients as open_clip's over the whole context, up to rounding; a description that fills the
    context is computed whole; a tower without the causal mask, or pooling elsewhere, runs open_clip's forward."""
    from snare_features.encoders import EncoderSpec, load_encoder
    from snare_features.producers import text_context

    encoder = load_encoder(EncoderSpec(model=str(DEMO_CONFIG), pretrained="none"))
    model = encoder.model.train()
    texts = ["a red mug with a handle", "the taller of the two lamps", "three legs", " ".join(["chair"] * 40)]
    for chosen in (texts[:3], texts):
        tokens = encoder.tokenizer(chosen)
        results = []
        for encode in (lambda t: model.encode_text(t, normalize=True), lambda t: text_context.encode_texts(model, t)):
            model.zero_grad()
            out = encode(tokens)
            (out * torch.linspace(-1, 1, out.numel()).view_as(out)).sum().backward()
            results.append((out.detach(), {n: p.grad.clone() for n, p in model.named_parameters()
                                          if p.grad is not None}))
        (theirs, their_grads), (ours, our_grads) = results
        torch.testing.assert_close(ours, theirs, rtol=1e-5, atol=1e-6)
        for name, grad in their_grads.items():
            ours_or_zero = our_grads.get(name, torch.zeros_like(grad))  # positions past the longest: no gradient
            scale = float(grad.abs().max())  # rounding differences scale with the gradient's size
            torch.testing.assert_close(ours_or_zero, grad, rtol=1e-4, atol=1e-5 * scale, msg=name)
    assert text_context.applies(model)
    model.text_pool_type = "eos"
    assert not text_context.applies(model)
    model.text_pool_type = "argmax"
    model.attn_mask = torch.zeros_like(model.attn_mask)  # every token sees every other: no cut is exact
    assert not text_context.applies(model)


def test_a_ten_step_warm_up_runs(tmp_path: Path) -> None:
    """torch's one-cycle schedule divided by zero at exactly 10 steps (its rise, 10 % of the steps, less one);
    ``snare-feat demo --warmup-steps 10`` stopped with a traceback there."""
    from conftest import unrendered_benchmark
    from test_probe import short_warmup

    weights = short_warmup(unrendered_benchmark(tmp_path / "bench"), tmp_path / "w.pt", steps=10)
    assert "visual.conv1.weight" in weights
    from snare_features.producers.warmup import one_cycle
    for steps in (10, 11, 4000):  # up to about the peak, then down to almost nothing
        optimizer = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
        schedule = one_cycle(optimizer, 1.0, steps)
        rates = []
        for _ in range(steps):
            rates.append(optimizer.param_groups[0]["lr"])
            optimizer.step()
            schedule.step()
        assert np.isfinite(rates).all() and max(rates) == pytest.approx(1.0, rel=0.05) and rates[-1] < 0.01
        assert int(np.argmax(rates)) == round(0.1 * steps - 1) or steps < 20  # the rise: 10 % of the steps


def test_the_token_tables_decay_runs_on_one_thread_and_gives_the_threads_back(monkeypatch: pytest.MonkeyPatch) -> None:
    """``CompactVocabulary.restore`` replays AdamW's decay of the unused rows, 4,000 x 73 small products for the
    demo: on two threads under OpenMP's passive wait that took 22.3 s, on one 2.2 (2026-12-25). The same values."""
    from snare_features.encoders import EncoderSpec, load_encoder
    from snare_features.producers.vocabulary import CompactVocabulary

    encoder = load_encoder(EncoderSpec(model=str(DEMO_CONFIG), pretrained="none"))
    tokens = encoder.tokenizer(["a red mug", "three legs"])
    before = encoder.model.token_embedding.weight.detach().clone()
    vocabulary = CompactVocabulary(encoder.model, tokens)
    seen: list[int] = []
    real_mul = torch.Tensor.mul_
    def counted_mul(self: torch.Tensor, factor: float) -> torch.Tensor:
        seen.append(torch.get_num_threads())
        return real_mul(self, factor)

    monkeypatch.setattr(torch.Tensor, "mul_", counted_mul)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        vocabulary.restore([1e-3, 2e-3], weight_decay=0.1)
        assert torch.get_num_threads() == 2 and seen and set(seen) == {1}
    finally:
        torch.set_num_threads(threads)
    unused = ~torch.isin(torch.arange(before.shape[0]), torch.unique(tokens))
    expected = before[unused].mul(1 - 1e-4).mul(1 - 2e-4)
    assert torch.equal(encoder.model.token_embedding.weight.detach()[unused], expected)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_the_stem_norms_on_nchw_copies_are_torchs_batchnorm_up_to_rounding(dtype: torch.dtype) -> None:
    """Output, gradients and running statistics as ``nn.BatchNorm2d``'s on a channels-last map (under bf16
    autocast, as the warm-up runs it, for bf16), the output and the input's gradient channels-last as torch's are;
    an NCHW map goes to torch's own BatchNorm, so it is the same to the bit."""
    from snare_features.producers.stem_norms import NchwBatchNorm2d

    generator = torch.Generator().manual_seed(3)
    theirs, ours = torch.nn.BatchNorm2d(6), NchwBatchNorm2d(6)
    with torch.no_grad():
        theirs.weight.uniform_(0.5, 1.5, generator=generator)
        theirs.bias.uniform_(-1, 1, generator=generator)
    start = {name: tensor.clone() for name, tensor in theirs.state_dict().items()}
    x = (3 * torch.randn(8, 6, 20, 20, generator=generator) + 1).to(dtype)
    grad = torch.randn(x.shape, generator=generator).to(dtype)
    tolerance = {"rtol": 1e-4, "atol": 1e-4} if dtype == torch.float32 else {"rtol": 2e-2, "atol": 5e-2}
    for layout in (torch.channels_last, torch.contiguous_format):
        results = []
        for norm in (theirs, ours):
            norm.load_state_dict(start)  # the same running statistics before each layout's step
            norm.zero_grad()
            leaf = x.contiguous(memory_format=layout).requires_grad_()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype == torch.bfloat16):
                out = norm(leaf)
            out.backward(grad.contiguous(memory_format=layout))
            assert out.is_contiguous(memory_format=layout) and leaf.grad.is_contiguous(memory_format=layout)
            results.append([out.detach(), leaf.grad, norm.weight.grad, norm.bias.grad, norm.running_mean.clone(),
                            norm.running_var.clone()])
        for name, their, our in zip(("output", "input grad", "weight grad", "bias grad", "mean", "var"), *results,
                                    strict=True):
            if layout == torch.contiguous_format:
                assert torch.equal(our, their), name
            else:
                scale = float(their.abs().max()) if name.endswith("grad") else 1.0  # sums of 3,200 products
                torch.testing.assert_close(our.float(), their.float(), rtol=tolerance["rtol"],
                                           atol=tolerance["atol"] * scale, msg=name)


def test_only_a_bf16_warm_up_puts_the_resnets_stem_norms_on_nchw_copies(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The demo ResNet's three stem BatchNorms are swapped, nothing else and no other tower, its state_dict unchanged;
    a bf16 warm-up swaps them, an fp32 one (stand-in v10 as validated, ``make study``) does not."""
    from conftest import tiny_spec, unrendered_benchmark
    from test_probe import short_warmup

    from snare_features.encoders import EncoderSpec, load_encoder
    from snare_features.producers import warmup
    from snare_features.producers.stem_norms import NchwBatchNorm2d, stem_norms_on_nchw

    model = load_encoder(EncoderSpec(model=str(DEMO_CONFIG), pretrained="none")).model
    before = {name: tensor.clone() for name, tensor in model.state_dict().items()}
    assert stem_norms_on_nchw(model) == 3
    assert [name for name, m in model.named_modules() if isinstance(m, NchwBatchNorm2d)] == \
        ["visual.bn1", "visual.bn2", "visual.bn3"]
    after = model.state_dict()
    assert list(after) == list(before) and all(torch.equal(after[n], before[n]) for n in before)
    assert stem_norms_on_nchw(load_encoder(tiny_spec()).model) == 0  # a ViT

    swapped: list[int] = []
    monkeypatch.setattr(warmup, "stem_norms_on_nchw", lambda model: swapped.append(stem_norms_on_nchw(model)))
    bench = unrendered_benchmark(tmp_path / "bench")
    short_warmup(bench, tmp_path / "fp32.pt", steps=2, precision="fp32")
    assert swapped == []
    short_warmup(bench, tmp_path / "bf16.pt", steps=2, precision="bf16")
    assert swapped == [3]
