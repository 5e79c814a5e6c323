"""SNARE-release import and HDF5 export, on real files: gzip JSON in SNARE's key format and a store
written by `run_extract` with the tiny model; export refuses a group being written and marks an incomplete one."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import one_line_error, snare_feat_here
from PIL import Image, ImageDraw

from snare_features.encoders import EncoderSpec
from snare_features.errors import BadInputError, StoreError
from snare_features.extract import ExtractConfig, run_extract
from snare_features.legacy import LEGACY_NOTE, import_legacy, iter_vector_dict
from snare_features.sources import ViewSource
from snare_features.store import FeatureStore
from snare_features.store.export import export_h5

TINY = EncoderSpec(model="tests/data/tiny-clip.json", pretrained="none", device="cpu")
DIM = 16


def object_ids(n: int, seed: int = 0) -> list[str]:
    rng = np.random.default_rng(seed)
    return ["".join(rng.choice(list("0123456789abcdef"), 32)) for _ in range(n)]


def write_frames(path: Path, ids: list[str], seed: int = 0, dim: int = DIM, drop: str | None = None,
                 shuffle: bool = True) -> dict[str, np.ndarray]:
    """SNARE's frames format: {"<id>-<k>": [floats]} for k = 0..13; returns id -> (14, dim)."""
    rng = np.random.default_rng(seed)
    vecs = {i: rng.normal(size=(14, dim)).astype(np.float32) for i in ids}
    entries = [(f"{i}-{k}", vecs[i][k].tolist()) for i in ids for k in range(14)]
    if shuffle:
        rng.shuffle(entries)
    with gzip.open(path, "wt", encoding="utf-8") as f:
        json.dump({k: v for k, v in entries if k != drop}, f)
    return vecs


def write_langfeat(path: Path, texts: list[str], seed: int = 1, dim: int = DIM) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    vecs = {t: rng.normal(size=dim).astype(np.float32) for t in texts}
    with gzip.open(path, "wt", encoding="utf-8") as f:
        json.dump({t: v.tolist() for t, v in vecs.items()}, f, ensure_ascii=False)
    return vecs


TEXTS = ["the red mug", "a chair with \u201ccurly\u201d arms", "tall lamp", "it has four legs"]


def test_import_read_back_views_and_texts(tmp_path: Path) -> None:
    ids = object_ids(5)
    vecs = write_frames(tmp_path / "frames.json.gz", ids)
    tvecs = write_langfeat(tmp_path / "lang.json.gz", TEXTS)
    views = (13, 6, 9, 7)  # order kept, not sorted
    url = str(tmp_path / "features.zarr")
    summary = import_legacy(url, tmp_path / "frames.json.gz", tmp_path / "lang.json.gz", "snare-release", views)
    assert summary["objects_imported"] == 5 and summary["texts_imported"] == 4
    assert summary["text_tokens"] is False and summary["note"] == LEGACY_NOTE

    group = FeatureStore(url).group("snare-release")
    assert group.attrs["text_tokens"] is False and group.attrs["source"] == "SNARE release"
    assert group.attrs["note"] == LEGACY_NOTE and group.attrs["views"] == list(views)
    assert sorted(group.object_ids()) == sorted(ids)
    got = group.read_images(ids[::-1])
    want = np.stack([vecs[i][list(views)] for i in ids[::-1]])
    assert got.dtype == np.float16 and got.shape == (5, 4, DIM)
    np.testing.assert_array_equal(got, want.astype(np.float16))

    feats = group.read_texts(TEXTS)
    np.testing.assert_array_equal(feats.pooled, np.stack([tvecs[t] for t in TEXTS]).astype(np.float16))
    assert (feats.lengths == 0).all() and feats.tokens.shape[:2] == (4, 0)


def test_rerun_skips_and_adds_new(tmp_path: Path) -> None:
    url = str(tmp_path / "features.zarr")
    ids = object_ids(4)
    write_frames(tmp_path / "a.json.gz", ids[:3])
    import_legacy(url, tmp_path / "a.json.gz", None, "rel", dtype="float32")
    again = import_legacy(url, tmp_path / "a.json.gz", None, "rel", dtype="float32")
    assert again["objects_imported"] == 0 and again["objects_skipped"] == 3
    vecs = write_frames(tmp_path / "b.json.gz", ids, seed=5)
    more = import_legacy(url, tmp_path / "b.json.gz", None, "rel", dtype="float32")
    assert more["objects_imported"] == 1 and more["objects_skipped"] == 3
    group = FeatureStore(url).group("rel")
    np.testing.assert_array_equal(group.read_images([ids[3]])[0], vecs[ids[3]][6:14])
    with pytest.raises(StoreError, match="views"):
        import_legacy(url, tmp_path / "b.json.gz", None, "rel", views=(6, 7), dtype="float32")


def test_missing_view_names_file_and_key(tmp_path: Path) -> None:
    ids = object_ids(3)
    path = tmp_path / "frames.json.gz"
    write_frames(path, ids, drop=f"{ids[1]}-9")
    with pytest.raises(BadInputError) as err:
        import_legacy(str(tmp_path / "s.zarr"), path, None, "rel")
    assert str(path) in str(err.value) and f"{ids[1]}-9" in str(err.value)
    # a view outside the chosen ones may be missing
    summary = import_legacy(str(tmp_path / "s.zarr"), path, None, "rel", views=(6, 7, 8))
    assert summary["objects_imported"] == 3


def test_wrong_length_and_bad_keys_are_clear(tmp_path: Path) -> None:
    ids = object_ids(2)
    path = tmp_path / "frames.json.gz"
    data = {f"{i}-{k}": [0.5] * DIM for i in ids for k in range(14)}
    data[f"{ids[1]}-11"] = [0.5] * (DIM - 1)
    path.write_bytes(gzip.compress(json.dumps(data).encode()))
    with pytest.raises(BadInputError, match=rf"{path.name}.*{ids[1]}-11.*{DIM - 1} values, expected {DIM}"):
        import_legacy(str(tmp_path / "s.zarr"), path, None, "rel")

    lang = tmp_path / "lang.json.gz"
    data[f"{ids[1]}-11"] = [0.5] * DIM
    path.write_bytes(gzip.compress(json.dumps(data).encode()))
    lang.write_bytes(gzip.compress(json.dumps({"ok": [0.0] * DIM, "short one": [0.0] * 3}).encode()))
    with pytest.raises(BadInputError, match=r"lang\.json\.gz.*'short one'"):
        import_legacy(str(tmp_path / "s.zarr"), path, lang, "rel")

    path.write_bytes(gzip.compress(json.dumps({"nodash": [0.5] * DIM}).encode()))
    with pytest.raises(BadInputError, match="'nodash'"):
        import_legacy(str(tmp_path / "s.zarr"), path, None, "rel")
    path.write_bytes(gzip.compress(json.dumps({f"{ids[0]}-6": ["x"] * DIM}).encode()))
    with pytest.raises(BadInputError, match=f"{ids[0]}-6"):
        import_legacy(str(tmp_path / "s.zarr"), path, None, "rel")
    path.write_bytes(gzip.compress(json.dumps(data).encode())[:-40])
    with pytest.raises(BadInputError, match=str(path.name)):
        import_legacy(str(tmp_path / "s.zarr"), path, None, "rel")


@pytest.mark.parametrize("text", ["the red mug\u0000", "the red \ud800mug"], ids=["nul", "surrogate"])
def test_langfeat_key_a_store_cannot_keep_is_refused_before_writing(tmp_path: Path, text: str) -> None:
    """The rule annotation files follow: a text key with a NUL (dropped when stored) or a lone surrogate (zarr
    refuses it mid-write) is one error naming the file and key, and no store is made."""
    ids = object_ids(2)
    frames, lang = tmp_path / "frames.json.gz", tmp_path / "lang.json.gz"
    write_frames(frames, ids)
    lang.write_bytes(gzip.compress(json.dumps({"ok": [0.0] * DIM, text: [0.0] * DIM}).encode()))
    with pytest.raises(BadInputError, match=r"lang\.json\.gz: key 'the red .* holds "):
        import_legacy(str(tmp_path / "s.zarr"), frames, lang, "rel")
    assert not (tmp_path / "s.zarr").exists()


def test_a_float16_overflow_names_the_key_leaves_no_group_and_float32_imports_it(tmp_path: Path) -> None:
    from conftest import one_line_error

    ids = object_ids(40)
    path = tmp_path / "frames.json.gz"
    data = {f"{i}-{k}": [0.5] * DIM for i in ids for k in range(14)}
    data[f"{ids[37]}-8"] = [0.5] * 3 + [1e5] + [0.5] * (DIM - 4)  # an object of a later unit
    path.write_bytes(gzip.compress(json.dumps(data).encode()))
    store = tmp_path / "s.zarr"
    one_line_error(snare_feat_here("import-legacy", "--frames", path, "--store", store), path.name, f"{ids[37]}-8",
                   "overflows float16", "--dtype float32")
    assert not store.exists() or FeatureStore(store).keys() == []  # nothing half written
    lang = tmp_path / "lang.json.gz"
    lang.write_bytes(gzip.compress(json.dumps({"ok": [0.0] * DIM, "huge one": [7e4] * DIM}).encode()))
    write_frames(tmp_path / "fine.json.gz", ids[:3])
    with pytest.raises(BadInputError, match=r"lang\.json\.gz: key 'huge one'.*overflows float16"):
        import_legacy(str(store), tmp_path / "fine.json.gz", lang, "rel")
    result = snare_feat_here("import-legacy", "--frames", path, "--langfeat", lang, "--store", store, "--dtype",
                             "float32")
    assert result.returncode == 0, result.stderr
    group = FeatureStore(store).group("snare-release-vit32")
    assert group.attrs["dtype"] == "float32" and group.read_images([ids[37]])[0, 2, 3] == 1e5


@pytest.mark.parametrize("bad_id", ["../../evil", ".hidden", "a/b", "a\\b"])
def test_object_ids_that_extract_refuses_are_refused(tmp_path: Path, bad_id: str) -> None:
    path = tmp_path / "frames.json.gz"
    data = {f"{i}-{k}": [0.5] * DIM for i in [*object_ids(2), bad_id] for k in range(14)}
    path.write_bytes(gzip.compress(json.dumps(data).encode()))
    with pytest.raises(BadInputError, match=r"frames\.json\.gz: key .*one folder name, never a path"):
        import_legacy(str(tmp_path / "s.zarr"), path, None, "rel")
    assert not (tmp_path / "s.zarr").exists() or FeatureStore(tmp_path / "s.zarr").keys() == []


def test_an_interrupted_import_says_to_rerun_import_legacy(tmp_path: Path) -> None:
    from conftest import unit_markers

    path = tmp_path / "frames.json.gz"
    write_frames(path, object_ids(40))
    store = tmp_path / "s.zarr"
    import_legacy(str(store), path, None, "rel")
    unit_markers(store, "object")[-1].unlink()  # as a kill before the last unit's marker leaves it
    again = "rerun snare-feat import-legacy --name rel"
    verify = snare_feat_here("verify", "--store", store)
    assert verify.returncode == 1 and again in verify.stdout and "rerun extract" not in verify.stdout
    info = snare_feat_here("info", "--store", store)
    assert info.returncode == 0 and f"INCOMPLETE ({again}" in info.stdout, info.stdout
    summary = import_legacy(str(store), path, None, "rel")
    assert summary["objects_imported"] == 40 - summary["objects_skipped"] > 0
    assert FeatureStore(store).group("rel").complete()


def test_streaming_reader_across_window_edges(tmp_path: Path) -> None:
    """Small read windows force keys, numbers and lists to straddle refills."""
    data = {"a-1": [1.5, -2.25e-3, 3], "b\u201c-2": [], "c-3": [4.0] * 9}
    path = tmp_path / "v.json"
    path.write_text(json.dumps(data, indent=2, ensure_ascii=False), encoding="utf-8")
    got = dict(iter_vector_dict(path, window=7))
    assert list(got) == list(data)
    for k, v in data.items():
        np.testing.assert_array_equal(got[k], np.asarray(v, np.float32))
    assert list(dict(iter_vector_dict(path, lambda k: k.startswith("c"), window=5))) == ["c-3"]


# -- export -------------------------------------------------------------------------------------------
def make_screenshots(root: Path, ids: list[str]) -> None:
    """ShapeNetSem layout <root>/<id>/<id>-<k>.png, small RGBA renders."""
    for n, i in enumerate(ids):
        (root / i).mkdir(parents=True)
        for k in range(14):
            img = Image.new("RGBA", (48, 48), (0, 0, 0, 0))
            ImageDraw.Draw(img).ellipse((4 + k, 6, 30 + n * 3, 40), fill=(40 * n % 255, 20 * k, 200, 255))
            img.save(root / i / f"{i}-{k}.png")


@pytest.fixture(scope="module")
def extracted(tmp_path_factory: pytest.TempPathFactory) -> str:
    tmp = tmp_path_factory.mktemp("extract")
    ids = object_ids(5, seed=3)
    make_screenshots(tmp / "shots", ids)
    entries = [{"annotation": t, "objects": [ids[n % 5], ids[(n + 1) % 5]], "ans": 0, "visual": True}
               for n, t in enumerate(TEXTS + ["a much longer annotation with many more words than the others"])]
    (tmp / "val.json").write_text(json.dumps(entries))
    url = str(tmp / "features.zarr")
    cfg = ExtractConfig(source=ViewSource(tmp / "shots"), annotations=[tmp / "val.json"], encoder=TINY, store=url,
                        batch_size=16, workers=0, unit_rows={"object": 2, "text": 2}, progress=False)
    run_extract(cfg)
    return url


def test_export_h5_round_trip(extracted: str, tmp_path: Path) -> None:
    out = export_h5(extracted, None, tmp_path / "out" / "features.h5")  # key=None: the only group
    group = FeatureStore(extracted).group()
    ids, texts = group.object_ids(), group.texts()
    with h5py.File(out) as h5:
        got_ids = [s.decode() for s in h5["object_id"][:]]
        got_texts = [s.decode() for s in h5["text"][:]]
        assert sorted(got_ids) == sorted(ids) and sorted(got_texts) == sorted(texts)
        np.testing.assert_array_equal(h5["image"][:], group.read_images(got_ids))
        assert h5["image"].dtype == group.array("image").dtype and h5["image"].compression == "gzip"
        assert h5["image"].chunks is not None
        feats = group.read_texts(got_texts)
        assert h5["text_tokens"].shape == feats.tokens.shape  # trimmed to the longest stored length
        np.testing.assert_array_equal(h5["text_tokens"][:], feats.tokens)
        np.testing.assert_array_equal(h5["text_token_id"][:], feats.token_ids)
        np.testing.assert_array_equal(h5["text_length"][:], feats.lengths)
        np.testing.assert_array_equal(h5["text_pooled"][:], feats.pooled)
        assert h5.attrs["encoder_key"] == group.key
        assert json.loads(h5.attrs["views"]) == group.attrs["views"]
        assert json.loads(h5.attrs["identity"]) == group.attrs["identity"]
    assert [p.name for p in out.parent.iterdir()] == ["features.h5"]  # no temp file left


def test_export_legacy_group_and_choice(tmp_path: Path) -> None:
    url = str(tmp_path / "features.zarr")
    ids = object_ids(3)
    write_frames(tmp_path / "f.json.gz", ids)
    write_langfeat(tmp_path / "l.json.gz", TEXTS)
    import_legacy(url, tmp_path / "f.json.gz", tmp_path / "l.json.gz", "rel")
    import_legacy(url, tmp_path / "f.json.gz", None, "rel-4", views=(6, 7, 8, 9))
    with pytest.raises(StoreError, match="2 encoder groups"):
        export_h5(url, None, tmp_path / "x.h5")
    assert not (tmp_path / "x.h5").exists()
    out = export_h5(url, "rel", tmp_path / "x.h5")
    group = FeatureStore(url).group("rel")
    with h5py.File(out) as h5:
        assert h5.attrs["text_tokens"] == False  # noqa: E712 (numpy bool)
        assert h5["text_tokens"].shape == (4, 0, 1)
        got = [s.decode() for s in h5["text"][:]]
        np.testing.assert_array_equal(h5["text_pooled"][:], group.read_texts(got).pooled)


def test_interrupted_export_leaves_no_file(extracted: str, tmp_path: Path) -> None:
    """A chunk that fails to decode mid-export: the target keeps its old content, no temp file stays."""
    import shutil

    url = str(tmp_path / "copy.zarr")
    shutil.copytree(extracted, url)
    key = FeatureStore(url).keys()[0]
    chunk = next(p for p in sorted((Path(url) / key / "image").rglob("*")) if p.is_file() and p.name != "zarr.json")
    chunk.write_bytes(b"not a blosc chunk")
    out = tmp_path / "features.h5"
    out.write_bytes(b"old")
    with pytest.raises(Exception):  # noqa: B017 (whatever the codec raises)
        export_h5(url, key, out)
    assert out.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def export_config(tmp_path: Path) -> ExtractConfig:
    """24 objects in object units of 4 (one unit to take away), their annotations in text units of 16."""
    ids = object_ids(24, seed=5)
    make_screenshots(tmp_path / "shots", ids)
    entries = [{"visual": i % 2 == 0, "annotation": f"the thing number {i}", "objects": [ids[i], ids[i + 1]],
                "ans": i % 2} for i in range(len(ids) - 1)]
    (tmp_path / "ann.json").write_text(json.dumps(entries))
    return ExtractConfig(source=ViewSource(tmp_path / "shots"), annotations=[tmp_path / "ann.json"], encoder=TINY,
                         store=str(tmp_path / "s.zarr"), workers=0, unit_rows={"object": 4, "text": 16},
                         progress=False, dtype="float32")


def test_export_of_a_group_being_written_or_incomplete_is_refused_or_marked(tmp_path: Path) -> None:
    cfg = export_config(tmp_path)
    run_extract(cfg)
    store = FeatureStore(cfg.store, writable=True)
    key = store.keys()[0]
    out = tmp_path / "f.h5"
    with store.lock(key):  # a live writer (this process) holds the group, as extract does while it writes
        one_line_error(snare_feat_here("export", "--store", cfg.store, "--out", out), "being written by pid")
    assert not out.exists()
    next(Path(cfg.store).glob("_units/*/object/0000003.json")).unlink()  # an interrupted run's unit
    one_line_error(snare_feat_here("export", "--store", cfg.store, "--out", out), "incomplete", "--partial")
    assert not out.exists()
    result = snare_feat_here("export", "--store", cfg.store, "--out", out, "--partial")
    assert result.returncode == 0, result.stderr
    with h5py.File(out) as h5:
        assert h5.attrs["complete"] == False  # noqa: E712 (numpy bool)
        assert len(h5["object_id"]) == 20
    run_extract(cfg)
    assert snare_feat_here("export", "--store", cfg.store, "--out", out).returncode == 0
    with h5py.File(out) as h5:
        assert h5.attrs["complete"] == True and len(h5["object_id"]) == 24  # noqa: E712
