"""Encoders: identity keys, token features equal to the full forward, real ViT-B-32 architecture, and the work
per annotation text bounded (a 10 MB text encodes in seconds) without changing the tokens of texts that fit."""

import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import torch
from conftest import ROOT, SNARE, TINY_CONFIG, make_screenshots, snare_entries, tiny_spec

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


# -- the work per text is bounded (text_cap); texts that fit tokenise as before ---------------------------
LONG_WORDS = ("the chair with the taller back and four thin legs, which is wooden; a mug whose handle is "
              "thinner than the other's and a lamp of brass (with a pleated shade) standing on a round base "
              "next to the sofa that has three cushions and curved arms").split()


def uncapped(encoder, texts):
    """What tokenize gave before the cap: the tokenizer on full texts, truncation by a full encode."""
    return encoder.tokenizer(texts), sum(len(encoder.tokenizer.encode(t)) + 2 > encoder.context_length
                                         for t in texts)


def test_text_cap_keeps_the_tokens_of_real_annotations_and_long_texts(tiny):
    from snare_features.text_cap import cap_text

    annotations = [e["annotation"] for name in ("val.json", "test.json") for e in snare_entries(name)]
    sixty = ", ".join(LONG_WORDS[i % len(LONG_WORDS)] for i in range(60))  # 60 words, ~115 tokens
    essay = " ".join(LONG_WORDS[(i * 7) % len(LONG_WORDS)] for i in range(3000))  # ~17 k characters: cut
    spaced = "a mug " + " " * 100_000 + "\n" * 50_000 + " with the thinner handle"  # fits: runs shortened
    assert len(tiny.tokenizer.encode(sixty)) + 2 > tiny.context_length
    assert cap_text(essay, tiny.text_char_cap)[1] and not cap_text(spaced, tiny.text_char_cap)[1]
    assert all(cap_text(a, tiny.text_char_cap) == (a, False) for a in annotations)
    for texts in (annotations, [sixty, essay, spaced, "a mug"]):
        ids, truncated = tiny.tokenize(texts)
        want_ids, want_truncated = uncapped(tiny, texts)
        assert torch.equal(ids, want_ids)
        assert truncated == want_truncated
    assert SNARE.is_dir() and len(annotations) > 2000


def test_text_cap_is_the_documented_bound(tiny):
    """77 tokens of at most 24 characters (SimpleTokenizer's longest entries), 3 times over."""
    from snare_features.text_cap import cap_text

    assert tiny.text_char_cap == 77 * 24 * 3
    text, cut = cap_text("ab " * 10_000, 100)
    assert cut and text.replace(" ", "") == "ab" * 50


CHILD_10MB = """
import random, sys, time
import torch
import snare_features.encoders as encoders
torch.set_num_threads(1)
enc = encoders.load_encoder(encoders.EncoderSpec(model=sys.argv[1], pretrained="none", device="cpu"))
enc.encode_texts(["warm up"])
rng = random.Random(0)
words = "the chair with a taller back and four thin legs mug lamp shade".split()
mixed = " ".join(rng.choice(words) + "".join(rng.choices("abcdefghij", k=rng.randint(0, 6)))
                 for _ in range(1_600_000))[:10_000_000]
giant = "".join(rng.choices("abcdefghijklmnopqrstuvwxyz", k=10_000_000))  # one word: BPE is quadratic in it
assert len(mixed) == len(giant) == 10_000_000

def kib(field):
    return next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith(field))

reference = enc.tokenizer([mixed[:200_000]])  # a prefix short enough to tokenise in full
tokenizer, handed = enc.tokenizer, []  # the characters each text hands the tokenizer: the work, whatever the load
enc.tokenizer = lambda texts, *args, **kwargs: (handed.extend(map(len, texts)), tokenizer(texts, *args, **kwargs))[1]
for name, text in (("mixed", mixed), ("giant", giant)):
    handed.clear()
    open("/proc/self/clear_refs", "w").write("5")  # restart the peak-RSS count here
    before = kib("VmRSS:")
    start = time.perf_counter()
    feats = enc.encode_texts([text])
    seconds = time.perf_counter() - start
    grown_mb = (kib("VmHWM:") - before) / 1024
    n = int(feats.lengths[0])
    cap = getattr(encoders, "cap_text", None)  # the tokens of the documented prefix
    same = cap is not None and feats.token_ids[0, :n].tolist() == enc.tokenizer([
        cap(text, enc.text_char_cap)[0]])[0, :n].tolist()
    if name == "mixed":
        same = same and feats.token_ids[0, :n].tolist() == reference[0, :n].tolist()
    print(name, round(seconds, 2), round(grown_mb, 1), feats.n_truncated, n, same, max(handed) // enc.text_char_cap,
          flush=True)
"""


def test_10mb_texts_encode_in_seconds_with_little_memory():
    """A 10 MB annotation took 15 s (a 10 MB word: hours, 40 k characters of it already 20 s); now the
    work stops after text_char_cap characters. Measured in a child process: what reaches the tokenizer (at most
    twice the cap with its whitespace, not 10 MB) and peak RSS via VmHWM; the seconds are printed, not asserted
    (they follow the machine's load: 5.7 s for 2 s of work with 4 runnable processes on 2 cores)."""
    proc = subprocess.Popen([sys.executable, "-c", CHILD_10MB, str(TINY_CONFIG)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        out, err = proc.communicate(timeout=90)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"10 MB texts not encoded in 90 s; got so far: {out!r}")
    assert proc.returncode == 0, err[-3000:]
    results = {line.split()[0]: line.split()[1:] for line in out.splitlines()}
    assert set(results) == {"mixed", "giant"}, out
    for name, (seconds, grown_mb, truncated, length, same, handed_caps) in results.items():
        assert int(handed_caps) < 2, (name, seconds, handed_caps)  # characters tokenised, in units of the cap
        assert float(grown_mb) < 100, (name, grown_mb)
        assert (truncated, length, same) == ("1", "77", "True"), name
