"""`snare-feat ask` and `Grounder`: trained tiny runs answer about photo files and arrays exactly as `eval` scores the
same objects from the store; the identity check, the --store cache, view padding and every bad input."""

from __future__ import annotations

import json
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import SMALL_MAGIC, TINY_CONFIG, one_line_error, snare_feat_here
from PIL import Image

from magic_model import Grounder
from magic_model.config import TrainConfig
from magic_model.evaluate import load_run_model, predict_logits, run_dataset
from magic_model.grounder import Photo, object_photos
from magic_model.models import Magic, MagicConfig, Match, MatchConfig, ZeroShot, ZeroShotConfig
from magic_model.train import train
from snare_features.errors import BadInputError, StoreError
from snare_features.store import FeatureStore

pytestmark = pytest.mark.usefixtures("one_torch_thread")

VIEWS = range(6, 14)  # the store's rows came from these screenshot views
RUNS = {"magic": {}, "no-view-context": {"options": {"view_context": False}},
        "no-object-context": {"options": {"object_context": False}}, "match": {"model": "match"},
        "zero-shot": {"model": "zero-shot"}}
TOL = 1e-5


@pytest.fixture(scope="module")
def runs(tiny_store, tmp_path_factory) -> dict[str, Path]:
    """One-epoch runs of each model over the tiny store (zero-shot: its one evaluation), in fp32: the default, auto,
    is bf16 on a CPU with AVX512-BF16, whose sums depend on the batch's shape, and these tests compare ask with eval
    to 1e-5."""
    base = tmp_path_factory.mktemp("ask_runs")
    out = {}
    for name, options in RUNS.items():
        if options.get("model", "magic") == "magic":
            options = {**options, "options": SMALL_MAGIC | options.get("options", {})}
        cfg = TrainConfig(train=str(tiny_store.train), val=str(tiny_store.val), store=str(tiny_store.store_path),
                          out=str(base / name), epochs=1 if options.get("model") != "zero-shot" else 0,
                          batch_size=32, warmup_steps=5, device="cpu", **({"precision": "fp32"} | options))
        train(cfg, progress=False)
        out[name] = base / name
    return out


@pytest.fixture(scope="module")
def entries(tiny_store, tmp_path_factory) -> tuple[Path, list[dict]]:
    """Val entries with two objects, as an annotation file of their own."""
    pairs = [e for e in json.loads(tiny_store.val.read_text()) if len(e["objects"]) == 2][:12]
    path = tmp_path_factory.mktemp("ask_entries") / "pairs.json"
    path.write_text(json.dumps(pairs))
    return path, pairs


def views_of(tiny_store, object_id: str) -> list[Path]:
    return [tiny_store.screenshots / object_id / f"{object_id}-{k}.png" for k in VIEWS]


def eval_probabilities(run: Path, annotations: Path, objects: int = 2):
    cfg, model = load_run_model(run)
    dataset = run_dataset(cfg, annotations, objects=objects)
    logits, index = predict_logits(model, dataset, 256)
    assert torch.equal(index, torch.arange(len(dataset)))
    return logits.softmax(dim=1), dataset


# -- view padding in the models --------------------------------------------------------------------------------
SMALL = dict(image_dim=24, text_width=20, width=32, heads=4, feedforward=32, head_hidden=16)
PADDED_MODELS = {
    "magic": lambda: Magic(MagicConfig(**SMALL)),
    "no-object-context": lambda: Magic(MagicConfig(**SMALL, object_context=False)),
    "no-view-context": lambda: Magic(MagicConfig(**SMALL, view_context=False)),
    "no-context": lambda: Magic(MagicConfig(**SMALL, object_context=False, view_context=False)),
    "match": lambda: Match(MatchConfig(image_dim=24, embed_dim=24, hidden=(32, 16))),
    "zero-shot": lambda: ZeroShot(ZeroShotConfig(image_dim=24, embed_dim=24)),
}


@pytest.mark.parametrize("name", PADDED_MODELS)
def test_padded_views_give_the_logits_of_the_unpadded_objects(name: str) -> None:
    torch.manual_seed(0)
    model = PADDED_MODELS[name]().eval()
    g = torch.Generator().manual_seed(1)
    m, k_small, k_big, length = 3, 3, 5, 6
    small = torch.randn(1, m, k_small, 24, generator=g)
    tokens, pooled = torch.randn(2, length, 20, generator=g), torch.randn(2, 24, generator=g)
    token_pad = torch.zeros(2, length, dtype=torch.bool)
    token_pad[0, 4:] = True
    alone = model(small, tokens[:1], token_pad[:1], pooled[:1])
    # the same question padded to 5 views, in a batch with a question that has 5 real views
    images = torch.randn(2, m, k_big, 24, generator=g) * 100  # what the padded slots hold must not matter
    images[0, :, :k_small] = small[0]
    view_pad = torch.zeros(2, m, k_big, dtype=torch.bool)
    view_pad[0, :, k_small:] = True
    with torch.no_grad():
        both = model(images, tokens, token_pad, pooled, view_pad)
        unpadded_other = model(images[1:], tokens[1:], token_pad[1:], pooled[1:])
        perm = torch.randperm(k_big, generator=g)  # padding anywhere among the views, not only at the end
        shuffled = model(images[:, :, perm], tokens, token_pad, pooled, view_pad[:, :, perm])
    torch.testing.assert_close(both[:1], alone, rtol=0, atol=1e-5)
    torch.testing.assert_close(both[1:], unpadded_other, rtol=0, atol=1e-5)
    torch.testing.assert_close(shuffled, both, rtol=0, atol=1e-5)
    # objects scored without context between objects: each padded object equals it alone with its real views
    if name in ("no-object-context", "no-context", "match", "zero-shot"):
        counts = [1, 4, 2]
        mixed = torch.randn(1, m, 4, 24, generator=g)
        pad = torch.tensor([[[j >= c for j in range(4)] for c in counts]])
        with torch.no_grad():
            out = model(mixed, tokens[:1], token_pad[:1], pooled[:1], pad)
            for j, c in enumerate(counts):
                own = model(mixed[:, j:j + 1, :c], tokens[:1], token_pad[:1], pooled[:1])
                torch.testing.assert_close(out[:, j], own[:, 0], rtol=0, atol=1e-5)
    with pytest.raises(ValueError, match="no real view"):
        model(images, tokens, token_pad, pooled, torch.ones_like(view_pad))


# -- ask equals eval -------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", RUNS)
def test_ask_on_the_screenshots_gives_evals_probabilities(name: str, runs, entries, tiny_store) -> None:
    path, pairs = entries
    want, _ = eval_probabilities(runs[name], path)
    grounder = Grounder.load(runs[name], device="cpu")
    questions = [(e["annotation"], [views_of(tiny_store, o) for o in e["objects"]]) for e in pairs]
    many = grounder.which_many(questions)
    got = torch.tensor([a.probabilities for a in many])
    torch.testing.assert_close(got, want, rtol=0, atol=TOL)
    one = grounder.which(*questions[0])
    torch.testing.assert_close(torch.tensor(one.probabilities), want[0], rtol=0, atol=TOL)
    assert one.choice == int(want[0].argmax()) and one.views == [8, 8] and one.encoded == 16


@pytest.mark.parametrize("name", ["magic", "match"])
def test_three_objects_score_as_eval_with_a_distractor(name: str, runs, entries, tiny_store) -> None:
    path, pairs = entries
    want, dataset = eval_probabilities(runs[name], path, objects=3)
    grounder = Grounder.load(runs[name], device="cpu")
    questions = []
    for i, e in enumerate(pairs[:6]):
        third = dataset.object_ids[int(dataset.distractors[i, 0])]
        questions.append((e["annotation"], [views_of(tiny_store, o) for o in [*e["objects"], third]]))
    got = torch.tensor([a.probabilities for a in grounder.which_many(questions)])
    torch.testing.assert_close(got, want[:6], rtol=0, atol=TOL)


def test_cli_ask_json_equals_eval_and_show_draws_the_answer(runs, entries, tiny_store, tmp_path: Path) -> None:
    path, pairs = entries
    want, _ = eval_probabilities(runs["magic"], path)
    folders = []
    for j, object_id in enumerate(pairs[1]["objects"]):  # one folder per object, holding views 6..13
        folder = tmp_path / f"object-{j}"
        folder.mkdir()
        for view in views_of(tiny_store, object_id):
            shutil.copy(view, folder / view.name)
        folders.append(folder)
    png = tmp_path / "choice.png"
    result = snare_feat_here("ask", runs["magic"], pairs[1]["annotation"], "--object", folders[0], "--object",
                             f"{folders[1]}/*.png", "--json", "--show", png, "--device", "cpu")
    assert result.returncode == 0, result.stderr
    answer = json.loads(result.stdout)  # --json: the JSON line and nothing else on stdout
    assert answer["objects"] == [str(folders[0]), f"{folders[1]}/*.png"] and answer["views"] == [8, 8]
    assert answer["run"] == str(runs["magic"]) and answer["encoder_key"] == tiny_store.key
    np.testing.assert_allclose(answer["probabilities"], want[1].numpy(), rtol=0, atol=TOL)
    assert answer["choice"] == int(want[1].argmax())
    human = snare_feat_here("ask", runs["magic"], pairs[1]["annotation"], "--object", folders[0], "--object",
                            f"{folders[1]}/*.png", "--device", "cpu")
    assert f"choice: {answer['choice']}" in human.stdout
    with Image.open(png) as img:
        assert img.format == "PNG" and img.width > 8 * 128 and img.height > 2 * 128


# -- images as arrays, PIL images, EXIF, modes -----------------------------------------------------------------
def test_arrays_pil_images_and_files_give_the_same_answer(runs, entries, tiny_store) -> None:
    _, pairs = entries
    grounder = Grounder.load(runs["magic"], device="cpu")
    files = [views_of(tiny_store, o) for o in pairs[2]["objects"]]
    by_file = grounder.which(pairs[2]["annotation"], files)
    rgba = [[np.asarray(Image.open(p)) for p in views] for views in files]  # H x W x 4, as a camera SDK gives
    assert rgba[0][0].shape[2] == 4 and rgba[0][0].dtype == np.uint8
    by_array = grounder.which(pairs[2]["annotation"], rgba)
    by_pil = grounder.which(pairs[2]["annotation"], [[Image.open(p) for p in views] for views in files])
    assert by_array.probabilities == by_file.probabilities == by_pil.probabilities
    # fewer photos for one object, grey and RGB frames: all used, answer well formed
    grey = [np.asarray(Image.open(p).convert("L")) for p in files[0][:3]]
    rgb = [np.asarray(Image.open(p).convert("RGB")) for p in files[1]]
    mixed = grounder.which(pairs[2]["annotation"], [grey, rgb + rgb])
    assert mixed.views == [3, 16] and abs(sum(mixed.probabilities) - 1) < 1e-6
    with pytest.raises(BadInputError, match="dtype float32"):
        grounder.which("the red one", [[rgb[0].astype(np.float32)], [rgb[1]]])


def test_exif_orientation_16_bit_and_palette_photos(tmp_path: Path) -> None:
    pixels = np.random.default_rng(0).integers(0, 256, (24, 40, 3), dtype=np.uint8)
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees clockwise to display
    Image.fromarray(pixels).save(tmp_path / "phone.jpg", exif=exif.tobytes(), quality=95)
    upright = Photo(tmp_path / "phone.jpg").rgb()
    assert upright.size == (24, 40)
    deep = (np.arange(24 * 40, dtype=np.uint16).reshape(24, 40) * 60)
    Image.fromarray(deep).save(tmp_path / "deep.png")
    assert np.array_equal(np.asarray(Photo(tmp_path / "deep.png").rgb())[..., 0], (deep >> 8).astype(np.uint8))
    palette = Image.fromarray(pixels).convert("P")
    palette.info["transparency"] = 0
    palette.save(tmp_path / "palette.png", transparency=0)
    assert Photo(tmp_path / "palette.png").rgb().mode == "RGB"
    assert Photo(tmp_path / "phone.jpg").id == Photo(str(tmp_path / "phone.jpg")).id
    assert Photo(pixels).id != Photo(pixels.reshape(40, 24, 3)).id


def test_folders_globs_and_files_of_photos(tmp_path: Path) -> None:
    for name in ("v10.png", "v2.PNG", "v1.jpg", "notes.txt"):
        (tmp_path / name).write_bytes(b"x")
    assert [p.name for p in object_photos(tmp_path)] == ["v1.jpg", "v2.PNG", "v10.png"]
    assert [p.name for p in object_photos(f"{tmp_path}/v*.png")] == ["v10.png"]
    assert object_photos(tmp_path / "v1.jpg") == [tmp_path / "v1.jpg"]


def test_concurrent_which_calls_from_threads(runs, entries, tiny_store) -> None:
    _, pairs = entries
    grounder = Grounder.load(runs["match"], device="cpu")
    questions = [(e["annotation"], [views_of(tiny_store, o) for o in e["objects"]]) for e in pairs[:4]]
    want = [grounder.which(*q).probabilities for q in questions]
    got: dict[int, list[float]] = {}

    def ask(i: int) -> None:
        for _ in range(3):
            got[i] = grounder.which(*questions[i]).probabilities

    threads = [threading.Thread(target=ask, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert [got[i] for i in range(4)] == want


# -- identity --------------------------------------------------------------------------------------------------
def test_other_weights_are_refused_naming_both_keys(runs, tiny_store, tmp_path: Path) -> None:
    import open_clip

    from snare_features.encoders import EncoderSpec, load_encoder

    open_clip.add_model_config(TINY_CONFIG)
    torch.manual_seed(1)  # not the random-init seed: other weights
    torch.save(open_clip.create_model(TINY_CONFIG.stem).state_dict(), tmp_path / "other.pt")
    found = load_encoder(EncoderSpec(model=str(TINY_CONFIG), pretrained=str(tmp_path / "other.pt"),
                                     device="cpu")).key(tuple(VIEWS), "float16")
    assert found != tiny_store.key
    with pytest.raises(StoreError, match=found):
        Grounder.load(runs["magic"], pretrained=str(tmp_path / "other.pt"), device="cpu")
    shots = tiny_store.screenshots
    ids = sorted(p.name for p in shots.iterdir())[:2]
    result = snare_feat_here("ask", runs["magic"], "the red one", "--object", shots / ids[0], "--object",
                             shots / ids[1],
                             "--pretrained", tmp_path / "other.pt", "--device", "cpu")
    one_line_error(result, tiny_store.key, found)


# -- the cache -------------------------------------------------------------------------------------------------
def count_encodes(grounder: Grounder) -> list[int]:
    calls = [0]
    encode = grounder.encoder.encode_images

    def counted(images):
        calls[0] += len(images)
        return encode(images)

    grounder.encoder.encode_images = counted
    return calls


def moved_run(run: Path, tmp_path: Path, **changes) -> Path:
    """A copy of `run` whose config.json differs by `changes`."""
    copy = tmp_path / f"run-{len(list(tmp_path.iterdir()))}"
    shutil.copytree(run, copy)
    info = json.loads((copy / "config.json").read_text())
    (copy / "config.json").write_text(json.dumps({**info, **changes}))
    return copy


@pytest.mark.parametrize("where", ["run's store", "new store"])
def test_cache_avoids_a_second_encode(where: str, runs, entries, tiny_store, tmp_path: Path) -> None:
    _, pairs = entries
    run = runs["magic"]
    if where == "run's store":  # a copy: the session's tiny store stays as it is
        store = tmp_path / "features.zarr"
        shutil.copytree(tiny_store.store_path, store)
        run = moved_run(run, tmp_path, store=str(store))
    else:
        store = tmp_path / "photos.zarr"
    objects = [views_of(tiny_store, o) for o in pairs[3]["objects"]]
    first = Grounder.load(run, device="cpu", cache=str(store))
    calls = count_encodes(first)
    a = first.which(pairs[3]["annotation"], objects)
    assert calls[0] == 16 and (a.encoded, a.cached) == (16, 0)
    group = FeatureStore(str(store)).group(tiny_store.key)
    photo_ids = [Photo(p).id for views in objects for p in views]
    assert all(i.startswith("photo-") for i in photo_ids) and set(photo_ids) <= set(group.object_ids())
    rows = group.read_images(photo_ids).astype(np.float32)
    assert np.isfinite(rows).all() and (rows == rows[:, :1]).all()  # every view slot holds the photo's feature
    again = Grounder.load(run, device="cpu", cache=str(store))  # a new process would find them the same way
    calls = count_encodes(again)
    b = again.which(pairs[3]["annotation"], objects)
    assert calls[0] == 0 and (b.encoded, b.cached) == (0, 16)
    assert b.probabilities == a.probabilities
    assert FeatureStore(str(store)).group(tiny_store.key).rows("object").keys() == group.rows("object").keys()


def test_cache_locked_by_a_live_writer_answers_without_caching(runs, entries, tiny_store, tmp_path: Path) -> None:
    _, pairs = entries
    store = tmp_path / "photos.zarr"
    objects = [views_of(tiny_store, o) for o in pairs[4]["objects"]]
    grounder = Grounder.load(runs["match"], device="cpu", cache=str(store))
    grounder.which(pairs[4]["annotation"], [objects[0][:1], objects[1][:1]])  # creates the group
    writable = FeatureStore(str(store), writable=True)
    with writable.lock(tiny_store.key), pytest.warns(UserWarning, match="photos not cached.*being written by pid"):
        answer = grounder.which(pairs[4]["annotation"], objects)
    assert answer.encoded == 14 and answer.cached == 2
    assert len(FeatureStore(str(store)).group(tiny_store.key).object_ids()) == 2


def test_cli_store_cache_and_nothing_written_without_it(runs, tiny_store, tmp_path: Path) -> None:
    shots = tiny_store.screenshots
    ids = sorted(p.name for p in shots.iterdir())[:2]
    folders = [f"{shots / i}/{i}-1[0-3].png" for i in ids]  # views 10..13 of each
    args = ["ask", runs["match"], "the small one", "--object", folders[0], "--object", folders[1], "--json",
            "--device", "cpu"]

    def tree(root: Path) -> dict[str, tuple[int, int]]:
        return {str(p): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(root.rglob("*"))}

    before = tree(tiny_store.store_path), tree(runs["match"])
    plain = snare_feat_here(*args)
    assert plain.returncode == 0, plain.stderr
    assert (tree(tiny_store.store_path), tree(runs["match"])) == before
    store = tmp_path / "photos.zarr"
    first = json.loads(snare_feat_here(*args, "--store", store).stdout.splitlines()[-1])
    second = json.loads(snare_feat_here(*args, "--store", store).stdout.splitlines()[-1])
    assert (first["encoded"], first["cached"], second["encoded"], second["cached"]) == (8, 0, 0, 8)
    assert second["probabilities"] == first["probabilities"] == json.loads(plain.stdout.splitlines()[-1])[
        "probabilities"]


# -- bad input -------------------------------------------------------------------------------------------------
def test_bad_input_is_one_line_and_writes_nothing(runs, tiny_store, tmp_path: Path) -> None:
    shots = tiny_store.screenshots
    ids = sorted(p.name for p in shots.iterdir())[:2]
    good = [shots / ids[0], shots / ids[1]]
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("no photos here")
    broken = tmp_path / "broken"
    broken.mkdir()
    data = (shots / ids[0] / f"{ids[0]}-6.png").read_bytes()
    (broken / "cut.png").write_bytes(data[: len(data) // 2])
    no_best = tmp_path / "no-best"
    shutil.copytree(runs["magic"], no_best)
    (no_best / "best.pt").unlink()
    store_gone = moved_run(runs["magic"], tmp_path, store=str(tmp_path / "nowhere.zarr"))
    group_gone = moved_run(runs["magic"], tmp_path, encoder="tiny-clip-0000000000000000")
    cache, png = tmp_path / "cache.zarr", tmp_path / "choice.png"
    cases = [
        ((runs["magic"], "the red one", "--object", empty, "--object", good[1]), (str(empty), "no PNG or JPEG")),
        ((runs["magic"], "the red one", "--object", broken, "--object", good[1]), ("cut.png", "not a readable image")),
        ((no_best, "the red one", "--object", good[0], "--object", good[1]), ("no best.pt", "--resume")),
        ((store_gone, "the red one", "--object", good[0], "--object", good[1]), ("nowhere.zarr", "gone")),
        ((group_gone, "the red one", "--object", good[0], "--object", good[1]), ("tiny-clip-0000000000000000", "gone")),
        ((runs["magic"], "the red one", "--object", good[0]), ("1 object(s)", "at least 2")),
        ((runs["magic"], "  ", "--object", good[0], "--object", good[1]), ("sentence is empty",)),
    ]
    for args, needles in cases:
        one_line_error(snare_feat_here("ask", *args, "--store", cache, "--show", png, "--device", "cpu"), *needles)
        assert not cache.exists() and not png.exists()


def test_api_bad_input(runs, tiny_store) -> None:
    grounder = Grounder.load(runs["zero-shot"], device="cpu")
    shots = tiny_store.screenshots
    ids = sorted(p.name for p in shots.iterdir())[:2]
    photo = shots / ids[0] / f"{ids[0]}-6.png"
    with pytest.raises(BadInputError, match="at least 2 objects"):
        grounder.which("the red one", [[photo]])
    with pytest.raises(BadInputError, match="sentence is empty"):
        grounder.which("", [[photo], [photo]])
    with pytest.raises(BadInputError, match="object 1 has no photos"):
        grounder.which("the red one", [[photo], []])
    with pytest.raises(BadInputError, match="photo not found"):
        grounder.which("the red one", [[photo], [photo.with_name("missing.png")]])
    answer = grounder.which("the red one", [photo, photo])  # one photo per object, given bare
    assert answer.probabilities == [0.5, 0.5] and answer.views == [1, 1]


def test_photo_resized_past_the_pixel_limit_is_refused_before_decoding(runs, tiny_store, tmp_path: Path) -> None:
    """A 4000 x 1 photo is 4,000 pixels, but the tiny encoder resizes it to 256000 x 64 (16 MP), over a limit of
    100,000: refused from its size (file, PIL image or array; EXIF turning it a quarter counts), in the API and as
    one line from `ask`."""
    shots = tiny_store.screenshots
    ids = sorted(p.name for p in shots.iterdir())[:1]
    good = shots / ids[0] / f"{ids[0]}-6.png"
    long = tmp_path / "long.png"
    Image.new("RGB", (4000, 1), (9, 9, 9)).save(long)
    turned = tmp_path / "turned.jpg"
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90: the encoder sees 1 x 4000
    Image.new("RGB", (1, 4000), (9, 9, 9)).save(turned, exif=exif)
    grounder = Grounder.load(runs["zero-shot"], device="cpu", max_pixels=100_000)
    for photo in (long, Image.open(long), np.zeros((1, 4000, 3), np.uint8), turned):
        with pytest.raises(BadInputError, match=r"image is 4000x1, which the encoder's preprocess resizes to "
                                                r"256000x64 = 16,384,000 pixels, over the limit of 100,000"):
            grounder.which("the red one", [[good], [photo]])
    one_line_error(snare_feat_here("ask", runs["zero-shot"], "the red one", "--object", good, "--object", long,
                                   "--max-pixels", "100000", "--device", "cpu"), str(long), "256000x64")


def test_sentence_with_a_nul_or_a_lone_surrogate_is_refused(runs, tiny_store) -> None:
    """The rule annotation files follow (sources.check_text): a command line's bytes that are not UTF-8 arrive as
    lone surrogates (surrogateescape) and made a tokenizer traceback; one line naming the character instead."""
    shots = tiny_store.screenshots
    ids = sorted(p.name for p in shots.iterdir())[:2]
    photos = [shots / ids[0] / f"{ids[0]}-6.png", shots / ids[1] / f"{ids[1]}-6.png"]
    grounder = Grounder.load(runs["zero-shot"], device="cpu")
    with pytest.raises(BadInputError, match=r"the sentence 'the red one\\x00' holds a NUL character"):
        grounder.which("the red one\x00", [[photos[0]], [photos[1]]])
    with pytest.raises(BadInputError, match=r"question 1: the sentence 'the r\\udce9d one' holds U\+DCE9"):
        grounder.which_many([("the red one", [[photos[0]], [photos[1]]]), ("the r\udce9d one", [photos, photos])])
    one_line_error(snare_feat_here("ask", runs["zero-shot"], "the r\udce9d one", "--object", photos[0], "--object",
                                   photos[1], "--device", "cpu"), "U+DCE9", "not encodable as UTF-8")


def test_fifo_given_as_a_photo_is_refused_not_a_hang(runs, tiny_store, tmp_path: Path) -> None:
    """Opening a FIFO blocks until something writes to it: a FIFO photo (a path, a glob's match) is one line
    naming it, in the API (with and without a cache, which reads the bytes) and from `ask`."""
    import os

    shots = tiny_store.screenshots
    ids = sorted(p.name for p in shots.iterdir())[:1]
    good = shots / ids[0] / f"{ids[0]}-6.png"
    fifo = tmp_path / "pipe.png"
    os.mkfifo(fifo)
    for cache in (None, str(tmp_path / "cache.zarr")):
        grounder = Grounder.load(runs["zero-shot"], device="cpu", cache=cache)
        with pytest.raises(BadInputError, match=r"pipe\.png: is a named pipe \(FIFO\), not a regular file"):
            grounder.which("the red one", [[good], [fifo]])
    assert object_photos(f"{tmp_path}/*.png") == [fifo] and object_photos(fifo) == [fifo]
    for spec in (fifo, f"{tmp_path}/*.png"):
        one_line_error(snare_feat_here("ask", runs["zero-shot"], "the red one", "--object", good, "--object", spec,
                                       "--device", "cpu"), f"{fifo}: is a named pipe (FIFO)")


def test_a_run_config_edited_to_name_another_group_is_refused(runs, tiny_store, tmp_path: Path) -> None:
    """The run's checkpoint records the group it was trained on: a config.json naming another group of the same
    sizes (here the same encoder on other views) is refused, not used to encode the photos."""
    from snare_features.extract import ExtractConfig, run_extract
    from snare_features.sources import ViewSource

    store = tmp_path / "features.zarr"
    shutil.copytree(tiny_store.store_path, store)
    other = run_extract(ExtractConfig(source=ViewSource(tiny_store.screenshots, views=(6, 7)),
                                      annotations=[tiny_store.val], encoder=tiny_store.spec, store=str(store),
                                      workers=0, progress=False)).encoder_key
    info = json.loads((runs["magic"] / "config.json").read_text())
    run = moved_run(runs["magic"], tmp_path, store=str(store), encoder=other,
                    config={**info["config"], "store": str(store), "encoder": other})
    shots = tiny_store.screenshots
    ids = sorted(p.name for p in shots.iterdir())[:2]
    one_line_error(snare_feat_here("ask", run, "the red one", "--object", shots / ids[0], "--object", shots / ids[1],
                                   "--device", "cpu"),
                   f"{run / 'best.pt'}: trained on encoder group {tiny_store.key}, but {run / 'config.json'} names "
                   f"{other}")


def test_show_into_a_folder_is_refused_naming_it(runs, tiny_store, tmp_path: Path) -> None:
    """`--show DIR` named our hidden temp file in its error (and only after answering); now the folder given."""
    shots = tiny_store.screenshots
    ids = sorted(p.name for p in shots.iterdir())[:2]
    folder = tmp_path / "pictures"
    folder.mkdir()
    message = one_line_error(snare_feat_here("ask", runs["zero-shot"], "the red one", "--object", shots / ids[0],
                                             "--object", shots / ids[1], "--show", folder, "--device", "cpu"),
                             f"{folder}: is a folder; the picture is one file")
    assert ".tmp-" not in message and not list(folder.iterdir())


def palette_images() -> tuple[Image.Image, Image.Image, Image.Image]:
    """A red and a blue palette image with the very same indices, and the red one with index 0 transparent."""
    indices = np.zeros((16, 16), dtype=np.uint8)
    indices[4:12, 4:12] = 1
    red, blue = Image.fromarray(indices, "P"), Image.fromarray(indices, "P")
    red.putpalette([255, 255, 255, 200, 0, 0] + [0] * 762)
    blue.putpalette([255, 255, 255, 0, 0, 200] + [0] * 762)
    clear = red.copy()
    clear.putpalette([0, 0, 0, 200, 0, 0] + [0] * 762)
    clear.info["transparency"] = 0  # black, transparent: composited on white, as the red image's white
    return red, blue, clear


def test_photo_ids_hash_the_pixels_the_encoder_sees() -> None:
    red, blue, clear = palette_images()
    assert red.tobytes() == blue.tobytes()  # palette indices only: the old id made these one photo
    assert Photo(red).id != Photo(blue).id
    assert np.array_equal(np.asarray(Photo(clear).rgb()), np.asarray(Photo(red).rgb()))
    assert Photo(clear).id == Photo(red).id  # transparency composited: the same pixels the encoder sees
    no_alpha = clear.copy()
    no_alpha.info.pop("transparency")
    assert Photo(no_alpha).id != Photo(clear).id  # black, not white, without the transparency
    assert Photo(red).id == Photo(red.convert("RGB")).id


def test_cache_does_not_answer_a_blue_palette_photo_with_a_red_ones_feature(runs, entries, tmp_path: Path) -> None:
    _, pairs = entries
    red, blue, _ = palette_images()
    grounder = Grounder.load(runs["match"], device="cpu", cache=str(tmp_path / "photos.zarr"))
    green = Image.new("RGB", (16, 16), (0, 200, 0))
    first = grounder.which(pairs[0]["annotation"], [[red], [green]])
    second = grounder.which(pairs[0]["annotation"], [[blue], [green]])
    assert (first.encoded, second.encoded, second.cached) == (2, 1, 1)


def test_ask_on_a_screenshot_folder_uses_the_runs_views_and_names_them(runs, entries, tiny_store,
                                                                        tmp_path: Path) -> None:
    """A ShapeNetSem screenshot folder holds views 0-13; runs are trained and scored on the group's 6-13. `ask DIR/`
    used all 14 photos (its answers then differed from `predict`'s): by default it takes the run's views where the
    files are named <id>-<k>.png, says which photos it used, and --views picks others."""
    path, pairs = entries
    want, _ = eval_probabilities(runs["magic"], path)
    folders = [tiny_store.screenshots / o for o in pairs[1]["objects"]]
    assert len(object_photos(folders[0])) == 14
    args = ["ask", runs["magic"], pairs[1]["annotation"], "--object", folders[0], "--object", folders[1],
            "--device", "cpu"]
    result = snare_feat_here(*args, "--json")
    assert result.returncode == 0, result.stderr
    answer = json.loads(result.stdout)
    assert answer["views"] == [8, 8]
    assert answer["photos"] == [[str(p) for p in views_of(tiny_store, o)] for o in pairs[1]["objects"]]
    np.testing.assert_allclose(answer["probabilities"], want[1].numpy(), rtol=0, atol=TOL)
    human = snare_feat_here(*args)
    assert human.returncode == 0 and human.stdout.count("(8 photos: views 6-13)") == 2, human.stdout
    every = json.loads(snare_feat_here(*args, "--views", "all", "--json").stdout)
    assert every["views"] == [14, 14] and len(every["photos"][0]) == 14
    two = json.loads(snare_feat_here(*args, "--views", "0,13", "--json").stdout)
    assert [[Path(p).name for p in photos] for photos in two["photos"]] == [
        [f"{o}-0.png", f"{o}-13.png"] for o in pairs[1]["objects"]]
    one_line_error(snare_feat_here(*args, "--views", "12-15"), "object 0: no photo of view(s) 14, 15")
    grounder = Grounder.load(runs["magic"], device="cpu")  # the API: the same default, photos named in the answer
    assert grounder.which(pairs[1]["annotation"], [object_photos(f) for f in folders]).views == [8, 8]
    arrays = [[np.asarray(Image.open(p)) for p in object_photos(f)] for f in folders]  # not named by view: all
    assert grounder.which(pairs[1]["annotation"], arrays).views == [14, 14]
    with pytest.raises(BadInputError, match="not named <id>-<view>.png"):
        Grounder.load(runs["magic"], device="cpu", views=(6, 7)).which("the red one", arrays)


def test_info_counts_photos_cached_by_ask_apart_from_benchmark_objects(runs, tiny_store, tmp_path: Path) -> None:
    """`ask --store` rows (ids photo-<hash>) were counted by `info` as the group's benchmark objects."""
    ids = sorted(p.name for p in tiny_store.screenshots.iterdir())[:2]
    store = tmp_path / "photos.zarr"
    asked = snare_feat_here("ask", runs["match"], "the small one", "--object", tiny_store.screenshots / ids[0],
                            "--object", tiny_store.screenshots / ids[1], "--store", store, "--device", "cpu", "--json")
    assert asked.returncode == 0, asked.stderr
    (group,) = json.loads(snare_feat_here("info", "--store", store, "--json").stdout)
    assert (group["n_objects"], group["n_photos"]) == (0, 16)
    assert "16 photos cached by `ask --store`" in snare_feat_here("info", "--store", store).stdout
    (own,) = json.loads(snare_feat_here("info", "--store", tiny_store.store_path, "--json").stdout)
    assert own["n_photos"] == 0 and own["n_objects"] == len(FeatureStore(tiny_store.store_path).group(
        tiny_store.key).rows("object"))
