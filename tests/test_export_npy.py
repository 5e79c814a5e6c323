"""`export --format npy` (issue 19): clip-retrieval's img_emb / text_emb .npy shards with parquet metadata, read
back the way embedding-reader reads them (each sorted folder's .npy files in order, shard i paired with
metadata file i), from a real store holding unfinished units and --skip-bad objects."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from conftest import make_screenshots, one_line_error, snare_feat_here, tiny_spec

from snare_features.errors import BadInputError
from snare_features.extract import ExtractConfig, run_extract
from snare_features.sources import ViewSource
from snare_features.store import FeatureStore

IDS = [f"{i:02d}" + "ab" * 15 for i in range(20)]


@dataclass
class Store:
    path: Path
    bad: set[str]


def annotations(path: Path, ids: list[str]) -> Path:
    path.write_text(json.dumps([{"annotation": f"the thing called {i}", "objects": [ids[i], ids[i + 1]], "ans": 0}
                                for i in range(len(ids) - 1)]))
    return path


def config(base: Path, ids: list[str], name: str, **kw) -> ExtractConfig:
    return ExtractConfig(source=ViewSource(base / "shots"), annotations=[annotations(base / name, ids)],
                         encoder=tiny_spec(), store=str(base / "s.zarr"), workers=0, progress=False,
                         unit_rows={"object": 4, "text": 4}, **kw)


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Store:
    """Two objects recorded bad (--skip-bad); then a run stopped by a bad image: units allocated, never
    finished. The stored dtype is float16 (the default)."""
    base = tmp_path_factory.mktemp("npy")
    make_screenshots(base / "shots", IDS)
    for object_id, view in ((IDS[2], 9), (IDS[7], 6)):
        (base / "shots" / object_id / f"{object_id}-{view}.png").write_bytes(b"not a png")
    first = run_extract(config(base, IDS[:12], "a.json", skip_bad=True))
    (base / "shots" / IDS[17] / f"{IDS[17]}-8.png").write_bytes(b"not a png")
    with pytest.raises(BadInputError, match="not a readable image"):
        run_extract(config(base, IDS[12:], "b.json"))
    group = FeatureStore(base / "s.zarr").group()
    assert not group.complete() and set(first.bad) == {IDS[2], IDS[7]}
    return Store(base / "s.zarr", set(first.bad))


def read_like_embedding_reader(folder: Path, meta_folder: Path, columns: list[str]) -> tuple[np.ndarray, dict, list]:
    """embedding-reader's parquet_npy reading: the sorted .npy files (their headers give count and dimension),
    the sorted .parquet files beside them, shard i with metadata i, row for row."""
    import pyarrow.parquet as pq

    shards, metas = sorted(folder.glob("*.npy")), sorted(meta_folder.glob("*.parquet"))
    assert len(shards) == len(metas) > 0
    embs, meta, sizes = [], {c: [] for c in columns}, []
    for shard, meta_file in zip(shards, metas, strict=True):
        emb = np.load(shard, mmap_mode="r")
        table = pq.read_table(meta_file)
        assert emb.ndim == 2 and table.num_rows == len(emb)
        assert shard.stem.rsplit("_", 1)[1] == meta_file.stem.rsplit("_", 1)[1]
        embs.append(np.asarray(emb))
        for c in columns:
            meta[c].extend(table.column(c).to_pylist())
        sizes.append(len(emb))
    return np.concatenate(embs), meta, sizes


def test_npy_export_holds_exactly_the_finished_good_rows(store: Store, tmp_path: Path) -> None:
    from snare_features.store.export_npy import export_npy

    out = tmp_path / "emb"
    summary = export_npy(store.path, out, rows_per_shard=7, normalize=False, partial=True)
    group = FeatureStore(store.path).group()
    ids = [i for i, _ in sorted(group.rows("object").items(), key=lambda kv: kv[1])]
    texts = [t for t, _ in sorted(group.rows("text").items(), key=lambda kv: kv[1])]
    assert len(ids) == 12 - 2 + 4 and not store.bad & set(ids)  # one finished unit of the stopped run

    emb, meta, sizes = read_like_embedding_reader(out / "img_emb", out / "metadata", ["object_id", "view"])
    views = list(group.attrs["views"])
    n = len(emb)
    assert n == len(ids) * len(views) and sizes == [7] * (n // 7) + [n % 7] * (n % 7 > 0)
    assert emb.dtype == np.float16 and emb.shape[1] == group.image_dim
    assert meta["object_id"] == [o for o in ids for _ in views] and meta["view"] == views * len(ids)
    np.testing.assert_array_equal(emb, group.read_images(ids).reshape(-1, group.image_dim))  # as stored
    row = 37  # any row: its metadata names the object and view its embedding is
    k = views.index(meta["view"][row])
    np.testing.assert_array_equal(emb[row], group.read_images([meta["object_id"][row]])[0, k])

    temb, tmeta, tsizes = read_like_embedding_reader(out / "text_emb", out / "text_metadata", ["caption"])
    assert tmeta["caption"] == texts and sum(tsizes) == len(texts) and max(tsizes) == 7
    np.testing.assert_array_equal(temb, group.read_texts(texts).pooled)

    info = json.loads((out / "export.json").read_text())
    assert info["complete"] is False and info["normalized"] is False and info["encoder_key"] == group.key
    assert set(info["bad_objects"]) == store.bad and info["image_shard_rows"] == sizes
    assert summary["text_rows"] == len(texts) and info["attrs"]["weights_hash"] == group.attrs["weights_hash"]
    assert sorted(p.name for p in out.iterdir()) == ["export.json", "img_emb", "metadata", "text_emb", "text_metadata"]
    assert [p.name for p in tmp_path.iterdir()] == ["emb"]  # no temporary folder left


def test_npy_export_normalises_rows_by_default_and_pads_shard_numbers(store: Store, tmp_path: Path) -> None:
    out = tmp_path / "emb"
    result = snare_feat_here("export", "--store", store.path, "--format", "npy", "--out", out, "--rows-per-shard", "5",
                             "--partial")
    assert result.returncode == 0, result.stderr
    group = FeatureStore(store.path).group()
    names = sorted(p.name for p in (out / "img_emb").iterdir())
    assert names[:2] == ["img_emb_00.npy", "img_emb_01.npy"] and len(names) >= 10  # sorted = numeric order
    emb, meta, _ = read_like_embedding_reader(out / "img_emb", out / "metadata", ["object_id", "view"])
    np.testing.assert_allclose(np.linalg.norm(emb.astype(np.float32), axis=1), 1.0, atol=2e-3)
    stored = group.read_images(meta["object_id"][:40]).astype(np.float32)
    views = list(group.attrs["views"])
    want = np.stack([stored[n, views.index(v)] for n, v in enumerate(meta["view"][:40])])
    want /= np.linalg.norm(want, axis=1, keepdims=True)
    np.testing.assert_allclose(emb[:40].astype(np.float32), want, atol=1e-3)  # float16 rounding of the unit rows
    temb, _, _ = read_like_embedding_reader(out / "text_emb", out / "text_metadata", ["caption"])
    np.testing.assert_allclose(np.linalg.norm(temb.astype(np.float32), axis=1), 1.0, atol=2e-3)
    assert json.loads((out / "export.json").read_text())["normalized"] is True


def test_npy_export_is_readable_by_embedding_reader(store: Store, tmp_path: Path) -> None:
    """The layout read by embedding-reader itself (installed by the bootstrap for the tests)."""
    from embedding_reader import EmbeddingReader

    from snare_features.store.export_npy import export_npy

    summary = export_npy(store.path, tmp_path / "emb", rows_per_shard=9, partial=True)
    reader = EmbeddingReader(str(tmp_path / "emb" / "img_emb"), file_format="parquet_npy",
                             metadata_folder=str(tmp_path / "emb" / "metadata"), meta_columns=["object_id", "view"])
    assert reader.count == summary["image_rows"] and reader.dimension == FeatureStore(store.path).group().image_dim
    emb, meta = next(iter(reader(batch_size=reader.count, show_progress=False)))
    want, got_meta, _ = read_like_embedding_reader(tmp_path / "emb" / "img_emb", tmp_path / "emb" / "metadata",
                                                   ["object_id", "view"])
    np.testing.assert_array_equal(emb, want.astype(np.float32))
    assert meta["object_id"].tolist() == got_meta["object_id"] and meta["view"].tolist() == got_meta["view"]


def test_npy_export_refuses_what_it_must_not_write(store: Store, tmp_path: Path) -> None:
    full = tmp_path / "full"
    full.mkdir()
    (full / "notes.txt").write_text("mine")
    one_line_error(snare_feat_here("export", "--store", store.path, "--format", "npy", "--out", full, "--partial"),
                   str(full), "not empty")
    assert [p.name for p in full.iterdir()] == ["notes.txt"] and (full / "notes.txt").read_text() == "mine"
    out = tmp_path / "emb"
    one_line_error(snare_feat_here("export", "--store", store.path, "--format", "npy", "--out", out), "incomplete",
                   "--partial")  # an interrupted extract left units unfinished
    assert not out.exists()
    empty = tmp_path / "empty"
    empty.mkdir()  # an empty folder is filled
    partial = snare_feat_here("export", "--store", store.path, "--format", "npy", "--out", empty, "--partial")
    assert partial.returncode == 0, partial.stderr
    assert (empty / "img_emb").is_dir() and (empty / "export.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "full"]  # no temporary folder left


def test_a_failing_npy_export_leaves_nothing(store: Store, tmp_path: Path) -> None:
    """A chunk that fails to decode half-way: no output folder, no temporary folder."""
    import shutil

    from snare_features.store.export_npy import export_npy

    url = tmp_path / "copy.zarr"
    shutil.copytree(store.path, url)
    key = FeatureStore(url).keys()[0]
    chunks = sorted(p for p in (url / key / "image").rglob("*") if p.is_file() and p.name != "zarr.json")
    chunks[-1].write_bytes(b"not a blosc chunk")
    out = tmp_path / "out" / "emb"
    with pytest.raises(Exception):  # noqa: B017 (whatever the codec raises)
        export_npy(url, out, rows_per_shard=3, partial=True)
    assert list((tmp_path / "out").iterdir()) == []


def test_the_temporary_folder_of_a_killed_export_is_removed_by_the_next(store: Store, tmp_path: Path) -> None:
    """kill -9 between writing and renaming leaves a hidden folder named after the dead process: the next export
    to the same place removes it; a live process's is kept."""
    import os
    import subprocess

    from snare_features.fileio import TEMP_MARK
    from snare_features.store.export_npy import export_npy

    dead = subprocess.Popen(["true"])
    dead.wait()
    stale = tmp_path / f".emb{TEMP_MARK}{dead.pid}-1"
    live = tmp_path / f".emb{TEMP_MARK}{os.getpid()}-1"
    for folder in (stale, live):
        (folder / "img_emb").mkdir(parents=True)
        (folder / "img_emb" / "img_emb_0.npy").write_bytes(b"half")
    export_npy(store.path, tmp_path / "emb", partial=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["emb", live.name])


def test_export_format_and_npy_options_are_checked_when_parsed(store: Store, tmp_path: Path) -> None:
    out = tmp_path / "x"
    result = snare_feat_here("export", "--store", store.path, "--format", "parquet", "--out", out)
    assert result.returncode == 2 and "'parquet' is not one of" in result.stderr and "'npy'" in result.stderr
    one_line_error(snare_feat_here("export", "--store", store.path, "--format", "h5", "--out", out, "--rows-per-shard",
                                   "3"), "--rows-per-shard", "--format npy")
    result = snare_feat_here("export", "--store", store.path, "--format", "npy", "--out", out, "--rows-per-shard", "0")
    assert result.returncode == 2 and "--rows-per-shard" in result.stderr
    assert not out.exists()
