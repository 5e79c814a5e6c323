"""Encoders: identity keys, token features equal to the full forward, real ViT-B-32 architecture."""

import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import torch
from conftest import ROOT, TINY_CONFIG, make_screenshots, tiny_spec

from snare_features.encoders import EncoderSpec, load_encoder
from snare_features.errors import BadInputError


@pytest.fixture(scope="module")
def tiny():
    return load_encoder(tiny_spec())


def full_context_tokens(encoder, ids):
    """Reference: the text transformer over the whole 77-token context, as encode_text runs it."""
    m = encoder.model
    x = m.token_embedding(ids) + m.positional_embedding
    return m.ln_final(m.transformer(x, attn_mask=m.attn_mask))


def test_random_init_is_reproducible_and_keys_separate_definitions(tiny):
    again = load_encoder(tiny_spec())
    views = tuple(range(6, 14))
    assert tiny.key(views, "float16") == again.key(views, "float16")
    assert tiny.key(views, "float16") != tiny.key(views, "float32")
    assert tiny.key(views, "float16") != tiny.key((6, 7), "float16")
    assert load_encoder(tiny_spec("bf16")).key(views, "float16") != tiny.key(views, "float16")


def test_random_init_loaded_in_threads_at_once_gives_one_identity(tiny):
    """A dask driver loads its encoder in one thread while another thread loads too: torch's one global generator
    must not interleave their init draws (unlocked, 4 threads gave 8 keys for 8 loads)."""
    views = tuple(range(6, 14))
    with ThreadPoolExecutor(4) as pool:
        keys = set(pool.map(lambda _: load_encoder(tiny_spec()).key(views, "float16"), range(8)))
    assert keys == {tiny.key(views, "float16")}


def test_text_features_match_full_forward_and_encode_text(tiny):
    texts = ["a mug", "the chair with the taller back and four thin legs", "word " * 90]
    feats = tiny.encode_texts(texts)
    ids = tiny.tokenizer(texts)
    with torch.inference_mode():
        pooled = tiny.model.encode_text(ids).numpy()
        full = full_context_tokens(tiny, ids).numpy()
    assert feats.n_truncated == 1
    assert list(feats.lengths) == [4, 12, 77]
    np.testing.assert_allclose(feats.pooled, pooled, atol=1e-5)
    for i, n in enumerate(feats.lengths):
        np.testing.assert_allclose(feats.tokens[i, :n], full[i, :n], atol=1e-5)
        assert not feats.tokens[i, n:].any()
        assert feats.token_ids[i, 0] == ids[i, 0] and feats.token_ids[i, n - 1] == ids[i].max()


def test_checkpoint_path_gives_same_key_as_the_weights_it_holds(tmp_path, tiny):
    ckpt = tmp_path / "tiny.pt"
    torch.save(tiny.model.state_dict(), ckpt)
    loaded = load_encoder(EncoderSpec(model=str(TINY_CONFIG), pretrained=str(ckpt), device="cpu"))
    assert loaded.weights_hash == tiny.weights_hash


def test_bad_model_and_weights_are_clear_errors(tmp_path):
    with pytest.raises(BadInputError, match="unknown open_clip model"):
        load_encoder(EncoderSpec(model="ViT-Nope", pretrained="none"))
    with pytest.raises(BadInputError, match="checkpoint file for --pretrained not found"):
        load_encoder(EncoderSpec(model=str(TINY_CONFIG), pretrained=str(tmp_path / "none.pt")))
    with pytest.raises(BadInputError, match="not an open_clip tag"):
        load_encoder(EncoderSpec(model="ViT-B-32", pretrained="made-up-tag"))
    (tmp_path / "cfg.json").write_text('{"embed_dim": 8}')
    with pytest.raises(BadInputError, match="cfg.json: an open_clip model config needs"):
        load_encoder(EncoderSpec(model=str(tmp_path / "cfg.json"), pretrained="none"))


def test_offline_pretrained_tag_says_how_to_get_weights(tmp_path):
    """Through the CLI, with an empty weights cache and no network: one clear line, exit 1."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_HOME": str(tmp_path / "hf")}
    shots = make_screenshots(tmp_path / "shots", ["a" * 32], size=8)
    run = subprocess.run([sys.executable, "-m", "cli", "extract", "--screenshots", str(shots), "--pretrained",
                          "openai", "--store", str(tmp_path / "s.zarr")], capture_output=True, text=True, env=env,
                         cwd=ROOT)
    assert run.returncode == 1
    assert "error: could not get weights ViT-B-32/openai" in run.stderr
    assert "--pretrained /path/to/checkpoint.pt" in run.stderr and "Traceback" not in run.stderr
    assert not (tmp_path / "s.zarr").exists()


def test_real_vit_b_32_architecture():
    """The architecture SNARE and MAGiC use (random init): 512-d images, 512-wide tokens."""
    enc = load_encoder(EncoderSpec(model="ViT-B-32", pretrained="none", device="cpu"))
    assert (enc.image_dim, enc.text_width, enc.context_length) == (512, 512, 77)
    images = torch.stack([enc.preprocess(__import__("PIL.Image").Image.new("RGB", (96, 80), c))
                          for c in ("red", "blue")])
    assert images.shape == (2, 3, 224, 224)
    out = enc.encode_images(images)
    with torch.inference_mode():
        np.testing.assert_allclose(out, enc.model.encode_image(images).numpy(), atol=1e-4)
    feats = enc.encode_texts(["the mug with the thinner handle"])
    with torch.inference_mode():
        np.testing.assert_allclose(feats.pooled, enc.model.encode_text(enc.tokenizer([
            "the mug with the thinner handle"])).numpy(), atol=1e-4)
    assert feats.tokens.shape == (1, feats.lengths[0], 512)
