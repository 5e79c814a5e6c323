"""Decoding: the preprocess split into uint8 decoding + on-device normalisation gives the float path's values;
spawned persistent workers give the thread's tensors, errors in order; anything not recognised falls back; the
pixel limit travels with the source, and a view the preprocess would resize past it is refused from its header."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import open_clip
import pytest
import torch
from conftest import GREY, RGB, RGBA, TINY_CONFIG, make_screenshots, tiny_spec, write_flat_png
from PIL import Image
from torchvision import transforms as T

import snare_features.sources as sources
from snare_features import decode
from snare_features.decode import (
    Decoder,
    ObjectViews,
    Uint8Preprocess,
    decode_object,
    decode_objects,
    iter_decoded,
    split_preprocess,
)
from snare_features.encoders import EncoderSpec, load_encoder
from snare_features.errors import BadInputError
from snare_features.extract import ExtractConfig, run_extract
from snare_features.sources import ViewSource, load_rgb
from snare_features.store import FeatureStore

IDS = [f"{i:02d}" + "cd" * 15 for i in range(5)]


@pytest.fixture(scope="module")
def tiny():
    return load_encoder(tiny_spec())


@pytest.fixture(scope="module")
def images(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Real files of every kind load_rgb meets: RGBA screenshots (smaller and larger than the model's input,
    non-square), an RGB JPEG, a greyscale PNG and a 16-bit greyscale PNG."""
    root = tmp_path_factory.mktemp("images")
    make_screenshots(root / "small", ["a" * 32], size=32, views=[6, 7])
    make_screenshots(root / "large", ["b" * 32], size=300, views=[8])
    rng = np.random.default_rng(1)
    wide = Image.fromarray(rng.integers(0, 256, (181, 333, 4), dtype=np.uint8))
    wide.save(root / "wide.png")
    photo = np.clip(np.add.outer(np.arange(230), np.arange(410))[..., None] * [0.3, 0.5, 0.7], 0, 255)
    Image.fromarray(photo.astype(np.uint8)).save(root / "photo.jpg", quality=85)
    Image.fromarray(rng.integers(0, 256, (97, 150), dtype=np.uint8)).save(root / "grey.png")
    Image.fromarray(rng.integers(0, 65536, (70, 90), dtype=np.uint16)).save(root / "grey16.png")
    paths = sorted(root.rglob("*.png")) + [root / "photo.jpg"]
    modes = {Image.open(p).mode for p in paths}
    assert {"RGBA", "RGB", "L"} <= modes and any(m.startswith("I") for m in modes), modes
    assert {load_rgb(p).size for p in paths} >= {(32, 32), (300, 300), (333, 181), (410, 230), (150, 97)}
    return paths


def assert_uint8_path_equals_preprocess(preprocess, paths: list[Path]) -> Uint8Preprocess:
    split = split_preprocess(preprocess)
    assert isinstance(split, Uint8Preprocess), "the open_clip preprocess must split"
    for path in paths:
        img = load_rgb(path)
        u8 = split(img)
        assert u8.dtype == torch.uint8 and u8.shape[0] == 3
        want, got = preprocess(img), split.normalise(u8[None])[0]
        assert got.dtype == torch.float32 and got.shape == want.shape
        torch.testing.assert_close(got, want, rtol=0, atol=1e-6, msg=str(path))
    return split


def test_tiny_uint8_then_device_normalise_equals_preprocess(tiny, images):
    split = assert_uint8_path_equals_preprocess(tiny.preprocess, images)
    assert tiny.decode_transform is not tiny.preprocess and isinstance(tiny.decode_transform, Uint8Preprocess)
    assert split(load_rgb(images[0])).shape == (3, 64, 64)
    # and through the encoder: a batch of uint8 views encodes as the preprocessed float batch does
    u8 = torch.stack([split(load_rgb(p)) for p in images])
    floats = torch.stack([tiny.preprocess(load_rgb(p)) for p in images])
    np.testing.assert_allclose(tiny.encode_images(u8), tiny.encode_images(floats), rtol=0, atol=1e-6)


@pytest.fixture(scope="module")
def vit_b_32():
    return load_encoder(EncoderSpec("ViT-B-32", "none", device="cpu"))


def test_vit_b_32_preprocess_224_bicubic_splits_exactly(vit_b_32, images, one_torch_thread):
    resize = next(t for t in vit_b_32.preprocess.transforms if type(t) is T.Resize)
    assert (resize.size, resize.interpolation) == (224, T.InterpolationMode.BICUBIC)
    split = assert_uint8_path_equals_preprocess(vit_b_32.preprocess, images)
    assert isinstance(vit_b_32.decode_transform, Uint8Preprocess)
    assert split(load_rgb(images[-1])).shape == (3, 224, 224)
    u8 = torch.stack([split(load_rgb(p)) for p in images[:2]])
    floats = torch.stack([vit_b_32.preprocess(load_rgb(p)) for p in images[:2]])
    np.testing.assert_allclose(vit_b_32.encode_images(u8), vit_b_32.encode_images(floats), rtol=0, atol=1e-5)


@pytest.mark.parametrize("resize_mode", ["longest", "squash"])
def test_other_open_clip_resize_modes_split_exactly(resize_mode, images):
    """ResizeKeepRatio + CenterCropOrPad (longest) and a plain (h, w) Resize (squash), non-square input."""
    preprocess = open_clip.image_transform((48, 40), is_train=False, resize_mode=resize_mode)
    assert_uint8_path_equals_preprocess(preprocess, images)


def test_centre_crop_larger_than_the_resized_image_pads_as_torchvision(images):
    normalize = T.Normalize((0.5, 0.4, 0.3), (0.2, 0.25, 0.3))
    preprocess = T.Compose([T.Resize(24, interpolation=T.InterpolationMode.BILINEAR), T.CenterCrop((33, 41)),
                            T.ToTensor(), normalize])
    split = assert_uint8_path_equals_preprocess(preprocess, images)
    assert split(load_rgb(images[0])).shape == (3, 33, 41)


class Posterize:
    def __call__(self, img: Image.Image) -> Image.Image:
        return img.point(lambda v: v // 32 * 32)


@pytest.mark.parametrize("preprocess", [
    T.Compose([Posterize(), T.Resize(64), T.CenterCrop(64), T.ToTensor(), T.Normalize((0.5,) * 3, (0.5,) * 3)]),
    T.Compose([T.Resize(64), T.CenterCrop(64), T.ToTensor()]),  # no Normalize
    T.Compose([T.Resize(64, max_size=80), T.CenterCrop(64), T.ToTensor(), T.Normalize((0.5,) * 3, (0.5,) * 3)]),
    T.Compose([T.Resize(64), T.ToTensor(), T.Normalize((0.5,) * 3, (0.5,) * 3), T.Lambda(lambda x: x * 2)]),
    T.Compose([T.Resize(64), T.CenterCrop(64), T.Grayscale(3), T.ToTensor(), T.Normalize((0.5,) * 3, (0.5,) * 3)]),
    lambda img: T.functional.to_tensor(img),
], ids=["unknown-step", "no-normalize", "max-size", "after-normalize", "grayscale", "not-a-compose"])
def test_unrecognised_preprocess_falls_back_to_the_float_path(preprocess):
    assert split_preprocess(preprocess) is None
    encoder = load_encoder(tiny_spec())
    encoder.preprocess = preprocess
    assert encoder.decode_transform is preprocess  # decoders apply it whole, in float32
    with pytest.raises(TypeError, match="does not split"):
        encoder.encode_images(torch.zeros((1, 3, 64, 64), dtype=torch.uint8))


def test_a_split_that_does_not_reproduce_the_preprocess_is_not_used(tiny, monkeypatch):
    """The probe images catch a CPU step that differs from torchvision's (here: a resize that also mirrors)."""
    resize = decode._Resize.__call__
    monkeypatch.setattr(decode._Resize, "__call__",
                        lambda self, img: resize(self, img).transpose(Image.Transpose.FLIP_LEFT_RIGHT))
    assert split_preprocess(tiny.preprocess) is None


@pytest.fixture(scope="module")
def shots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = make_screenshots(tmp_path_factory.mktemp("decode") / "shots", IDS, size=40)
    (root / IDS[2] / f"{IDS[2]}-9.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")  # a bad view
    return root


@pytest.mark.timeout(180)
def test_spawned_worker_gives_the_thread_tensors_and_errors_in_order(tiny, shots):
    """workers=1 is a real spawned process, kept for every call: uint8 views equal to the thread's, the bad
    object as its error message at its position, and the same worker serving a second, different call."""
    source = ViewSource(shots)
    ids = IDS + IDS[:2]
    thread = list(iter_decoded(source, ids, tiny.decode_transform, 0))
    with Decoder(source, tiny.decode_transform, workers=1) as decoder:
        pool = list(decoder(ids))
        workers = [w.pid for w in decoder._loader._iterator._workers]
        again = list(decoder(IDS[3:0:-1]))
        assert [w.pid for w in decoder._loader._iterator._workers] == workers and os.getpid() not in workers
    assert [p for p, _, _ in pool] == [p for p, _, _ in thread] == list(range(len(ids)))
    for (_, want, want_err), (_, got, got_err) in zip(thread, pool, strict=True):
        assert got_err == want_err
        if want is None:
            assert got is None
        else:
            assert got.dtype == torch.uint8 and torch.equal(got, want)
    assert thread[2][1] is None and f"{IDS[2]}-9.png: not a readable image" in thread[2][2]
    assert [e is None for _, _, e in thread] == [True, True, False, True, True, True, True]
    assert [p for p, _, _ in again] == [0, 1, 2] and again[1][1] is None and IDS[2] in again[1][2]
    torch.testing.assert_close(again[0][1], decode_object(source, IDS[3], tiny.decode_transform), rtol=0, atol=0)


def test_thread_and_float_fallback_still_decode(tiny, shots):
    """The float path (a preprocess that does not split) through the thread, as before."""
    source = ViewSource(shots)
    decoded = list(iter_decoded(source, IDS[:2], tiny.preprocess, 0))
    assert [p for p, _, _ in decoded] == [0, 1]
    assert decoded[0][1].dtype == torch.float32 and decoded[0][1].shape == (8, 3, 64, 64)
    torch.testing.assert_close(tiny.decode_transform.normalise(decode_object(source, IDS[0], tiny.decode_transform)),
                               decoded[0][1], rtol=0, atol=1e-6)


def test_decoding_every_object_at_once_fills_one_tensor_as_each_decodes_alone(tiny, shots):
    """decode_objects (the warm-up keeps every view in memory) gives each object's views as decode_object does,
    in order, uint8 or float32 alike, from several threads; a bad view is its BadInputError."""
    source = ViewSource(shots)
    good = [i for i in IDS if i != IDS[2]]
    for transform in (tiny.decode_transform, tiny.preprocess):
        views = decode_objects([(source, i) for i in good], transform, threads=3)
        want = torch.stack([decode_object(source, i, transform) for i in good])
        assert views.dtype == want.dtype and torch.equal(views, want)
    with pytest.raises(BadInputError, match=f"{IDS[2]}-9.png"):
        decode_objects([(source, i) for i in IDS], tiny.decode_transform, threads=2)


@pytest.mark.timeout(180)
def test_store_through_uint8_workers_equals_the_float_path_bit_for_bit(tmp_path, shots):
    """run_extract with a spawned worker and uint8 views writes exactly the rows the float32 path writes."""
    float_encoder = load_encoder(tiny_spec())
    float_encoder.__dict__["decode_transform"] = float_encoder.preprocess  # as before: decode to float32
    stores = {}
    for name, encoder, workers in (("float", float_encoder, 0), ("uint8", load_encoder(tiny_spec()), 1)):
        cfg = ExtractConfig(source=ViewSource(shots), encoder=tiny_spec(), store=str(tmp_path / f"{name}.zarr"),
                            workers=workers, skip_bad=True, progress=False, dtype="float32", batch_size=16)
        summary = run_extract(cfg, encoder)
        assert summary.images == 4 * 8
        stores[name] = FeatureStore(cfg.store).group(summary.encoder_key)
    good = [i for i in IDS if i != IDS[2]]
    assert stores["float"].bad() == stores["uint8"].bad() and list(stores["uint8"].bad()) == [IDS[2]]
    np.testing.assert_array_equal(stores["uint8"].read_images(good), stores["float"].read_images(good))


# -- the pixel limit travels with the source; a preprocess's output size is checked from the header ----------
def test_view_source_carries_the_limit_to_decoding(tmp_path):
    """decode_object uses the source's limit; ObjectViews turns the refusal into the message --skip-bad logs."""
    folder = tmp_path / "obj"
    folder.mkdir()
    write_flat_png(folder / "obj-6.png", 100, 100, RGBA, 8, bytes([9, 9, 9, 255]))
    write_flat_png(folder / "obj-7.png", 300, 300, RGBA, 8, bytes([9, 9, 9, 255]))
    assert ViewSource(tmp_path).max_pixels == sources.DEFAULT_MAX_PIXELS

    def preprocess(img: Image.Image) -> torch.Tensor:
        return torch.from_numpy(np.array(img.resize((8, 8))))

    roomy = ViewSource(tmp_path, views=(6, 7), max_pixels=90_000)
    assert tuple(decode_object(roomy, "obj", preprocess).shape) == (2, 8, 8, 3)
    tight = pickle.loads(pickle.dumps(ViewSource(tmp_path, views=(6, 7), max_pixels=80_000)))  # as dask ships it
    assert tight.max_pixels == 80_000
    with pytest.raises(BadInputError, match=r"obj-7\.png: image is 300x300"):
        decode_object(tight, "obj", preprocess)
    position, views, error = ObjectViews(tight, ["obj"], preprocess)[0]
    assert (position, views) == (0, None) and "obj-7.png" in error and "--max-pixels" in error
    for bad in (0, -5, True, 1.5, "100"):
        with pytest.raises(BadInputError, match="--max-pixels"):
            ViewSource(tmp_path, max_pixels=bad)


LONG_PROBE = (
    "import json, resource, sys\n"
    "resource.setrlimit(resource.RLIMIT_AS, (8 << 30, 8 << 30))  # a regression is a MemoryError here, not a swap\n"
    "from pathlib import Path\n"
    "from snare_features.decode import iter_decoded\n"
    "from snare_features.encoders import EncoderSpec, load_encoder\n"
    "from snare_features.sources import ViewSource\n"
    "encoder = load_encoder(EncoderSpec(model=sys.argv[2], pretrained='none', device='cpu'))\n"
    "source = ViewSource(Path(sys.argv[1]), views=(6, 7))\n"
    "out = {}\n"
    "for workers in (0, 1):\n"
    "    got = iter_decoded(source, ['good', 'long'], encoder.decode_transform, workers)\n"
    "    out[workers] = [[i, None if v is None else list(v.shape), e] for i, v, e in got]\n"
    "print(json.dumps(out))\n"
)


def test_view_that_the_preprocess_would_resize_past_the_limit_is_a_bad_view_in_thread_and_workers(tmp_path):
    """A 1,000,000 x 1 PNG of a few KB passes the input limit (1 MP), but resizing it to the tiny encoder's short
    edge (64) makes 64,000,000 x 64 (12 GB): refused from the header, as the error --skip-bad skips, by the
    decoding thread and by a spawned decoding worker alike."""
    for name in ("good", "long"):
        (tmp_path / name).mkdir()
        write_flat_png(tmp_path / name / f"{name}-6.png", 40, 30, RGB, 8, bytes([1, 2, 3]))
    write_flat_png(tmp_path / "good" / "good-7.png", 40, 30, RGB, 8, bytes([1, 2, 3]))
    long = write_flat_png(tmp_path / "long" / "long-7.png", 1_000_000, 1, RGB, 8, bytes([1, 2, 3]))
    assert long.stat().st_size < 20_000
    package_root = str(Path(sources.__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([package_root, os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", LONG_PROBE, str(tmp_path), str(TINY_CONFIG)], capture_output=True,
                          text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout.splitlines()[-1])
    for workers in ("0", "1"):
        (good, views, no_error), (bad, nothing, error) = result[workers]
        assert (good, views, no_error) == (0, [2, 3, 64, 64], None), workers
        assert (bad, nothing) == (1, None) and error.startswith(f"{long}: image is 1000000x1, ") and "\n" not in error
        assert "resizes to 64000000x64 = 4,096,000,000 pixels" in error and "--max-pixels" in error, error


def test_resized_size_is_checked_for_vit_b_32_and_whole_preprocesses_too(tmp_path):
    """ViT-B-32's preprocess (short edge 224), split or used whole: the same refusal, read from the header; a
    preprocess that fits the long edge (open_clip's resize_mode 'longest') makes nothing larger, so it passes."""
    import open_clip

    from snare_features.decode import preprocess_sizes, split_preprocess

    long = write_flat_png(tmp_path / "long.png", 1_000_000, 1, GREY, 8, b"\x07")
    vit = open_clip.image_transform(224, is_train=False)
    for preprocess in (vit, split_preprocess(vit)):
        sizes = preprocess_sizes(preprocess)
        assert sizes is not None and sizes(1_000_000, 1) == (224_000_000, 224) and sizes(300, 200) == (336, 224)
        with pytest.raises(BadInputError, match=r"long\.png: image is 1000000x1, which the encoder's preprocess "
                                                r"resizes to 224000000x224 = 50,176,000,000 pixels"):
            load_rgb(long, sources.DEFAULT_MAX_PIXELS, sizes)
    longest = open_clip.transform.image_transform_v2(open_clip.transform.PreprocessCfg(resize_mode="longest"),
                                                      is_train=False)
    assert load_rgb(long, sources.DEFAULT_MAX_PIXELS, preprocess_sizes(longest)).size == (1_000_000, 1)
    assert preprocess_sizes(lambda img: img) is None  # a preprocess whose sizes are unknown: input limit only
