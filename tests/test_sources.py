"""Sources: the real SNARE files load, bad input names the file and entry, images are normalised; image
decoding is hardened: oversized images (decompression bombs) are refused from the header before anything is
decoded, every bad image is a BadInputError naming the file (what --skip-bad skips), 16-bit images are scaled
to 8 bits instead of clipped, and only raster formats are read. All images are real files written into tmp_path."""

import json
import os
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from conftest import (
    CHANNELS,
    GREY,
    GREY_ALPHA,
    RGB,
    RGBA,
    SNARE,
    TINY_CONFIG,
    make_screenshots,
    one_line_error,
    snare_feat,
    write_flat_png,
    write_png,
)
from PIL import Image

import snare_features.sources as sources
from snare_features.errors import BadInputError
from snare_features.sources import (
    ViewSource,
    annotation_objects,
    annotation_texts,
    list_images,
    load_annotations,
    load_rgb,
    parse_views,
)


def test_the_suites_snare_files_are_the_published_ones_inside_the_repository():
    """A clone elsewhere has nothing beside it: the folds live in tests/data, byte for byte SNARE's."""
    import hashlib

    from conftest import ROOT

    assert SNARE.resolve().is_relative_to(ROOT)
    digests = {name: hashlib.sha256((SNARE / name).read_bytes()).hexdigest()[:16] for name in ("val.json", "test.json")}
    assert digests == {"val.json": "9cc21bdc9dcfb83e", "test.json": "5feda6f81682cd24"}


def test_real_snare_files_load_with_their_quirks():
    val = load_annotations(SNARE / "val.json")
    test = load_annotations(SNARE / "test.json")
    assert (len(val), len(test)) == (2310, 8751)
    assert len(annotation_objects(val)) == 371 and len(annotation_objects(test)) == 1357
    assert sum(a.visual for a in val) == 1164
    assert sum(len(a.objects) == 1 for a in val) == 6
    assert all(a.ans is None and a.visual is None for a in test)
    assert len(set(annotation_texts(val)) | set(annotation_texts(test))) == 9260
    assert any(not t.isascii() for t in annotation_texts(test))  # curly quotes survive


@pytest.mark.parametrize("entry, message", [
    ({"objects": ["a", "b"], "ans": 0}, "'annotation'"),
    ({"annotation": "x", "objects": "ab", "ans": 0}, "'objects'"),
    ({"annotation": "x", "objects": ["a", "b"], "ans": 2}, "'ans'"),
    ({"annotation": "x", "objects": ["a", "b"], "ans": 0, "visual": "yes"}, "'visual'"),
    ({"annotation": "x", "objects": ["a", "a"], "ans": 1}, "'objects' lists 'a' twice; an entry's objects must be "
                                                            "different objects"),
    ({"annotation": "x", "objects": ["a" * 256, "b"], "ans": 1}, "object id 'a{40}'... is 256 characters: one "
                                                                  "folder name holds at most 255"),
])
def test_malformed_entry_names_file_and_index(tmp_path, entry, message):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps([{"annotation": "ok", "objects": ["a", "b"], "ans": 1}, entry]))
    with pytest.raises(BadInputError, match=rf"bad.json: entry 1: {message}"):
        load_annotations(path)


@pytest.mark.parametrize("text, message", [
    ("the red mug\u0000", r"'the red mug\\x00' holds a NUL character \(U\+0000\).* \(at character 11\)"),
    ("a \u0000 in the middle", r"'a \\x00 in the middle' holds a NUL character .* \(at character 2\)"),
    ("the mug \ud83d", r"'the mug \\ud83d' holds U\+D83D, a lone surrogate .*not encodable as UTF-8"),
], ids=["trailing-nul", "inner-nul", "surrogate"])
def test_annotation_a_store_cannot_keep_as_it_is_is_refused_naming_file_and_entry(tmp_path, text, message):
    """A trailing NUL is dropped when stored (the text is never found again); a lone surrogate cannot be written
    at all. JSON escapes carry both; the load refuses them, one line naming the file, the entry and the character."""
    path = tmp_path / "bad.json"
    path.write_text(json.dumps([{"annotation": "ok", "objects": ["a", "b"], "ans": 1},
                                {"annotation": text, "objects": ["a", "b"], "ans": 0}]))
    with pytest.raises(BadInputError, match=rf"bad.json: entry 1: 'annotation' {message}") as refused:
        load_annotations(path)
    assert "\n" not in str(refused.value)
    str(refused.value).encode("utf-8")  # the message itself prints anywhere (the text is shown escaped)


def test_not_json_and_not_a_list(tmp_path):
    (tmp_path / "a.json").write_text("{not json")
    (tmp_path / "b.json").write_text('{"annotation": "x"}')
    with pytest.raises(BadInputError, match="a.json: not valid JSON"):
        load_annotations(tmp_path / "a.json")
    with pytest.raises(BadInputError, match="b.json: expected a JSON list"):
        load_annotations(tmp_path / "b.json")


@pytest.mark.parametrize("bad_id", ["../outside", "/abs/path", "a/b", "..", ".hidden", "a\\b"])
def test_object_ids_that_leave_the_views_folder_are_refused(tmp_path: Path, bad_id: str) -> None:
    make_screenshots(tmp_path / "outside", ["outside"])  # a real folder the id would reach
    make_screenshots(tmp_path / "shots" / "x", ["y"])
    ann = tmp_path / "ann.json"
    ann.write_text(json.dumps([{"annotation": "the left one", "objects": [bad_id, "y"], "ans": 0, "visual": True}]))
    with pytest.raises(BadInputError, match=r"entry 0: object id .*one folder name"):
        load_annotations(ann)
    with pytest.raises(BadInputError, match="one folder name"):
        ViewSource(tmp_path / "shots" / "x").view_paths(bad_id)
    result = snare_feat("extract", "--screenshots", tmp_path / "shots" / "x", "--annotations", ann,
                        "--store", tmp_path / "s.zarr", "--model", TINY_CONFIG, "--pretrained", "none",
                        "--workers", "0")
    one_line_error(result, str(ann), "entry 0", "letters, digits")
    assert not (tmp_path / "s.zarr").exists()


def test_shapenet_ids_of_the_real_snare_files_pass_the_id_check() -> None:
    assert len(load_annotations(SNARE / "val.json")) == 2310 and len(load_annotations(SNARE / "test.json")) == 8751


def test_parse_views_keeps_order():
    assert parse_views("6-13") == tuple(range(6, 14))
    assert parse_views("0,2,9-7") == (0, 2, 9, 8, 7)
    with pytest.raises(BadInputError):
        parse_views("6-x")
    with pytest.raises(BadInputError):
        parse_views("1,1")


def test_views_are_bounded_before_any_list_is_built():
    """'--views 0-999999999' built a list of 10^9 ints (a MemoryError traceback) and a 5000-digit view number
    was int()'s ValueError traceback: views are numbered below MAX_VIEWS, one line otherwise."""
    for spec in ("0-5000", "0-999999999", "9" * 5000, "0,1024"):
        with pytest.raises(BadInputError, match=r"--views .*: views are numbered 0 to 1023$"):
            parse_views(spec)
    from snare_features.sources import MAX_VIEWS

    assert parse_views(f"{MAX_VIEWS - 1}-0") == tuple(range(MAX_VIEWS - 1, -1, -1))
    with pytest.raises(BadInputError, match="numbered 0 to"):
        ViewSource(Path("."), views=(0, MAX_VIEWS), layout="folder")


def test_rgba_composited_on_white_and_modes_converted(tmp_path):
    rgba = np.zeros((4, 4, 4), np.uint8)
    rgba[0, 0] = (255, 0, 0, 255)
    Image.fromarray(rgba, "RGBA").save(tmp_path / "rgba.png")
    Image.fromarray(np.full((4, 4), 7, np.uint8), "L").save(tmp_path / "grey.png")
    Image.new("P", (4, 4), 3).save(tmp_path / "pal.png")
    out = np.asarray(load_rgb(tmp_path / "rgba.png"))
    assert tuple(out[0, 0]) == (255, 0, 0) and tuple(out[1, 1]) == (255, 255, 255)
    assert tuple(np.asarray(load_rgb(tmp_path / "grey.png"))[0, 0]) == (7, 7, 7)
    assert load_rgb(tmp_path / "pal.png").mode == "RGB"


def test_truncated_and_non_image_files_are_named(tmp_path):
    Image.new("RGB", (64, 64), "red").save(tmp_path / "ok.png")
    (tmp_path / "cut.png").write_bytes((tmp_path / "ok.png").read_bytes()[:60])
    (tmp_path / "text.png").write_text("hello")
    for name in ("cut.png", "text.png"):
        with pytest.raises(BadInputError, match=name):
            load_rgb(tmp_path / name)
    with pytest.raises(BadInputError, match="missing.png: view image not found"):
        load_rgb(tmp_path / "missing.png")


def test_only_regular_files_are_opened_as_views_and_annotation_files(tmp_path):
    """A FIFO blocked the open forever; a device (a symlink to one too) and a folder named like a view are each
    one error naming the file, as a bad view (what --skip-bad skips); an annotation file likewise."""
    import os

    os.mkfifo(tmp_path / "pipe.png")
    (tmp_path / "zero.png").symlink_to("/dev/zero")
    (tmp_path / "folder.png").mkdir()
    Image.new("RGB", (4, 4), "red").save(tmp_path / "real.png")
    (tmp_path / "link.png").symlink_to(tmp_path / "real.png")
    for name, message in (("pipe.png", "is a named pipe (FIFO), not a regular file"),
                          ("zero.png", "is a character device, not a regular file"),
                          ("folder.png", "a folder, not a view image")):
        with pytest.raises(BadInputError) as refused:
            load_rgb(tmp_path / name)
        assert str(refused.value) == f"{tmp_path / name}: {message}" + (
            " (the view image must be one)" if "regular" in message else "")
    assert load_rgb(tmp_path / "link.png").getpixel((0, 0)) == (255, 0, 0)  # a symlink to a file is a file
    with pytest.raises(BadInputError, match=r"pipe\.png: is a named pipe \(FIFO\), not a regular file"):
        load_annotations(tmp_path / "pipe.png")


def test_view_sources(tmp_path):
    for k in range(3):
        (tmp_path / "obj").mkdir(exist_ok=True)
        Image.new("RGB", (4, 4)).save(tmp_path / "obj" / f"v{k}.png")
    folder = ViewSource(tmp_path, views=(2, 0), layout="folder")
    assert [p.name for p in folder.view_paths("obj")] == ["v2.png", "v0.png"]
    shots = ViewSource(tmp_path, views=(6, 7))
    assert [p.name for p in shots.view_paths("obj")] == ["obj-6.png", "obj-7.png"]
    with pytest.raises(BadInputError, match="no folder for object 'nope'"):
        shots.view_paths("nope")
    with pytest.raises(BadInputError, match="have no folder"):
        shots.check_objects(["obj", "nope"])


def test_views_dir_and_ask_take_a_folder_in_one_natural_order(tmp_path):
    """--views-dir sorted names as text (0.png ... 13.png with --views 6-13 picked 2.png ... 9.png) while `ask`
    sorted naturally: both now list a folder through sources.list_images, numbers in order."""
    from magic_model.grounder import object_photos

    obj = tmp_path / "obj"
    obj.mkdir()
    for k in range(14):
        (obj / f"{k}.png").write_bytes(b"x")
    source = ViewSource(tmp_path, views=parse_views("6-13"), layout="folder")
    assert [p.name for p in source.view_paths("obj")] == [f"{k}.png" for k in range(6, 14)]
    assert object_photos(obj) == list_images(obj) == [obj / f"{k}.png" for k in range(14)]
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    names = ["v10.png", "V2.jpg", "v2.PNG", "v01.png", "v1.png", "a1\u00b22.png", "notes.txt"]
    for name in names:
        (mixed / name).write_bytes(b"x")
    want = ["a1\u00b22.png", "v01.png", "v1.png", "V2.jpg", "v2.PNG", "v10.png"]  # ties broken by the name
    assert [p.name for p in list_images(mixed)] == want == [p.name for p in object_photos(mixed)]
    assert [p.name for p in ViewSource(tmp_path, views=(5, 0), layout="folder").view_paths("mixed")] == \
        ["v10.png", "a1\u00b22.png"]


def test_annotation_file_too_large_to_hold_is_refused_from_its_size(tmp_path):
    """A JSON file is read whole and json.loads holds ~5x its bytes: a file over MAX_JSON_BYTES (1 GiB, 140x
    SNARE's train.json) is refused from its size before a byte is read (a sparse file: no disk, no memory)."""
    limit = 1 << 30  # fileio.MAX_JSON_BYTES, checked below
    huge = tmp_path / "huge.json"
    with open(huge, "wb") as f:
        f.truncate(limit + 1)
    with pytest.raises(BadInputError, match=rf"huge\.json: annotation file of {limit + 1:,} bytes, over "
                                            rf"the {limit:,} read into memory$"):
        load_annotations(huge)
    from snare_features import fileio

    assert fileio.MAX_JSON_BYTES == limit


# -- the pixel limit: decompression bombs refused from the header ---------------------------------------------
@pytest.fixture(scope="module")
def bomb_12k(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """12000x12000 RGBA, one colour: ~0.6 MB on disk, 576 MB decoded (and several GB converting to RGB)."""
    path = write_flat_png(tmp_path_factory.mktemp("bomb") / "big.png", 12000, 12000, RGBA, 8, bytes([10, 20, 30, 255]))
    assert path.stat().st_size < 2_000_000
    return path


def test_oversized_image_refused_from_header_by_default(bomb_12k):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no DecompressionBombWarning either: our limit decides, not PIL's
        start = time.perf_counter()
        with pytest.raises(BadInputError) as refused:
            load_rgb(bomb_12k)
        elapsed = time.perf_counter() - start
    message = str(refused.value)
    assert "\n" not in message and message.startswith(f"{bomb_12k}: ")
    assert "12000x12000" in message and "144,000,000 pixels" in message
    assert f"{sources.DEFAULT_MAX_PIXELS:,}" in message and "--max-pixels" in message
    assert elapsed < 0.5, f"refusing took {elapsed:.2f}s: the image was decoded"


def test_refusing_oversized_image_does_not_decode_it(bomb_12k):
    """Peak memory of a fresh process (its ru_maxrss is its own, unlike pytest's) around one refusal."""
    probe = (
        "import json, resource, sys, time\n"
        "from snare_features.errors import BadInputError\n"
        "from snare_features.sources import load_rgb\n"
        "before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        "start = time.perf_counter()\n"
        "try:\n"
        "    load_rgb(sys.argv[1])\n"
        "    refused = False\n"
        "except BadInputError:\n"
        "    refused = True\n"
        "seconds = time.perf_counter() - start\n"
        "grown_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before\n"
        "print(json.dumps({'refused': refused, 'seconds': seconds, 'grown_mb': grown_kb / 1024}))\n"
    )
    package_root = str(Path(sources.__file__).resolve().parents[1])  # the snare_features under test
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([package_root, os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run([sys.executable, "-c", probe, str(bomb_12k)], capture_output=True, text=True, env=env,
                          timeout=120, check=True)
    result = json.loads(done.stdout.splitlines()[-1])
    print(f"refusing 12000x12000: {result}")
    assert result["refused"] and result["seconds"] < 0.5 and result["grown_mb"] < 200, result


def test_lowered_and_raised_limits(tmp_path):
    small = write_flat_png(tmp_path / "small.png", 200, 200, RGB, 8, bytes([1, 2, 3]))
    large = write_flat_png(tmp_path / "large.png", 300, 300, RGB, 8, bytes([1, 2, 3]))
    with pytest.raises(BadInputError, match=r"large\.png: image is 300x300 = 90,000 pixels, over the limit of 80,000"):
        load_rgb(large, max_pixels=80_000)
    assert load_rgb(small, max_pixels=80_000).size == (200, 200)
    assert load_rgb(large, max_pixels=90_000).getpixel((299, 299)) == (1, 2, 3)  # the limit itself is allowed


def test_our_limit_overrides_pils_guard_and_leaves_it_as_it_was(tmp_path, monkeypatch):
    """With PIL's guard set below an image that --max-pixels allows, ours decides: no PIL error, no warning."""
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 10_000)  # PIL refuses above 20,000 pixels, warns above 10,000
    path = write_flat_png(tmp_path / "view.png", 200, 200, RGBA, 8, bytes([0, 0, 0, 0]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert load_rgb(path, max_pixels=80_000).getpixel((0, 0)) == (255, 255, 255)
    assert Image.MAX_IMAGE_PIXELS == 10_000
    with pytest.raises(BadInputError, match="over the limit of 1,000 pixels"):
        load_rgb(path, max_pixels=1_000)
    assert Image.MAX_IMAGE_PIXELS == 10_000


def test_pil_decompression_bomb_is_a_bad_input_not_a_traceback(tmp_path):
    """20000x20000 (400 MP, over PIL's hard 179 MP limit): Image.open itself raised DecompressionBombError."""
    path = write_flat_png(tmp_path / "bomb.png", 20000, 20000, GREY, 1, b"\0")
    assert path.stat().st_size < 1_000_000
    with pytest.raises(BadInputError, match=r"bomb\.png: image is 20000x20000 = 400,000,000 pixels"):
        load_rgb(path)


# -- 16-bit images are scaled to 8 bits, not clipped -----------------------------------------------------------
def _random16(shape: tuple[int, ...], seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 65536, shape, dtype=np.uint32).astype(np.uint16)


@pytest.mark.parametrize("colour_type", [GREY, GREY_ALPHA, RGB, RGBA],
                         ids=["grey16", "grey-alpha16", "rgb48", "rgba64"])
def test_16bit_png_matches_its_8bit_version(tmp_path, colour_type):
    """Scaled by >> 8 (the top byte), as Pillow already reduces 16-bit RGB/RGBA/LA PNGs; not clipped at 255."""
    channels = CHANNELS[colour_type]
    pixels16 = _random16((24, 32) if channels == 1 else (24, 32, channels), seed=colour_type)
    pixels8 = (pixels16 >> 8).astype(np.uint8)
    out16 = np.asarray(load_rgb(write_png(tmp_path / "deep.png", pixels16, colour_type))).astype(int)
    out8 = np.asarray(load_rgb(write_png(tmp_path / "flat.png", pixels8, colour_type))).astype(int)
    assert out16.shape == out8.shape == (24, 32, 3)
    assert np.abs(out16 - out8).max() <= 1
    assert (out16 == 255).mean() < 0.05  # clipping made ~99.5 % of the pixels white


def test_16bit_grey_equals_16bit_rgb_of_the_same_values(tmp_path):
    """Greyscale is scaled exactly as Pillow scales 16-bit RGB, so the same picture decodes the same."""
    grey = _random16((16, 16), seed=7)
    out_grey = np.asarray(load_rgb(write_png(tmp_path / "grey.png", grey, GREY)))
    out_rgb = np.asarray(load_rgb(write_png(tmp_path / "rgb.png", np.stack([grey] * 3, axis=-1), RGB)))
    np.testing.assert_array_equal(out_grey, out_rgb)
    assert out_grey[0, 0, 0] == grey[0, 0] >> 8


@pytest.mark.parametrize("mode", ["I", "I;16B"])
def test_other_16bit_greyscale_modes_are_scaled(tmp_path, mode):
    """Older Pillow opens 16-bit greyscale PNGs as "I" (32-bit); TIFFs can be "I;16B" (big-endian)."""
    values = _random16((8, 8), seed=3)
    if mode == "I":
        img = Image.fromarray(values.astype(np.int32))
    else:
        img = Image.frombytes("I;16B", (8, 8), values.astype(">u2").tobytes())
    img.save(tmp_path / "grey.tif")
    assert Image.open(tmp_path / "grey.tif").mode == mode
    out = np.asarray(load_rgb(tmp_path / "grey.tif"))
    np.testing.assert_array_equal(out, np.stack([values >> 8] * 3, axis=-1))


def test_8bit_modes_unchanged(tmp_path):
    """What already worked keeps working: alpha and palette transparency on white, greyscale, palette."""
    la = np.zeros((4, 4, 2), np.uint8)
    la[0, 0] = (40, 255)
    la[0, 1] = (40, 0)
    la[0, 2] = (0, 128)  # half-transparent black over white: 127 or 128
    palette = Image.new("P", (4, 4), 1)
    palette.putpalette([0, 0, 0, 200, 10, 10] + [0] * 762)
    palette.putpixel((0, 0), 0)
    palette.save(tmp_path / "pal-t.png", transparency=0)
    Image.new("P", (4, 4), 1).save(tmp_path / "pal.png")
    out = np.asarray(load_rgb(write_png(tmp_path / "la.png", la, GREY_ALPHA))).astype(int)
    assert tuple(out[0, 0]) == (40, 40, 40) and tuple(out[0, 1]) == (255, 255, 255)
    assert abs(int(out[0, 2, 0]) - 127) <= 1
    out = np.asarray(load_rgb(tmp_path / "pal-t.png"))
    assert tuple(out[0, 0]) == (255, 255, 255) and tuple(out[1, 1]) == (200, 10, 10)
    assert load_rgb(tmp_path / "pal.png").mode == "RGB"
    grey = np.arange(16, dtype=np.uint8).reshape(4, 4) * 16
    np.testing.assert_array_equal(np.asarray(load_rgb(write_png(tmp_path / "g.png", grey, GREY))),
                                  np.stack([grey] * 3, axis=-1))


# -- only raster formats Pillow decodes itself ----------------------------------------------------------------
EPS_PROBE = (
    "import sys\n"
    "from pathlib import Path\n"
    "from snare_features.errors import BadInputError\n"
    "from snare_features.sources import load_rgb\n"
    "from magic_model.grounder import Photo\n"
    "for read in (load_rgb, lambda p: Photo(p).rgb(), lambda p: Photo(Path(p).read_bytes() and p).rgb()):\n"
    "    try:\n"
    "        read(sys.argv[1])\n"
    "        print('decoded')\n"
    "    except BadInputError as err:\n"
    "        print('refused:', err)\n"
)


def test_a_view_is_never_handed_to_another_program_to_decode(tmp_path):
    """PIL reads a file by its content: an EPS named like a view was handed to Ghostscript (`gs`, a program with a
    history of sandbox escapes) to render, so a file read from disk ran a program. Views and photos are read as
    raster formats Pillow decodes itself only; a `gs` on PATH that would leave a mark shows it never runs."""
    eps = tmp_path / "view-6.png"
    Image.new("RGB", (8, 8), "red").save(eps, format="EPS")
    assert eps.read_bytes().startswith(b"%!PS-Adobe")
    bin_dir, mark = tmp_path / "bin", tmp_path / "gs-ran"
    bin_dir.mkdir()
    (bin_dir / "gs").write_text(f"#!/bin/sh\ntouch {mark}\nexit 1\n")
    (bin_dir / "gs").chmod(0o755)
    package_root = str(Path(sources.__file__).resolve().parents[1])
    env = {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}",
           "PYTHONPATH": os.pathsep.join([package_root, os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run([sys.executable, "-c", EPS_PROBE, str(eps)], capture_output=True, text=True, env=env,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    lines = done.stdout.splitlines()
    assert len(lines) == 3 and all(line.startswith(f"refused: {eps}: not a readable image") for line in lines), lines
    assert not mark.exists()
    assert "TIFF" in lines[0] and "EPS" not in lines[0]  # the message says which formats are read
